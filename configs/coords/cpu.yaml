# The object-coordinate network on a laptop CPU: ResNet-18 on 128 px crops, 64 × 64 output (docs/correspondences.md).
# invoke train-coords --config configs/coords/cpu.yaml --data suite:DIR [--data suite:DIR2] --out RUN
data:
  input_size: 128
  shift: 0.1
  scale: 0.15
model:
  backbone: resnet18
  head_channels: 32
trainer:
  lr: 0.001
  batch_size: 32
  max_epochs: 30
  drop_lr_at: 24
  val_batches: 20
  best_metric: val/metric/coord_error_mm
