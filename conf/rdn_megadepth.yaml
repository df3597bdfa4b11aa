# The paper's recipe: FEN initialised from R2D2 weights (set model.r2d2_weights; R2D2's weights are CC BY-NC-SA and
# not shipped), HFFM fine-tuned for 50 epochs with Adam, lr 1e-3 halved every 10 epochs, batch 1, 100 pairs per
# scene and epoch, on MegaDepth as prepared by D2-Net.
#   rdn-kornia fit --config conf/rdn_megadepth.yaml --model.r2d2_weights r2d2_WASF_N16.pt --data.init_args.root /data/megadepth
# What every config shares (seed 0, Adam lr 1e-3, StepLR halving every 10 epochs, last.ckpt + best val/precision
# checkpoints, learning-rate monitor) is set in rdn_kornia.training.RDNLightningCLI: add --print_config to see all.
trainer:
  default_root_dir: runs/rdn_megadepth
  max_epochs: 50
  log_every_n_steps: 50
model:
  mchan: 4
  r2d2_weights: null
  freeze_fen: true
data:
  class_path: rdn_kornia.data.MegaDepthDataModule
  init_args:
    root: data/megadepth
    train_scenes: data/megadepth/train_scenes.txt
    val_scenes: data/megadepth/valid_scenes.txt
    crop_size: 256
    batch_size: 1
    num_workers: 4
    pairs_per_scene: 100
    val_pairs_per_scene: 10
    min_overlap: 0.5
    max_overlap: 1.0
