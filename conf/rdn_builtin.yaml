# The shipped default model: the whole network from scratch on the built-in scikit-image photos, sized to finish on
# 2 CPU cores in about an hour (strong viewpoint, rotation, scale and illumination change).
#   rdn-kornia fit --config conf/rdn_builtin.yaml
seed_everything: 0
trainer:
  default_root_dir: runs/rdn_builtin
  accelerator: auto
  devices: 1
  max_epochs: 24
  log_every_n_steps: 20
  callbacks:
    - class_path: rdn_kornia.training.RunCheckpoint
      init_args:
        save_last: true
        monitor: val/precision@3
        mode: max
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: epoch
    - class_path: lightning.pytorch.callbacks.TQDMProgressBar
      init_args:
        refresh_rate: 20
model:
  mchan: 1
  lr: 1.0e-3
  lr_step_epochs: 8
  lr_gamma: 0.5
  loss_stride: 8
  min_correspondences: 128
data:
  class_path: rdn_kornia.data.HomographyDataModule
  init_args:
    image_dir: null
    crop_size: 256
    batch_size: 1
    train_pairs: 200
    val_pairs: 30
    max_angle_deg: 45.0
    min_scale: 0.6
    max_scale: 1.6
    perspective: 0.3
