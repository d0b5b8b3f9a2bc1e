# Post-optimisation, paper recipe (docs/method.md §7.2, [exp] joint_optimize_hoi.py): z_θ, z_γ, t_hoi, R_rel, t_rel.
recipe: paper
lr: 0.01
stages: 2
steps: 300
decay: 1.0            # stage weight = w / (1 + decay · it)
w_offset: 1.0         # L_HO-offset, RMS offset error in metres (factored form)
w_keypoints: 0.1      # BODY_25 L1, pixels
w_coor: 1.0           # 2D–3D L1, pixels, weights per coor_weighting
w_theta_post: 0.1     # [paper]; [exp] used 1
w_gamma_post: 1.0     # [paper]; [exp] used 0.1
coor_weighting: normalised   # w2d / mean(w2d): [exp]'s λ_coor explodes to 1e2–1e5 on real EPro-PnP weights
lambda_k1: 15.0
lambda_k2: 10.0
lambda_max: 10.0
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
