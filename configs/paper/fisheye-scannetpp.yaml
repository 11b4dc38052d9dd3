# VGGT-1B adapted to fisheye lenses on ScanNet++ DSLR, layered on recipes/fisheye.yaml and the data preset:
#
#   vggt-ft fit fisheye configs/data/scannetpp.yaml configs/paper/fisheye-scannetpp.yaml --data.root /data/scannetpp \
#     --trainer.devices 8
#
# Policy: LoRA (rank 16) on every aggregator block and the camera trunk, with VGGT's camera, depth and point
# heads and the new distortion head trained in full. Why not the frozen aggregator of the geometry preset: a
# fisheye lens changes what a patch looks like (local stretching grows with the ray angle) and how far apart
# two patches' rays are, so both the frame-wise blocks (patch appearance) and the global blocks (cross-view
# geometry) must move; the heads alone cannot undo features computed for pinhole patches. Why not full
# fine-tuning: ScanNet++ DSLR has one lens model and ~280 training scenes, where 1.2B free parameters forget
# the pinhole prior the teacher and every other dataset rely on; LoRA keeps the released weights intact (a
# merged export is a plain VGGT checkpoint) at ~1 % of the parameters. The dense heads start from the released
# weights; the depth head learns range instead of z, which is why it trains in full.
# lr: AdamW 5e-5 for the heads (the reference fine-tuning rate), x2 for the LoRA adapters (backbone_lr_mult),
# 5 % warm-up then cosine, each module clipped at norm 1.0, bf16 autocast, 2-24 frames under 48 images per GPU.
#
# At this size on a CPU (random VGGT-1B, float32, the smallest inputs its data take), one training step peaks at
# 7.9 GB resident, 95 M backbone parameters training: benchmarks/presets_full_size.py
# (tests/test_presets_full_size.py runs that step). Real image sizes add activations; bf16 autocast shrinks those,
# not the float32 parameters, gradients and AdamW moments.
model:
  init_args:
    backbone:
      init_args:
        config: vggt-1b
        weights: facebook/VGGT-1B      # or a local model.safetensors
        heads: [camera, depth, point]
        trainable: lora
        lora: {rank: 16, alpha: 32.0, targets: [qkv, proj, mlp], camera_trunk: true}
        grad_checkpointing: true
    optimizer:
      class_path: torch.optim.AdamW
      init_args: {lr: 5.0e-5, weight_decay: 0.05, betas: [0.9, 0.999]}
    lr_scheduler:
      class_path: vggt_ft.optim.WarmupCosine
      init_args: {warmup_steps: 500, min_lr_ratio: 2.0e-4}
    backbone_lr_mult: 2.0
    distortion_gain: 1.0               # VGGT-1B's head (hidden 512) would move theta_d(90)/theta ~0.1 a step at 10
    grad_clip:                         # replaces the recipe's: every trained module at norm 1.0
      backbone.model.aggregator: 1.0   # the LoRA adapters
      backbone.model.camera_head: 1.0
      backbone.model.depth_head: 1.0
      backbone.model.point_head: 1.0
      distortion_head: 1.0

data:
  init_args:
    frames: [2, 24]
    max_images: 48
    num_workers: 8

trainer:
  max_steps: 10000
  val_check_interval: 500
  precision: bf16-mixed
  accelerator: gpu
  default_root_dir: runs/fisheye-vggt1b-scannetpp
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint   # the best so far, judged at each validation
      init_args: {filename: "best-{step}", monitor: val/ray_error_median, mode: min, save_top_k: 1}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint   # last.ckpt every 500 steps: --ckpt_path last
      init_args: {save_last: true, save_top_k: 0, every_n_train_steps: 500}
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: step}
