# A few minutes on 2 CPU cores: a small RDN (mchan=1) from scratch on the built-in scikit-image photos.
#   rdn-kornia fit --config conf/quickstart.yaml
# Outputs go to runs/quickstart/ (checkpoints/last.ckpt, csv/version_N/metrics.csv, config.yaml).
seed_everything: 0
trainer:
  default_root_dir: runs/quickstart
  accelerator: auto
  devices: 1
  max_epochs: 3
  log_every_n_steps: 5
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
        refresh_rate: 5
model:
  mchan: 1
  lr: 1.0e-3
  lr_step_epochs: 1
  lr_gamma: 0.5
  loss_stride: 8
  min_correspondences: 64
data:
  class_path: rdn_kornia.data.HomographyDataModule
  init_args:
    image_dir: null
    crop_size: 128
    batch_size: 2
    train_pairs: 120
    val_pairs: 12
