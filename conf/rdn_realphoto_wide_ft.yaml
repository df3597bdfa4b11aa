# An experiment toward issue 16, not the shipped model: the mchan-1 "realphoto_m1" weights (the default until stop 14)
# fine-tuned further with the benchmark's range of warps and illumination changes (its seeds differ): rotation to 45
# degrees, scale 0.5-2, perspective 0.5, exposure, gamma, colour casts, noise, blur, JPEG and night-like darkening on
# half the views. Unlike conf/rdn_realphoto_wide.yaml it starts from the adapted "realphoto_m1" weights at half the
# learning rate and trains no offset head, so that a wide range is learnt without undoing what the narrow one taught.
#   rdn-kornia corpus data/corpus && rdn-kornia fit --config conf/rdn_realphoto_wide_ft.yaml
trainer:
  default_root_dir: runs/rdn_realphoto_wide_ft
  devices: 1
  max_epochs: 1000
  max_time: "00:02:30:00"
  log_every_n_steps: 20
optimizer:
  class_path: torch.optim.Adam
  init_args:
    lr: 2.5e-4
lr_scheduler:
  class_path: torch.optim.lr_scheduler.StepLR
  init_args:
    step_size: 10
    gamma: 0.5
model:
  mchan: 1
  lattice: true
  init_weights: realphoto_m1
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
