# The shipped default ("realphoto_wide_m2") with a matchability head trained beside its frozen descriptors: FEN and
# HFFM stay as shipped (the same descriptors), and the head learns from FEN's descriptor at each correspondence
# whether the correspondence is matchable (its positive nearer than the hardest negative of either image). The pairs
# are conf/rdn_parallax.yaml's mix: half rendered 3D scenes, half homographies of the same photos with the default's
# warps. Render the scenes first:
#   rdn-kornia corpus data/corpus && rdn-kornia render-scenes data/parallax --photos data/corpus
#   rdn-kornia fit --config conf/rdn_matchability.yaml
# The checkpoint is chosen by val/matchability_ap on the mixed validation pairs (renders textured with held-out
# photos, homographies of the held-out photos); what the score buys is measured on the pose benchmark's validation
# scenes (docs/weights.md), never on its test scenes.
trainer:
  default_root_dir: runs/rdn_matchability
  devices: 1
  max_epochs: 1000
  max_time: "00:00:20:00"
  log_every_n_steps: 20
checkpoint:
  monitor: val/matchability_ap
  mode: max
optimizer:
  class_path: torch.optim.Adam
  init_args:
    lr: 1.0e-3
lr_scheduler:
  class_path: torch.optim.lr_scheduler.StepLR
  init_args:
    step_size: 8
    gamma: 0.5
model:
  mchan: 2
  lattice: true
  init_weights: realphoto_wide_m2
  matchability: true
  freeze_descriptor: true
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
