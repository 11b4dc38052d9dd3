# Non-rigid adaptation: VGGT on moving and deforming scenes.
#
# VGGT assumes one rigid world; here frame t's point map is trained on where its pixels are at time t, a
# dynamic-mask head says what moves and biases global attention away from it (PAGE4D), and moving pixels are
# reweighted in the aleatoric losses so they are not given up (St4RTrack) (vggt_ft/tasks/dynamic/).
#
# As it is, this runs on a fresh machine in a few minutes on a CPU: synthetic scenes whose objects move and
# deform, mixed with static ones (exact time-varying ground truth, no download), the `tiny` backbone from the
# shipped `tiny-synthetic` weights (the tiny VGGT pretrained on static synthetic rooms, standing in for VGGT-1B:
# README), trained fully.
# For VGGT-1B with PAGE4D's policy on PointOdyssey add configs/data/pointodyssey.yaml and
# configs/paper/dynamic-pointodyssey.yaml; evaluation presets: configs/data/{sintel,bonn,tum-dynamic}.yaml.
#
#   vggt-ft fit dynamic
#   vggt-ft fit dynamic configs/data/pointodyssey.yaml configs/paper/dynamic-pointodyssey.yaml \
#     --data.root /data/point_odyssey --trainer.devices 8
#
# Predicting cameras, depth, points and dynamic masks of a folder of video frames (an .npz, per-frame PLYs and
# an MP4 of depth and mask beside the input, in runs/dynamic/predictions):
#
#   vggt-ft predict dynamic --ckpt_path runs/dynamic/checkpoints/last.ckpt \
#     --data.init_args.predict=vggt_ft.data.ImageFolders --data.init_args.predict.init_args.folders='[DIR]' \
#     --data.init_args.predict.init_args.size=112
#   vggt-ft view runs/dynamic/predictions          # in the browser, frame by frame

seed_everything: 0

model:
  class_path: vggt_ft.tasks.dynamic.DynamicTask
  init_args:
    backbone:
      class_path: vggt_ft.backbone.VGGTBackbone
      init_args:
        config: tiny               # a preset (tiny, small, vggt-1b) or a config file
        weights: tiny-synthetic    # shipped, VGGT-1B's stand-in; or a file, a folder, a Hub id (facebook/VGGT-1B), null
        heads: [camera, depth, point]
        trainable: full            # frozen | full | last_k | patterns | lora (PAGE4D's blocks 10-19: the paper preset)
    loss:
      class_path: vggt_ft.tasks.dynamic.DynamicLoss
      init_args:
        camera_weight: 5.0
        depth_weight: 1.0
        point_weight: 1.0          # on time-varying point maps
        mask_weight: 0.5           # BCE of the dynamic mask where it is known
        dynamic_weight: 3.0        # confidence-term weight of moving pixels (St4RTrack); 1 = VGGT's loss
        dynamic_rule: mask         # mask | mean | p75: which pixels count as moving (masks, or motion thresholds)
    mask_block: null               # null: PAGE4D's global blocks 10-19 of 24, scaled to the backbone's depth
    bias_blocks: null
    optimizer:
      class_path: torch.optim.AdamW
      init_args:
        lr: 1.0e-3                 # a tiny model; PAGE4D fine-tunes VGGT-1B at 1e-5 (the paper preset)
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
      mask_head: 1.0

data:
  class_path: vggt_ft.data.SceneDataModule
  init_args:
    train:                         # half deforming, half static scenes: moving things without forgetting the
      class_path: vggt_ft.data.SceneMixture   # static world (benchmarks/dynamic_learning.py: static region 0.96x
      init_args:                               # the static-trained baseline's error with the mix, 1.13x without)
        datasets:
          - class_path: vggt_ft.data.SyntheticScenes
            init_args:
              num_scenes: 128
              seed: 0
              cfg_template: {height: 112, width: 112, num_objects: 4, motion: deform, num_tracks: 0}
          - class_path: vggt_ft.data.SyntheticScenes
            init_args:
              num_scenes: 128
              seed: 50000
              cfg_template: {height: 112, width: 112, num_objects: 4, motion: static, num_tracks: 0}
    val:
      class_path: vggt_ft.data.SyntheticScenes
      init_args:
        num_scenes: 8
        seed: 100000               # scenes never seen in training
        cfg_template: {num_frames: 4, height: 112, width: 112, num_objects: 4, motion: deform, num_tracks: 0}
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
  default_root_dir: runs/dynamic         # the run folder: logs, checkpoints/, images/, predictions/
  logger:
    - class_path: vggt_ft.loggers.WandbLogger      # offline unless WANDB_MODE=online or WANDB_API_KEY is set
      init_args: {name: dynamic}
    - class_path: vggt_ft.loggers.CSVLogger         # <run>/csv/version_N/metrics.csv
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint   # the best so far, judged at each validation
      init_args: {filename: "best-{step}", monitor: val/point_error_dynamic, mode: min, save_top_k: 1}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint   # last.ckpt every 100 steps: --ckpt_path last
      init_args: {save_last: true, save_top_k: 0, every_n_train_steps: 100}
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: step}
    - class_path: vggt_ft.tasks.dynamic.DynamicPredictionWriter   # acts in `predict` only: npz, PLY per frame, MP4
