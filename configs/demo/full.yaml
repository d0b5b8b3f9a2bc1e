# invoke demo: sized for ≤ 30 min wall and ≤ 8 GB on a 2-core CPU (train/demo.py, DemoConfig).
# Sizes from probes on a shared machine (load 3–11 on 2 cores; OUT/stages/*.json record wall and CPU
# seconds per stage). At load ~3–4: train step (ResNet-18, 128 px, batch 16) ~0.5 s; post-optimisation
# ~0.25 s + 0.08 s per image per step (paper recipe), 6 optimised evaluations; path tracing ~1 s per view
# at 512×384, 16 spp. Estimated: render ~5 min, training 2 × ~3.5 min, evaluation ~10 min.
out: runs/demo
train_instances: 40          # × 4 rig views, path-traced
test_instances: 4            # × 4 rig views: 16 test views, ids from test_first_instance, seed test_seed
train_seed: 1
test_seed: 2
test_first_instance: 500000
objects: [boxsmall, basketball, chair]
resolution: [512, 384]
pathtrace_spp: 16
aug_views: 12                # × 40 train instances, raster, free viewport
aug_seed: 3
render_workers: 2
latent_k: 32
train_steps: 400             # both models, batch 16 (configs/demo/train.yaml)
aug_ratio: 0.5
train_overrides: []
eval_limit: null
eval_batch: 16               # the whole test set in one post-optimisation batch
postopt_steps: 30            # per stage (2 stages)
postopt_overrides: [silhouette_steps=10, silhouette_resolution=64, silhouette_spp=4]
chamfer_samples: 5000
