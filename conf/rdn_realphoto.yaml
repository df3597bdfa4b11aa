# The shipped default weights (from_pretrained(), name "realphoto"): the mchan-1 "realphoto_m1" weights
# (conf/rdn_realphoto_m1.yaml) with FEN widened to mchan 2 (twice the channels of every hidden layer; widen_fen
# starts it at the same function, so training begins where the narrow model is), fine-tuned with the same warps on
# the real-photo corpus's train-split photographs. Build the corpus first (rdn-kornia corpus data/corpus, about
# 7 minutes), then
#   rdn-kornia fit --config conf/rdn_realphoto.yaml
# 2 h 52 min on one CPU thread. The shipped weights ran 1,200 steps with max_time 1:25 and were resumed with
#   rdn-kornia fit --config conf/rdn_realphoto.yaml --ckpt_path <run>/checkpoints/last.ckpt
# (the Timer resumes with the checkpoint, so max_time is the total).
trainer:
  default_root_dir: runs/rdn_realphoto
  devices: 1
  max_epochs: 1000
  max_time: "00:02:52:00"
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
    max_angle_deg: 30.0
    min_scale: 0.7
    max_scale: 1.4
    perspective: 0.2
