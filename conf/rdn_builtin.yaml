# The "builtin" weights: the whole network from scratch on the built-in scikit-image photos, sized to finish on
# 2 CPU cores in under an hour (viewpoint, rotation up to 30 degrees, scale 0.7-1.4 and illumination change).
#   rdn-kornia fit --config conf/rdn_builtin.yaml
# Why these sizes (benchmarks/training_step.py on 2 cores, numbers in docs/results.md): mchan=1 steps faster
# than mchan=2 and mchan=4 at the same crop, so the budget buys that many more steps; 192-px crops in pairs of two
# keep the 64-px HFFM cells meaningful while doubling the pairs seen per pixel computed; safe_radius=1 (one 8-px
# grid cell, not D2-Net's 4) makes the descriptor separate neighbouring grid points, which is what mutual-NN
# matching of two uniform grids has to do. Warps stay at 30 degrees: at 45 degrees / scale 0.6-1.6 from scratch the
# loss sinks to its margin (1.0) and validation precision stops rising after 400 steps.
# What every config shares (seed 0, Adam lr 1e-3, StepLR halving every 10 epochs, last.ckpt + best val/precision
# checkpoints, learning-rate monitor) is set in rdn_kornia.training.RDNLightningCLI: add --print_config to see all.
trainer:
  default_root_dir: runs/rdn_builtin
  devices: 1
  max_epochs: 30
  max_time: "00:00:50:00"
  log_every_n_steps: 20
model:
  mchan: 1
  safe_radius: 1
data:
  class_path: rdn_kornia.data.HomographyDataModule
  init_args:
    crop_size: 192
    batch_size: 2
    train_pairs: 200
    val_pairs: 24
    max_angle_deg: 30.0
    min_scale: 0.7
    max_scale: 1.4
    perspective: 0.2
