# Novel view synthesis: VGGT renders target views from their cameras alone (Plücker-ray tokens), given input
# images without cameras (the paper's VGGT-NVS, trained as LVSM is).
#
# As it is, this runs on a fresh machine in about 3 minutes on a CPU: synthetic objects on white (no download),
# the `tiny-p7` backbone from random init, trained fully, MSE loss only (no LPIPS weights needed). `tiny-p7` is
# `tiny` with 7-px patches (64 tokens a frame at 56 px, not 16) and LayerScale 1.0 (configs/backbone/tiny-p7.yaml).
# Measured, 500 steps on 2 idle cores (python benchmarks/nvs_main_job.py), held-out PSNR on the 8 val scenes:
#   this recipe (tiny-p7, random init)      16.96 dB   183 s   (step 100: 14.85)
#   the same on `tiny`, random init         13.68 dB    93 s   (step 100: 11.76)
#   the same on `tiny`, from tiny-synthetic 11.96 dB   105 s   (the stand-in the geometry, fisheye and dynamic
#                                                               recipes start from: trained for geometry on rooms)
#   nearest input view, no training         15.51 dB           (mean input colour: 9.77)
# Above the nearest input view, so the model uses the target's camera; the renders are the objects' silhouettes
# where they stand in each target view, shaded grey. Colours begin to show only after some 3000 steps (1000: 17.9
# dB, 3000: 18.2). Tried, 500 steps each (one thread, two runs at a time): 7-px patches with LayerScale 0.01 15.46
# dB; tiny-p7 with 96-d tokens 17.12 (1.5x the time), with 4 heads 16.18, at lr 2e-3 15.97; 4-px patches about 4x
# the time a step (stopped). For the paper setup (VGGT-1B weights, 224 px, 4 input views, GSO-style renders,
# LVSM's optimiser, MSE + 0.5 LPIPS, bf16) add `configs/paper/nvs-gso.yaml` and give its data folders.
#
#   vggt-ft fit nvs
#   vggt-ft fit nvs configs/paper/nvs-gso.yaml --data.root /data/objaverse_renders --data.val_root /data/gso
#
# Rendering a folder of images (PNG frames and an MP4 under runs/nvs/predictions, written by the NVSVideoWriter
# callback below): an orbit around the objects (see vggt_ft/tasks/nvs/render.py for the orbit's assumptions),
# or the cameras of a JSON file (add --data.init_args.predict.init_args.cameras_json=cams.json):
#
#   vggt-ft predict nvs --ckpt_path runs/nvs/checkpoints/last.ckpt \
#     --data.init_args.predict=vggt_ft.tasks.nvs.NVSPredictImages \
#     --data.init_args.predict.init_args.images=DIR --data.init_args.predict.init_args.image_size=56
#
# (image_size: the size the model was trained at; the paper preset trains at 224.)

seed_everything: 0

model:
  class_path: vggt_ft.tasks.nvs.NVSTask
  init_args:
    backbone:
      class_path: vggt_ft.backbone.VGGTBackbone
      init_args:
        config: tiny-p7            # a preset (tiny, tiny-p7, small, vggt-1b) or a config file; tiny-p7: see above
        weights: null              # random init (above); or a file, a folder, a Hub id (tiny-synthetic: with config tiny)
        heads: []                  # the aggregator only: the task brings its ray embedding and RGB head
        trainable: full            # frozen | full | last_k | patterns | lora
        grad_checkpointing: false
    loss:
      class_path: vggt_ft.tasks.nvs.NVSLoss
      init_args:
        mse_weight: 1.0
        perceptual_weight: 0.0     # LVSM: 0.5 (LPIPS-VGG; needs torchvision and the VGG16 weights, else it fails at start)
    joint_targets: false           # one sequence per target view, as LVSM (see vggt_ft/tasks/nvs/model.py)
    target_chunk_size: null        # targets per forward pass at evaluation / prediction (null: all)
    optimizer:
      class_path: torch.optim.AdamW
      init_args:
        lr: 1.0e-3                 # from scratch on a tiny model; the paper preset uses LVSM's 4e-4
        betas: [0.9, 0.95]
        weight_decay: 0.05
    lr_scheduler:
      class_path: vggt_ft.optim.WarmupCosine
      init_args:
        warmup_steps: 20
        min_lr_ratio: 0.01
    backbone_lr_mult: 1.0
    grad_clip:                     # LVSM clips all gradients together at 1.0
      "*": 1.0

data:
  class_path: vggt_ft.data.SceneDataModule
  init_args:
    train:
      class_path: vggt_ft.tasks.nvs.SyntheticObjectViews
      init_args:
        num_scenes: 256
        num_context: 4             # input views, as the paper (and LVSM's object setting)
        num_target: 2
        image_size: 56             # small, so a CPU learns it in minutes
        num_objects: 4
        fov_deg: 40.0              # objects fill more of the view than the default 50 degrees
        seed: 0
    val:
      class_path: vggt_ft.tasks.nvs.SyntheticObjectViews
      init_args:
        num_scenes: 8
        num_context: 4
        num_target: 2
        image_size: 56
        num_objects: 4
        fov_deg: 40.0
        seed: 100000               # scenes never seen in training
    frames: null                   # fixed-size batches of whole samples (context + targets)
    batch_size: 4
    num_workers: 0

trainer:
  max_steps: 500
  val_check_interval: 100
  precision: 32-true               # bf16-mixed on GPUs (the paper preset)
  accelerator: auto
  devices: 1
  default_root_dir: runs/nvs        # the run folder: logs, checkpoints/, images/, predictions/
  logger:
    - class_path: vggt_ft.loggers.WandbLogger      # offline unless WANDB_MODE=online or WANDB_API_KEY is set
      init_args: {name: nvs}
    - class_path: vggt_ft.loggers.CSVLogger         # <run>/csv/version_N/metrics.csv
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint   # the best so far, judged at each validation
      init_args: {filename: "best-{step}", monitor: val/psnr, mode: max, save_top_k: 1}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint   # last.ckpt every 100 steps: --ckpt_path last
      init_args: {save_last: true, save_top_k: 0, every_n_train_steps: 100}
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: step}
    - class_path: vggt_ft.tasks.nvs.NVSVideoWriter # acts in `vggt-ft predict` only
      init_args: {fps: 24}
