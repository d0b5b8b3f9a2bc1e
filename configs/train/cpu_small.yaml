# StackFLOW sized for a laptop CPU, on the embedded default: the synthetic set of `invoke demo`
# (out/demo, anny body, procedural objects) and the latent space fitted there.
#
# Not a reproduction: ResNet-18 at 128 px crops, small flows (hidden 128, 4 layers, 1 block), head 256,
# batch 16, 12 epochs with the lr drop at 10 and the translation loss after epoch 2. The loss weights and
# the optimiser are the release's (behave.yaml). For more data: invoke render --instances 1000 --out out/aug,
# invoke pca --data suite:out/aug --out out/aug/latent.safetensors, then --data suite:out/aug latent=….

data:
  real: []
  augmented: [suite:out/demo]   # a rendered set alone: the epoch is its train split
  min_visible_ratio: 0.3
  test_fraction: 0.1
  crop: {size: 128}
  num_workers: 2
  seed: 7
model:
  backbone: resnet18
  feature_conv: true
  head_hidden: 256
  flow_hidden: 128
  flow_layers: 4
  flow_blocks: 1
  flow_dropout: 0.5
losses:
  trans_begin_epoch: 2
  num_samples: 2
  offset_loss: release_l1
  local_camera: box  # small renders: the release 256 px virtual crop would distort the 2-D terms
trainer:
  # best.pt by the validation object Chamfer (cm, network mode): val/total jumps when loss_trans switches on.
  best_metric: val/metric/chamfer_object_cm
  lr: 1.0e-4
  weight_decay: 1.0e-4
  grad_clip: 10.0
  batch_size: 16
  max_epochs: 12
  drop_lr_at: 10
  seed: 7
  log_every: 1
  val_batches: 8
  val_metric_samples: 64
  tensorboard: false
  device: cpu
latent: out/demo/latent.safetensors
body: anny
