# Geometry fine-tuning: VGGT's camera, depth and point heads on scenes with ground truth.
#
# As it is, this runs on a fresh machine in a few minutes on a CPU: synthetic scenes (no download), the
# `tiny` backbone from the shipped `tiny-synthetic` weights (the tiny VGGT pretrained on other synthetic rooms,
# standing in for VGGT-1B: README), trained fully. For the paper setup (VGGT-1B weights, frozen aggregator,
# bf16, 2-24 frames, the reference's learning rate) add `configs/paper/geometry-finetune.yaml`; for your own
# COLMAP scenes add `configs/data/colmap.yaml` and `--data.root DIR` (a scene folder, or a folder of them).
#
#   vggt-ft fit geometry
#   vggt-ft fit geometry configs/paper/geometry-finetune.yaml --trainer.devices 8
#
# Predicting cameras, depth and points for folders of your photos (per folder an .npz, a coloured point cloud
# .ply, camera frusta _cameras.ply, both in a .glb, and depth / confidence PNGs, written by the
# GeometryPredictionWriter callback below into runs/geometry/predictions), then looking at them in the browser:
#
#   vggt-ft predict geometry --ckpt_path runs/geometry/checkpoints/last.ckpt \
#     --data.init_args.predict=vggt_ft.data.ImageFolders --data.init_args.predict.init_args.folders='[DIR]' \
#     --data.init_args.predict.init_args.size=112
#   vggt-ft view runs/geometry/predictions

seed_everything: 0

model:
  class_path: vggt_ft.tasks.geometry.GeometryTask
  init_args:
    backbone:
      class_path: vggt_ft.backbone.VGGTBackbone
      init_args:
        config: tiny               # a preset (tiny, small, vggt-1b) or a config file
        weights: tiny-synthetic    # shipped, VGGT-1B's stand-in; or a file, a folder, a Hub id (facebook/VGGT-1B), null
        heads: [camera, depth, point]
        trainable: full            # frozen | full | last_k | patterns | lora
        grad_checkpointing: false
    loss:
      class_path: vggt_ft.tasks.geometry.GeometryLoss
      init_args:
        camera_weight: 5.0
        depth_weight: 1.0
        point_weight: 1.0
    optimizer:
      class_path: torch.optim.AdamW
      init_args:
        lr: 1.0e-3                 # a tiny model; fine-tuning VGGT-1B uses 5e-5 (the paper preset)
        betas: [0.9, 0.95]
        weight_decay: 0.05
    lr_scheduler:
      class_path: vggt_ft.optim.WarmupCosine
      init_args:
        warmup_steps: 20
        min_lr_ratio: 0.01
    backbone_lr_mult: 1.0
    grad_clip:                     # max gradient norm per module (the reference clips each at 1.0)
      backbone.model.aggregator: 1.0
      backbone.model.camera_head: 1.0
      backbone.model.depth_head: 1.0
      backbone.model.point_head: 1.0

data:
  class_path: vggt_ft.data.SceneDataModule
  init_args:
    train:
      class_path: vggt_ft.data.SyntheticScenes
      init_args:
        num_scenes: 256
        seed: 0
        cfg_template: {height: 112, width: 112, num_objects: 4, motion: static, num_tracks: 0}
    val:
      class_path: vggt_ft.data.SyntheticScenes
      init_args:
        num_scenes: 8
        seed: 100000               # scenes never seen in training
        cfg_template: {num_frames: 4, height: 112, width: 112, num_objects: 4, motion: static, num_tracks: 0}
    frames: [2, 6]                 # frames per training scene, drawn per batch
    max_images: 12                 # images per batch: 6 scenes of 2 frames ... 2 scenes of 6 frames
    batch_size: 2
    num_workers: 0

trainer:
  max_steps: 300
  val_check_interval: 100
  precision: 32-true               # bf16-mixed on GPUs (the paper preset)
  accelerator: auto
  devices: 1
  default_root_dir: runs/geometry        # the run folder: logs, checkpoints/, images/, predictions/
  logger:
    - class_path: vggt_ft.loggers.WandbLogger      # offline unless WANDB_MODE=online or WANDB_API_KEY is set
      init_args: {name: geometry}
    - class_path: vggt_ft.loggers.CSVLogger         # <run>/csv/version_N/metrics.csv
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint   # the best so far, judged at each validation
      init_args: {filename: "best-{step}", monitor: val/abs_rel, mode: min, save_top_k: 1}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint   # last.ckpt every 100 steps: --ckpt_path last
      init_args: {save_last: true, save_top_k: 0, every_n_train_steps: 100}
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: step}
    - class_path: vggt_ft.tasks.geometry.GeometryPredictionWriter   # acts in `predict` only: npz, PLY, GLB, PNGs
      init_args: {conf_percentile: 50.0}   # points at or below the scene's median confidence are left out
