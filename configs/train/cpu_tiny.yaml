# The smallest StackFLOW that trains: smoke runs and tests (seconds per epoch on a CPU). Point it at any
# rendered set and its latent space: --data suite:DIR latent=DIR/latent.safetensors.

data:
  real: []
  augmented: [suite:out/demo]
  test_fraction: 0.25
  crop: {size: 64}
  num_workers: 0
  seed: 7
model:
  backbone: resnet18
  feature_conv: false
  head_hidden: 32
  flow_hidden: 16
  flow_layers: 2
  flow_blocks: 1
  flow_dropout: 0.0
losses:
  trans_begin_epoch: 0
  num_samples: 1
  local_camera: box
trainer:
  # best.pt by the validation object Chamfer (cm, network mode): val/total jumps when loss_trans switches on.
  best_metric: val/metric/chamfer_object_cm
  lr: 1.0e-3
  batch_size: 4
  max_epochs: 3
  drop_lr_at: 2
  seed: 7
  val_batches: 2
  val_metric_samples: 8
  progress: false
  device: cpu
latent: out/demo/latent.safetensors
body: anny
