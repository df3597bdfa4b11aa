# The main job's short fit, about 3 minutes on 2 CPU cores: a small RDN (mchan 1, lattice pooling) from scratch on
# the built-in scikit-image photos; its validation precision rises from an untrained network's within the run.
#   rdn-kornia validate --config conf/quickstart.yaml   # val/precision of the untrained start
#   rdn-kornia fit --config conf/quickstart.yaml        # ... and after the short fit
# Outputs go to runs/quickstart/ (checkpoints/last.ckpt, csv/version_N/metrics.csv, config.yaml).
# What every config shares (seed 0, Adam lr 1e-3, StepLR halving every 10 epochs, last.ckpt + best val/precision
# checkpoints, learning-rate monitor) is set in rdn_kornia.training.RDNLightningCLI: add --print_config to see all.
trainer:
  default_root_dir: runs/quickstart
  devices: 1
  max_epochs: 8
  log_every_n_steps: 10
model:
  mchan: 1
  lattice: true
  safe_radius: 1
  min_correspondences: 64
data:
  class_path: rdn_kornia.data.HomographyDataModule
  init_args:
    crop_size: 128
    batch_size: 2
    train_pairs: 120
    val_pairs: 24
