# mchan 1 (a third of FEN's float32 time at mchan 2) and a fusion of width 64 (half the head's cost per point),
# distilled from the shipped default ("realphoto_wide_m2") while trained with the triplet loss on the parallax mix of
# conf/rdn_parallax.yaml: half of every epoch's pairs are rendered 3D scenes, half homographies of the same photos
# with the default's warps. Render the scenes first:
#   rdn-kornia corpus data/corpus && rdn-kornia render-scenes data/parallax --photos data/corpus
#   rdn-kornia fit --config conf/rdn_parallax_m1.yaml
# The student starts from "realphoto_m1" (mchan 1; its fusion afresh, being narrower); model.distill_weight weighs
# the mean 1 - cos between its descriptors and the teacher's at the loss's points. Validation (val/precision, the
# checkpoint choice) mixes the renders textured with held-out photos and the homographies of the held-out photos;
# whether the result replaces the default is decided on the pose benchmark's validation scenes and the homography
# benchmarks (docs/weights.md).
trainer:
  default_root_dir: runs/rdn_parallax_m1
  devices: 1
  max_epochs: 1000
  max_time: "00:01:40:00"
  log_every_n_steps: 20
optimizer:
  class_path: torch.optim.Adam
  init_args:
    lr: 5.0e-4
lr_scheduler:
  class_path: torch.optim.lr_scheduler.StepLR
  init_args:
    step_size: 12
    gamma: 0.5
model:
  mchan: 1
  lattice: true
  fusion_dim: 64
  init_weights: realphoto_m1
  teacher_weights: realphoto_wide_m2
  distill_weight: 1.0
  safe_radius: 1
data:
  class_path: rdn_kornia.data.MixedDataModule
  init_args:
    batch_size: 2
    sources:
      - class_path: rdn_kornia.data.MegaDepthDataModule
        init_args:
          root: data/parallax
          train_scenes: data/parallax/train_scenes.txt
          val_scenes: data/parallax/valid_scenes.txt
          crop_size: 192
          pairs_per_scene: 1
          val_pairs_per_scene: 3
          min_overlap: 0.25
          max_overlap: 0.95
          max_scale_ratio: 3.0
      - class_path: rdn_kornia.data.HomographyDataModule
        init_args:
          image_dir: data/corpus
          crop_size: 192
          train_pairs: 200
          val_pairs: 48
          max_angle_deg: 45.0
          min_scale: 0.5
          max_scale: 2.0
          perspective: 0.5
          max_translation: 0.15
