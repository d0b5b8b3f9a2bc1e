# invoke demo: sized for ≤ 30 min wall and ≤ 8 GB on a 2-core CPU (train/demo.py, DemoConfig).
out: runs/demo
train_instances: 48
test_instances: 12
train_seed: 1
test_seed: 2
test_first_instance: 500000
objects: [boxsmall, basketball, chair]
resolution: [512, 384]
pathtrace_spp: 16
aug_views: 12
aug_seed: 3
render_workers: 2
latent_k: 32
train_steps: 600
aug_ratio: 0.5
eval_limit: null
eval_batch: 8
postopt_steps: 100
chamfer_samples: 5000
