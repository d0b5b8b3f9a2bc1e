# The demo's StackFLOW (invoke demo): CPU-sized, as configs/train/cpu_small.yaml. train/demo/run.py sets the
# data (--data real=suite:captured_train [augmented=suite:augmented]), latent=, trainer.max_steps= (the
# same for both models) and data.aug_ratio= on top of this file. No validation pass: the test set is
# evaluated once, by the evaluate stage, and never seen while training.

data:
  real: []
  augmented: []
  min_visible_ratio: 0.3
  crop: {size: 128}
  num_workers: 0
  seed: 7
model:
  backbone: resnet18
  feature_conv: true
  head_hidden: 256
  flow_hidden: 128
  flow_layers: 4
  flow_blocks: 1
  flow_dropout: 0.0
losses:
  trans_begin_epoch: 0
  num_samples: 2
  offset_loss: release_l1
trainer:
  lr: 3.0e-4
  weight_decay: 1.0e-4
  grad_clip: 10.0
  batch_size: 16
  max_epochs: 100000
  drop_lr_at: null
  seed: 7
  log_every: 5
  checkpoint_every: 5         # epochs; the last epoch always writes (a kill loses at most 5 epochs)
  val_every: 0
  val_batches: 1
  val_metric_samples: 0
  tensorboard: false
  device: cpu
body: anny
