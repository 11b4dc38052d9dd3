# The shipped stand-in for VGGT-1B (`weights: tiny-synthetic`): the tiny VGGT trained from random init on the
# synthetic rooms with all four of VGGT's heads (cameras, depth, points, tracks), layered on recipes/geometry.yaml.
# `python tools/make_tiny_synthetic.py` runs it, exports the weights (float16) into the package and records its
# metrics; it stands for what VGGT-1B is to a user: a model that already knows geometry, trained on static
# pinhole scenes (moving scenes and fisheye lenses are what the dynamic and fisheye recipes add).
#
#   vggt-ft fit geometry configs/pretrain/tiny-synthetic.yaml
model:
  init_args:
    backbone:
      init_args:
        config: tiny
        weights: null              # from random init: this is the pretraining
        heads: [camera, depth, point, track]
        trainable: full
    loss:
      init_args: {camera_weight: 5.0, depth_weight: 1.0, point_weight: 1.0, track_weight: 0.05}
    num_query_points: 32
    optimizer:
      class_path: torch.optim.AdamW
      init_args: {lr: 1.0e-3, betas: [0.9, 0.95], weight_decay: 0.05}
    lr_scheduler:
      class_path: vggt_ft.optim.WarmupCosine
      init_args: {warmup_steps: 50, min_lr_ratio: 0.02}
    grad_clip:
      backbone.model.aggregator: 1.0
      backbone.model.camera_head: 1.0
      backbone.model.depth_head: 1.0
      backbone.model.point_head: 1.0
      backbone.model.track_head: 1.0

data:
  init_args:
    train:
      class_path: vggt_ft.data.SyntheticScenes
      init_args:
        num_scenes: 4096
        seed: 7                    # not the recipes' training seeds (0) nor their validation seeds (100000)
        cfg_template: {height: 112, width: 112, num_objects: 4, motion: static, num_tracks: 64}
    val:
      class_path: vggt_ft.data.SyntheticScenes
      init_args:
        num_scenes: 16
        seed: 200000
        cfg_template: {num_frames: 4, height: 112, width: 112, num_objects: 4, motion: static, num_tracks: 64}
    frames: [2, 4]
    max_images: 8
    batch_size: 2

trainer:
  max_steps: 1000
  val_check_interval: 500
  default_root_dir: runs/pretrain-tiny-synthetic
  logger:
    - class_path: vggt_ft.loggers.CSVLogger
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {save_last: true, save_top_k: 0, every_n_train_steps: 500}
