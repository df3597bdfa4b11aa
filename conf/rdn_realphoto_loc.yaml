# Toward issue 16: the mchan-1 "realphoto_m1" weights (the default until stop 14) fine-tuned with the localisation
# loss beside the triplet loss. The triplet loss's negatives lie 8 px or more from the true match, so it never tells
# the true match from a pixel 1-2 px away, which MMA@1 and homography accuracy at 1 px need; the localisation loss
# (rdn_kornia.losses.LocalisationLoss) makes the true match the most similar pixel of the 5 x 5 window around it. The
# warps are the shipped recipe's (conf/rdn_realphoto_m1.yaml). Build the corpus first (rdn-kornia corpus data/corpus,
# about 7 minutes), then
#   rdn-kornia fit --config conf/rdn_realphoto_loc.yaml
trainer:
  default_root_dir: runs/rdn_realphoto_loc
  devices: 1
  max_epochs: 1000
  max_time: "00:01:45:00"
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
  mchan: 1
  lattice: true
  init_weights: realphoto_m1
  safe_radius: 1
  localisation_weight: 0.5
  localisation_radius: 2
  localisation_temperature: 0.05
  localisation_anchors: 64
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
