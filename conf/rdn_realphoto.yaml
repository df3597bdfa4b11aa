# The "realphoto" weights (from_pretrained("realphoto"), the start of the default): the mchan-1 "realphoto_m1" weights
# (conf/rdn_realphoto_m1.yaml) with FEN widened to mchan 2 (twice the channels of every hidden layer; widen_fen
# starts it at the same function, so training begins where the narrow model is), fine-tuned with the same warps on
# the real-photo corpus's train-split photographs. Build the corpus first (rdn-kornia corpus data/corpus, about
# 7 minutes), then two stages (their commands are in the weights' record, rdn_kornia/pretrained/rdn_realphoto.json):
#   rdn-kornia fit --config conf/rdn_realphoto.yaml
#   rdn-kornia fit --config conf/rdn_realphoto.yaml --model.init_weights <best .ckpt of the first> \
#       --optimizer.init_args.lr 2.5e-4 --trainer.max_time 00:01:36:00 --trainer.default_root_dir runs/rdn_realphoto_long
# The second stage starts from the first stage's best checkpoint (1,200 steps, 1 h 7 min on one thread beside another
# run) with a fresh optimizer at half the learning rate, where StepLR would have taken the first at epoch 15.
# A stage stopped early resumes with
#   rdn-kornia fit --config conf/rdn_realphoto.yaml --ckpt_path <run>/checkpoints/last.ckpt
# (the Timer resumes with the checkpoint, so max_time is the total).
trainer:
  default_root_dir: runs/rdn_realphoto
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
