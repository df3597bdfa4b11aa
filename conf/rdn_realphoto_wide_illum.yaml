# An experiment of stop 17, not shipped: the recipe of "realphoto_wide_m2" (the "realphoto" weights fine-tuned on the
# real-photo benchmark's range of warps: rotation to 45 degrees, scale 0.5-2, perspective 0.5, translation to 0.15) with
# the strong photometric changes from the first step: each view takes, with probability 0.25, exposure, gamma and a
# colour cast followed by noise, blur, JPEG or night-like darkening (rdn_kornia.data.illumination), else the mild default.
# Its 4,630 steps (1 h 50 min, the best by val/precision at 4,500) raised real-photo illumination MMA@1/3 to 0.877/0.989
# (the default: 0.865/0.973) but lowered viewpoint MMA@1/3 to 0.654/0.892 (0.696/0.927): benchmarks/RESULTS.md, stop 17.
#   rdn-kornia corpus data/corpus && rdn-kornia fit --config conf/rdn_realphoto_wide_illum.yaml
# A run stopped early resumes with --ckpt_path <run>/checkpoints/last.ckpt (the Timer counts the total).
trainer:
  default_root_dir: runs/rdn_realphoto_wide_illum
  devices: 1
  max_epochs: 1000
  max_time: "00:01:50:00"
  log_every_n_steps: 20
optimizer:
  class_path: torch.optim.Adam
  init_args:
    lr: 2.5e-4
lr_scheduler:
  class_path: torch.optim.lr_scheduler.StepLR
  init_args:
    step_size: 15
    gamma: 0.5
model:
  mchan: 2
  lattice: true
  init_weights: realphoto
  safe_radius: 1
data:
  class_path: rdn_kornia.data.HomographyDataModule
  init_args:
    image_dir: data/corpus
    crop_size: 192
    batch_size: 2
    train_pairs: 200
    val_pairs: 48
    max_angle_deg: 45.0
    min_scale: 0.5
    max_scale: 2.0
    perspective: 0.5
    max_translation: 0.15
    illumination: 0.25
