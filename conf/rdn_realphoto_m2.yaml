# Toward issue 16, an experiment on capacity: the shipped "realphoto" weights with FEN widened to mchan 2 (twice the
# channels of every hidden layer; widen_fen starts it at the same function, so training begins where the shipped
# model is), fine-tuned with the shipped recipe (conf/rdn_realphoto.yaml). Build the corpus first
# (rdn-kornia corpus data/corpus, about 7 minutes), then
#   rdn-kornia fit --config conf/rdn_realphoto_m2.yaml
trainer:
  default_root_dir: runs/rdn_realphoto_m2
  devices: 1
  max_epochs: 1000
  max_time: "00:01:25:00"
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
    max_angle_deg: 30.0
    min_scale: 0.7
    max_scale: 1.4
    perspective: 0.2
