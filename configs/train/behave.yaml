# StackFLOW on BEHAVE, as the release code trains it ([rel] configs/behave.yaml; docs/method.md §6.2, §6.3).
#
# Follows the release code: AdamW (lr 1e-4, weight decay 1e-4), gradient clipping at 10, batch 32 with
# drop_last, seed 7, 200 epochs with the lr ×0.1 once at epoch 180, the translation loss only for
# epochs > 30, the release loss weights below, ResNet-50 + 1×1 conv, head hidden 2048, flows 4 × hidden 1024
# with 2 residual blocks, 2 flow samples per image, the release's L1 offset loss.
#
# Where the paper differs (docs/method.md §6.3, §12), these keys give the paper's version:
#   trainer.max_epochs=128 trainer.drop_lr_at=120 trainer.weight_decay=0 trainer.grad_clip=0  (120 + 8 epochs)
#   losses.offset_loss=paper_l2  losses.loss_gamma_expectation=…  (the paper's L_off and E[‖γ − γ_gt‖₁])
#   model.feature_conv=false model.head_hidden=1024  ([exp] architecture, the paper's 77 M parameters)
# Two deliberate changes from the release (switchable): a sane initial camera (model.init_cam_release=true
# restores [0, 0.75, 2]) and ImageNet normalisation on 0–1 values (data.crop.release_normalisation=true
# restores the release's 0–255 input, needed for the official weights).
#
# Paths: data.real (or --data behave:ROOT), body_model_dir (SMPL-H .npz files) and latent (invoke pca) are
# placeholders; override them on the command line.

data:
  real: [behave:data/BEHAVE]
  augmented: []
  aug_ratio: 0.5          # unused without augmented sources
  min_visible_ratio: 0.3
  crop: {size: 256, padding: 1.2}
  num_workers: 8
  seed: 7
model:
  backbone: resnet50
  feature_conv: true
  head_hidden: 2048
  flow_hidden: 1024
  flow_layers: 4
  flow_blocks: 2
  flow_dropout: 0.5
losses:
  loss_beta: 0.005
  loss_global_orient: 0.01
  loss_body_pose: 0.05
  loss_pose_6d: 0.1
  loss_trans: 0.1
  loss_joint_3d: 0.05
  loss_joint_2d: 0.01
  loss_gamma: 0.1
  loss_offset: 0.01
  object_reproj_loss: 0.01
  loss_theta_nll: 0.001
  loss_gamma_nll: 0.001
  loss_joint_2d_sample: 0.01
  loss_pose_6d_samples: 0.1
  object_sample_reproj_loss: 0.01
  loss_gamma_expectation: 0.0
  trans_begin_epoch: 30
  num_samples: 2
  offset_loss: release_l1
trainer:
  # best.pt by the validation object Chamfer (cm, network mode): val/total jumps when loss_trans switches on.
  best_metric: val/metric/chamfer_object_cm
  lr: 1.0e-4
  weight_decay: 1.0e-4
  grad_clip: 10.0
  batch_size: 32
  drop_last: true
  max_epochs: 200
  drop_lr_at: 180
  lr_drop_factor: 0.1
  seed: 7
  val_batches: 101        # the release logs ≤ 101 test batches after each epoch
  val_metric_samples: 256
  checkpoint_every: 1
  tensorboard: true
  device: auto
  amp: false              # the release trains in float32
latent: out/pca/behave.safetensors
body: smplh
body_model_dir: data/models
