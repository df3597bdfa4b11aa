# The shipped default, "realphoto_wide_m2" (from_pretrained()): the "realphoto" weights (conf/rdn_realphoto.yaml)
# fine-tuned on the real-photo benchmark's range of warps (its seeds differ): rotation to 45 degrees, scale 0.5-2,
# perspective 0.5, translation to 0.15, with the default's photometric changes. The best of 5,800 steps by val/precision
# (5,796) is ahead of "realphoto" on the real-photo benchmark's viewpoint pairs and on both splits together at every
# MMA and homography-accuracy threshold, a little behind on its illumination pairs (docs/results.md).
#   rdn-kornia corpus data/corpus && rdn-kornia fit --config conf/rdn_realphoto_wide_m2.yaml
# A run stopped early resumes with --ckpt_path <run>/checkpoints/last.ckpt (the Timer counts the total); the shipped
# run was stopped at 1,600 and 3,300 steps and resumed.
trainer:
  default_root_dir: runs/rdn_realphoto_wide_m2
  devices: 1
  max_epochs: 1000
  max_time: "00:03:10:00"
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
