# An experiment toward issue 16, not the shipped model: conf/rdn_realphoto_m1.yaml with warps and illumination changes
# that cover the real-photo benchmark's range (its seeds differ): rotation to 45 degrees, scale 0.5-2, perspective
# 0.5, exposure, gamma, colour casts, noise, blur, JPEG and night-like darkening on half the views; and the learned
# sub-pixel offset head trained beside the descriptors (a second loss). Stopped after 1,400 steps (56 min): at
# 1,300 steps it was below the "realphoto_m1" weights on both benchmarks (benchmarks/RESULTS.md, stop 11).
#   rdn-kornia corpus data/corpus && rdn-kornia fit --config conf/rdn_realphoto_wide.yaml
trainer:
  default_root_dir: runs/rdn_realphoto_wide
  devices: 1
  max_epochs: 1000
  max_time: "00:01:35:00"
  log_every_n_steps: 20
optimizer:
  class_path: torch.optim.Adam
  init_args:
    lr: 5.0e-4
lr_scheduler:
  class_path: torch.optim.lr_scheduler.StepLR
  init_args:
    step_size: 15
    gamma: 0.5
model:
  mchan: 1
  lattice: true
  offset_head: true
  offset_weight: 0.5
  init_weights: builtin
  safe_radius: 1
data:
  class_path: rdn_kornia.data.HomographyDataModule
  init_args:
    image_dir: data/corpus
    crop_size: 192
    batch_size: 2
    train_pairs: 200
    val_pairs: 48
    illumination: 0.5
    max_angle_deg: 45.0
    min_scale: 0.5
    max_scale: 2.0
    perspective: 0.5
