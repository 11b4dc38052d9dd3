# Fisheye adaptation: teach VGGT wide-angle and fisheye (Kannala-Brandt) cameras, rays past 90 degrees included.
#
# VGGT predicts a pinhole focal length and z-depth, both wrong by construction on fisheye images. This task keeps
# its pose encoding and adds a distortion head (k1..k4, starting at the coefficients that imitate a pinhole, so
# released weights start as VGGT is), reads the depth head as range (distance along the ray), and trains with a
# per-pixel ray-direction loss beside VGGT's camera, range and point losses (vggt_ft/tasks/fisheye/).
#
# As it is, this runs on a fresh machine in a few minutes on a CPU: synthetic fisheye scenes with fields of view
# of 150-220 degrees (no download), the `tiny` backbone from the shipped `tiny-synthetic` weights (the tiny VGGT
# pretrained on synthetic pinhole rooms, standing in for VGGT-1B: README), trained fully. For VGGT-1B on
# ScanNet++ DSLR add configs/data/scannetpp.yaml and configs/paper/fisheye-scannetpp.yaml.
#
#   vggt-ft fit fisheye
#   vggt-ft fit fisheye configs/data/scannetpp.yaml configs/paper/fisheye-scannetpp.yaml --data.root /data/scannetpp \
#     --trainer.devices 8
#
# Predicting the lens, range and points of folders of fisheye photos (an .npz, a .ply point cloud and every
# input rectified to a pinhole view, in runs/fisheye/predictions):
#
#   vggt-ft predict fisheye --ckpt_path runs/fisheye/checkpoints/last.ckpt \
#     --data.init_args.predict=vggt_ft.data.ImageFolders --data.init_args.predict.init_args.folders='[DIR]' \
#     --data.init_args.predict.init_args.size=112

# Known lenses as priors (the scenes' Kannala-Brandt intrinsics as ray maps through zero-initialised adapters,
# each withheld per frame with probability 0.5): add --model.init_args.priors=[intrinsics]. Measured
# (python benchmarks/fisheye_priors.py --steps 300, one checkpoint, validated with the lens given and without;
# median ray error deg / AUC@30 / range AbsRel): given 1.675 / 0.0049 / 0.1064, none 2.815 / 0.0028 / 0.1012,
# this recipe without adapters 2.715 / 0.0111 / 0.1011. Ray error below 0.5x none's: FAIL (0.60x); AUC@30 above
# none's: PASS; range AbsRel at most 1.05x none's: FAIL (1.051x).

seed_everything: 0

model:
  class_path: vggt_ft.tasks.fisheye.FisheyeTask
  init_args:
    backbone:
      class_path: vggt_ft.backbone.VGGTBackbone
      init_args:
        config: tiny               # a preset (tiny, small, vggt-1b) or a config file
        weights: tiny-synthetic    # shipped, VGGT-1B's stand-in; or a file, a folder, a Hub id (facebook/VGGT-1B), null
        heads: [camera, depth, point]
        trainable: full            # frozen | full | last_k | patterns | lora
    loss:
      class_path: vggt_ft.tasks.fisheye.FisheyeLoss
      init_args:
        camera_weight: 5.0         # VGGT's pose-encoding loss (its FoV entries encode the focal length)
        distortion_weight: 5.0     # L1 on k1..k4
        ray_weight: 5.0            # mean angle (radians) between predicted and true per-pixel rays
        range_weight: 1.0          # VGGT's aleatoric depth loss, on range
        point_weight: 1.0          # VGGT's aleatoric point loss
    supervision: ground_truth      # or teacher: label-free (configs/data/fisheye-label-free.yaml)
    optimizer:
      class_path: torch.optim.AdamW
      init_args:
        lr: 1.0e-3                 # a tiny model; fine-tuning VGGT-1B uses 1e-5 .. 5e-5 (the paper preset)
        betas: [0.9, 0.95]
        weight_decay: 0.05
    lr_scheduler:
      class_path: vggt_ft.optim.WarmupCosine
      init_args:
        warmup_steps: 20
        min_lr_ratio: 0.01
    grad_clip:
      backbone.model.aggregator: 1.0
      backbone.model.camera_head: 1.0
      backbone.model.depth_head: 1.0
      backbone.model.point_head: 1.0
      distortion_head: 1.0

data:
  class_path: vggt_ft.data.SceneDataModule
  init_args:
    train:
      class_path: vggt_ft.data.SyntheticScenes
      init_args:
        num_scenes: 256
        seed: 0
        cfg_template: {height: 112, width: 112, num_objects: 4, motion: static, num_tracks: 0,
                       camera: fisheye, fov_deg: 150.0, fov_deg_max: 220.0, max_ray_deg: 120.0}
    val:
      class_path: vggt_ft.data.SyntheticScenes
      init_args:
        num_scenes: 8
        seed: 100000               # scenes never seen in training, all wider than 180 degrees
        cfg_template: {num_frames: 4, height: 112, width: 112, num_objects: 4, motion: static, num_tracks: 0,
                       camera: fisheye, fov_deg: 180.0, fov_deg_max: 220.0, max_ray_deg: 120.0}
    frames: [2, 6]
    max_images: 12
    batch_size: 2
    num_workers: 0

trainer:
  max_steps: 300
  val_check_interval: 100
  precision: 32-true               # bf16-mixed on GPUs (the paper preset)
  accelerator: auto
  devices: 1
  default_root_dir: runs/fisheye         # the run folder: logs, checkpoints/, images/, predictions/
  logger:
    - class_path: vggt_ft.loggers.WandbLogger      # offline unless WANDB_MODE=online or WANDB_API_KEY is set
      init_args: {name: fisheye}
    - class_path: vggt_ft.loggers.CSVLogger         # <run>/csv/version_N/metrics.csv
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint   # the best so far, judged at each validation
      init_args: {filename: "best-{step}", monitor: val/ray_error_median, mode: min, save_top_k: 1}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint   # last.ckpt every 100 steps: --ckpt_path last
      init_args: {save_last: true, save_top_k: 0, every_n_train_steps: 100}
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: step}
    - class_path: vggt_ft.tasks.fisheye.FisheyePredictionWriter   # acts in `predict` only: npz, PLY, rectified PNGs
