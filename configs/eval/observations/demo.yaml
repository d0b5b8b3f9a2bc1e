# The simulated observations fitted to the demo's predicted ones (docs/evaluation.md, calibrate-observations):
# the offline detector's keypoints and the demo's object-coordinate network (observations: predicted,
# runs/demo/coords), measured on a validation set rendered as the demo's captured test set but with its own seed
# and ids (never the test set). The measured figures beside those of this fit: demo.json. Made by:
#   ./run render --out runs/demo-val --source synthetic --renderer pathtrace --pathtrace-spp 16 --views 4 \
#       --seed 4 --instances 16 --first-instance 400000 --resolution 512,384 --set cameras.mode=rig \
#       --set 'synthetic.objects=[boxsmall,basketball,chair]' --set synthetic.balanced=true
#   ./run correspondences --checkpoint runs/demo/coords --data suite:runs/demo-val
#   ./run calibrate-observations --data suite:runs/demo-val --out configs/eval/observations/demo.yaml
# Use: invoke evaluate --simulation configs/eval/observations/demo.yaml …
seed: 0
keypoints: true
keypoint_noise_px: 3.202139781956098
keypoint_dropout: 0.015625
keypoint_swap: 0.15873015873015872
confidence_range:
- 0.25
- 0.95
grid: true
coord_noise_m: 0.008530840360350655
outlier_fraction: 0.10537161054652742
coord_smooth_m: 0.0173506004886169
coord_smooth_cells: 6.544366890727312
weight_range:
- 0.329473078250885
- 1.7656971216201782
masks: true
mask_boundary_px: 1
mask_flip: 0.3
