# VGGT-1B adapted to dynamic scenes with PAGE4D's policy, layered on recipes/dynamic.yaml and the data preset:
#
#   vggt-ft fit dynamic configs/data/pointodyssey.yaml configs/paper/dynamic-pointodyssey.yaml \
#     --data.root /data/point_odyssey --trainer.devices 8
#
# PAGE4D (Zhou et al., "PAGE-4D: Disentangled Pose and Geometry Estimation for 4D Perception"): the released
# VGGT-1B with the middle of the aggregator unfrozen (frame and global blocks 10-19 of 24; the early blocks that
# see appearance and the late ones that feed the heads stay frozen), a dynamic-mask head that biases global
# attention in those blocks, AdamW lr 1e-5 for the unfrozen blocks and heads, 2e-5 for the mask head, weight
# decay 0.01. The camera, depth and point heads train with the blocks. The mask head's rate is the base rate
# here and the backbone's is half of it (backbone_lr_mult: 0.5): vggt-ft's groups are backbone / heads, so
# VGGT's heads also train at 2e-5 (PAGE4D: 1e-5), the one deviation.
#
# At this size on a CPU (random VGGT-1B, float32, the smallest inputs its data take), one training step peaks at
# 11.9 GB resident, 533 M backbone parameters training: benchmarks/presets_full_size.py
# (tests/test_presets_full_size.py runs that step). Real image sizes add activations; bf16 autocast shrinks those,
# not the float32 parameters, gradients and AdamW moments.
model:
  init_args:
    backbone:
      init_args:
        config: vggt-1b
        weights: facebook/VGGT-1B      # or a local model.safetensors
        heads: [camera, depth, point]
        trainable: patterns
        patterns: ["aggregator.frame_blocks.1[0-9].*", "aggregator.global_blocks.1[0-9].*"]
        grad_checkpointing: true
    mask_block: 10
    bias_blocks: [10, 11, 12, 13, 14, 15, 16, 17, 18, 19]
    optimizer:
      class_path: torch.optim.AdamW
      init_args: {lr: 2.0e-5, weight_decay: 0.01, betas: [0.9, 0.999]}
    backbone_lr_mult: 0.5
    lr_scheduler:
      class_path: vggt_ft.optim.WarmupCosine
      init_args: {warmup_steps: 500, min_lr_ratio: 0.01}
    grad_clip:
      backbone.model.aggregator: 1.0
      backbone.model.camera_head: 1.0
      backbone.model.depth_head: 1.0
      backbone.model.point_head: 1.0
      mask_head: 1.0

data:
  init_args:
    frames: [2, 24]
    max_images: 48
    num_workers: 8

trainer:
  max_steps: 20000
  val_check_interval: 1000
  precision: bf16-mixed
  accelerator: gpu
  default_root_dir: runs/dynamic-vggt1b-pointodyssey
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint   # the best so far, judged at each validation
      init_args: {filename: "best-{step}", monitor: val/point_error_dynamic, mode: min, save_top_k: 1}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint   # last.ckpt every 1000 steps: --ckpt_path last
      init_args: {save_last: true, save_top_k: 0, every_n_train_steps: 1000}
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: step}
