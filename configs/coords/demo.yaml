# The object-coordinate network on the demo's renders (docs/correspondences.md), one CPU thread in ~15 min:
# invoke train-coords --config configs/coords/demo.yaml --data suite:OUT/data/captured_train \
#     --data suite:OUT/data/augmented --out RUN
# The demo's crops are 30–140 px (median 44 px in the captured sets, 512 × 384 images), so a 64 px input
# loses little, and costs 0.45 s a step at batch 16 against 1.1 s at 128 px: more steps in the same time.
data:
  input_size: 64
  shift: 0.1
  scale: 0.15
  val_fraction: 0.1          # the sources' split.json train on everything: hold out a tenth of each object's instances
model:
  backbone: resnet18
  head_channels: 32
trainer:
  lr: 0.001
  batch_size: 16
  max_epochs: 36
  drop_lr_at: 30
  val_batches: 20
  best_metric: val/metric/coord_error_mm
