# Priors: VGGT given what a user already knows (intrinsics, poses, depth: each optional per frame), fed in through
# zero-initialised adapters on the patch tokens (vggt_ft.tasks.priors; at initialisation, and with no prior given,
# VGGT's outputs are unchanged). The geometry task's losses and metrics on the same outputs.
#
# As it is, this runs on a fresh machine in a few minutes on a CPU: synthetic scenes whose cameras and depth are
# known, the `tiny` backbone from the shipped `tiny-synthetic` weights (VGGT-1B's stand-in: README), trained fully
# with the adapters, as the geometry recipe trains it. In training each prior of each frame is withheld with
# probability drop_probability and depth is thinned to depth_density of its pixels (a sparse sensor); validation
# gives every frame eval_priors (set `--model.init_args.eval_priors=[]` to score the same checkpoint without them).
# The network's outputs stay in VGGT's normalised scale (no encoding carries a metric scale); `vggt-ft infer` moves
# them to the priors' unit and world frame afterwards.
#
#   vggt-ft fit priors
#
# Measured (python benchmarks/priors_learning.py --steps N, its margins stated in it before the run): one
# checkpoint of this recipe on its 8 held-out scenes, each prior given to every frame (depth at 1 % of the pixels,
# as in training), against none given and against the geometry recipe (the same model, data and steps, no
# adapters). AbsRel / AUC@30:
#                         300 steps          1000 steps
#   geometry recipe       0.1039 / 0.0326    0.0899 / 0.2035
#   none given            0.1055 / 0.1229    0.0958 / 0.1819
#   intrinsics            0.1053 / 0.1201    0.0957 / 0.1847    AUC above none's: FAIL at 300, PASS at 1000
#   pose                  0.1055 / 0.1424    0.0974 / 0.7521    AUC above none's by >= 0.05: FAIL, PASS
#   depth (1 %)           0.0833 / 0.1049    0.0688 / 0.1264    AbsRel below 0.9x none's: PASS, PASS
#   all                   0.0828 / 0.1431    0.0693 / 0.7493    both better than the geometry recipe: PASS, PASS
# AUC@30 at 300 steps swings with small changes (the geometry recipe, unchanged, gave 0.082 in an earlier
# session's run); one with depth encoded without the patch mean gave pose 0.281 against 0.061. Metric scale
# (300 steps, scenes in metres x 2.5, the outputs moved as `vggt-ft infer` moves them): depth given, median
# scale error 0.0007: PASS (< 5 %); poses alone (the parallax the given poses put between the predicted depth
# maps: vggt_ft/tasks/priors/inference.py), 0.133: FAIL (< 10 %; fitting the predicted centres, as before, gave
# 5 of 8 scenes no scale); at 1000 steps 0.089: PASS (the fit: 0.090). With the aggregator frozen
# (trainable: frozen, adapters and heads only) no prior helped in 300 steps (pose: AUC@30 0.044 against 0.086;
# measured before the patch mean).
# `vggt-ft infer --intrinsics / --poses / --depth` takes this recipe's export and answers in the priors' unit
# (README: Known intrinsics, poses and depth).

seed_everything: 0

model:
  class_path: vggt_ft.tasks.priors.PriorsTask
  init_args:
    priors: [intrinsics, pose, depth]
    eval_priors: [intrinsics, pose, depth]
    drop_probability: 0.5
    depth_density: 0.01            # 1 % of the valid pixels: a sparse depth sensor
    backbone:
      class_path: vggt_ft.backbone.VGGTBackbone
      init_args:
        config: tiny               # a preset (tiny, small, vggt-1b) or a config file
        weights: tiny-synthetic    # shipped, VGGT-1B's stand-in; or a file, a folder, a Hub id (facebook/VGGT-1B), null
        heads: [camera, depth, point]
        trainable: full            # frozen: only the adapters and the heads train (not enough here: see above)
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
        lr: 1.0e-3                 # a tiny model
        betas: [0.9, 0.95]
        weight_decay: 0.05
    lr_scheduler:
      class_path: vggt_ft.optim.WarmupCosine
      init_args:
        warmup_steps: 20
        min_lr_ratio: 0.01
    grad_clip:                     # max gradient norm per module
      prior_encoder: 1.0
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
    max_images: 12
    batch_size: 2
    num_workers: 0

trainer:
  max_steps: 300
  val_check_interval: 100
  precision: 32-true
  accelerator: auto
  devices: 1
  default_root_dir: runs/priors          # the run folder: logs, checkpoints/, images/
  logger:
    - class_path: vggt_ft.loggers.WandbLogger      # offline unless WANDB_MODE=online or WANDB_API_KEY is set
      init_args: {name: priors}
    - class_path: vggt_ft.loggers.CSVLogger         # <run>/csv/version_N/metrics.csv
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint   # the best so far, judged at each validation
      init_args: {filename: "best-{step}", monitor: val/abs_rel, mode: min, save_top_k: 1}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint   # last.ckpt every 100 steps: --ckpt_path last
      init_args: {save_last: true, save_top_k: 0, every_n_train_steps: 100}
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: step}
    - class_path: vggt_ft.tasks.geometry.GeometryPredictionWriter   # acts in `predict` only: npz, PLY, GLB, PNGs
      init_args: {conf_percentile: 50.0}   # (photo folders: ImageFolders' intrinsics=FILE gives their cameras,
                                           # with eval_priors=[intrinsics]; or eval_priors=[]; or `vggt-ft infer`)
