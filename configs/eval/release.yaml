# Post-optimisation, release recipe (docs/method.md §7.1, [rel] stackflow/utils/optimization.py, BEHAVE values).
recipe: release
lr: 0.04
stages: 2
steps: 150
decay: 10.0           # stage weight = w / (1 + 10 · it)
w_offset: 0.0         # the release has no explicit offset term (only the γ posterior couples H and O)
w_keypoints: 0.1
w_coor: 10.0
w_theta_post: 1.0
w_gamma_post: 1.0
coor_weighting: raw   # [rel] uses w2d as given, no λ_coor
early_stop_rtol: 1.0e-4
early_stop_patience: 20
silhouette: false
w_silhouette: 10.0
silhouette_resolution: 128
silhouette_spp: 4          # primal; gradient cosine 0.998 vs 8 spp
silhouette_spp_grad: 1     # edge samples of the gradient pass
silhouette_integrator: emission_projective  # one ray per sample; same values as prb_projective
silhouette_steps: 30
silhouette_padding: 1.1
silhouette_body_reduction: 0.85  # the body drawn with 85 % fewer faces (hoi.body.proxy)
flow_grad_dtype: auto   # the flows' backward products: bfloat16 where the CPU has it natively (AMX), else float32
