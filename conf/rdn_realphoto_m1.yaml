# The mchan-1 real-photo weights (from_pretrained("realphoto_m1"); the faster option, and the start of
# conf/rdn_realphoto.yaml): a lattice model (HFFM pools FEN's stride-4 grid,
# so inference runs FEN on that grid only) fine-tuned from the "builtin" weights on the real-photo corpus's
# train-split photographs (never its test photos, never the reserved evaluation sets). Build the corpus first
# (rdn-kornia corpus data/corpus, about 7 minutes), then
#   rdn-kornia fit --config conf/rdn_realphoto_m1.yaml
# One hour on 2 CPU cores (the shipped weights: 1,800 steps, 50 min). The warps are those of conf/rdn_builtin.yaml
# (30 degrees, scale 0.7-1.4); conf/rdn_realphoto_wide_m2.yaml trains on the real-photo benchmark's wider range.
trainer:
  default_root_dir: runs/rdn_realphoto_m1
  devices: 1
  max_epochs: 1000
  max_time: "00:01:00:00"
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
    max_angle_deg: 30.0
    min_scale: 0.7
    max_scale: 1.4
    perspective: 0.2
