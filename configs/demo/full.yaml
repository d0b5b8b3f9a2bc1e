# invoke demo: one seed in 31 min wall (three seeds, --seeds 3: 77 min) and ≤ 8 GB on a 2-core AVX-512 CPU;
# a Zen 3 takes about 1.6x as long (train/demo/run.py, DemoConfig; docs/demo.md "Time and memory").
# OUT/stages/*.json record wall and CPU seconds per stage. On a quiet machine: path tracing ~1 s per view at
# 512×384, 16 spp; a train step (ResNet-18, 128 px, batch 16) ~0.5-0.8 s with loading.
out: runs/demo
train_instances: 40          # × 4 rig views, path-traced
balanced: true               # 8 (interaction, object) pairs: 5 train and 3 test instances each
test_instances: 24           # × 4 rig views: 96 test views, ids from test_first_instance, seed test_seed
train_seed: 1
test_seed: 2
test_first_instance: 500000
val_instances: 16            # × 4 rig views: the tune stage's validation set, own seed and ids
val_seed: 4
val_first_instance: 400000
objects: [boxsmall, basketball, chair]
resolution: [512, 384]
pathtrace_spp: 16
aug_views: 12                # × 40 train instances = 480 raster views, free viewport
aug_seed: 3
render_workers: 2
latent_k: 32
train_steps: 900             # both models, batch 16 (configs/demo/train.yaml)
lr_drop_at: 0.8              # learning rate × 0.1 from step 720 on (the release drops at 180 of 200 epochs)
aug_ratio: 0.5
seeds: 1                     # invoke demo --seeds 3: three training seeds per model; the intervals resample them
model_seed: 7
train_overrides: []
eval_limit: null
eval_batch: 64               # the whole test set in one post-optimisation batch
# Post-optimisation: configs/eval/<recipe>.yaml with these on top, for the paper recipe and its ablations (the
# ablations switch terms off from the same weights; the release recipe keeps its own). The paper's schedule is
# 2 × 300 steps at lr 0.01; the demo runs 2 × 150 at lr 0.05 (more reach in half the steps), with λ_J 3 (at the
# paper's 0.1 the offset prior dragged people by up to 1.5 m off their keypoints). The tune stage then chooses
# λ_coor × λ_HO-offset on the validation set (both models, seed 0), and λ_silhouette on top of that (ours, the
# silhouette recipe: 128², 4 spp, the last 30 steps); OUT/tune.json records the grid, the scores and the choice.
postopt_steps: 150           # per stage (2 stages)
postopt_overrides: [lr=0.05, w_keypoints=3]
tune_grid: ["w_coor=0.1,0.3,1", "w_offset=30,100"]
tune_silhouette_grid: ["w_silhouette=30,100,300"]
bootstrap_samples: 10000     # the findings' intervals: resamples of test instances and seeds
chamfer_samples: 5000
# What the post-optimisation fits: predicted = the offline detector's keypoints and the correspondences of an
# object-coordinate network trained beside the two models (configs/coords/demo.yaml, about 20 min on the third
# thread), with simulated masks; simulated = from the rendered GT, close to an oracle (README "The demo").
observations: predicted
