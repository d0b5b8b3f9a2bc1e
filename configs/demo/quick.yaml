# invoke demo --quick: the end-to-end smoke test (≤ 5 min): every stage runs and every file is written;
# the comparisons are not meaningful at this size.
out: runs/demo-quick
train_instances: 3
test_instances: 2
train_seed: 1
test_seed: 2
test_first_instance: 500000
val_instances: 2
val_seed: 4
val_first_instance: 400000
resolution: [256, 192]
pathtrace_spp: 4
aug_views: 3
aug_seed: 3
render_workers: 1
latent_k: 4
train_steps: 4
aug_ratio: 0.5
train_overrides: [trainer.batch_size=4, trainer.log_every=1, data.crop.size=64, model.head_hidden=32, model.flow_hidden=16, model.flow_layers=2, model.feature_conv=false]
eval_limit: 2
eval_batch: 2
postopt_steps: 3
postopt_overrides: [stages=1, silhouette_steps=2, silhouette_resolution=32, silhouette_spp=2]
tune_grid: ["w_offset=30,100"]
tune_silhouette_grid: ["w_silhouette=100"]
bootstrap_samples: 200
chamfer_samples: 500
objects: [boxsmall]
observations: predicted      # the detector's keypoints and the coordinate network's correspondences
coords_overrides: [trainer.max_epochs=1, trainer.batch_size=4, trainer.val_batches=1, model.head_channels=8, data.input_size=64]
