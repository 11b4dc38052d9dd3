# VGGT-1B taught to take known intrinsics, poses and depth on Co3Dv2, layered on recipes/priors.yaml and the data
# preset:
#
#   vggt-ft fit priors configs/data/co3d.yaml configs/paper/priors-co3d.yaml --data.root /data/co3d \
#     --data.annotation_root /data/co3d_anno --trainer.devices 8
#
# Co3D gives every frame its camera and a depth map, so every prior is known; in training each is withheld per
# frame with probability 0.5 and depth is thinned to 1 % of its valid pixels (recipes/priors.yaml), so one model
# serves any subset a user has. Policy: the zero-initialised prior adapters and VGGT's camera and depth heads in
# full, LoRA (rank 16) on every aggregator block: the priors enter as patch-token offsets before the first block,
# and with the aggregator frozen the tiny model learnt nothing from them (recipes/priors.yaml), so the blocks must
# move; LoRA keeps the released weights intact at ~1 % of the parameters. AdamW 1e-4 for the adapters and heads
# (the adapters start from zero: twice the reference fine-tuning rate), x0.5 for LoRA (5e-5), 5 % warm-up then
# cosine, each module clipped at norm 1.0, bf16 autocast, 2-24 frames under 48 images per GPU. Not yet trained at
# this size: the rates are the reference trainer's, not tuned for the adapters.
#
# At this size on a CPU (random VGGT-1B, float32, the smallest inputs its data take), one training step peaks at
# 7.5 GB resident, 62 M backbone parameters training (LoRA) besides the adapters: benchmarks/presets_full_size.py
# (tests/test_presets_full_size.py runs that step).
model:
  init_args:
    backbone:
      init_args:
        config: vggt-1b
        weights: facebook/VGGT-1B      # or a local model.safetensors
        heads: [camera, depth]
        trainable: lora
        lora: {rank: 16, alpha: 32.0, targets: [qkv, proj, mlp], camera_trunk: true}
        grad_checkpointing: true
    loss:
      init_args: {camera_weight: 5.0, depth_weight: 1.0, point_weight: 0.0}
    backbone_lr_mult: 0.5
    optimizer:
      class_path: torch.optim.AdamW
      init_args: {lr: 1.0e-4, weight_decay: 0.05, betas: [0.9, 0.999]}
    lr_scheduler:
      class_path: vggt_ft.optim.WarmupCosine
      init_args: {warmup_steps: 800, min_lr_ratio: 1.0e-4}
    grad_clip:                         # per module, as the reference clips aggregator, camera and depth at 1.0
      prior_encoder: 1.0
      backbone.model.aggregator: 1.0
      backbone.model.camera_head: 1.0
      backbone.model.depth_head: 1.0

data:
  init_args:
    frames: [2, 24]
    max_images: 48
    num_workers: 8

trainer:
  max_steps: 16000
  val_check_interval: 800
  precision: bf16-mixed
  accelerator: gpu
  default_root_dir: runs/priors-vggt1b          # the run folder: logs, checkpoints/, images/
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint   # the best so far, judged at each validation
      init_args: {filename: "best-{step}", monitor: val/auc@30, mode: max, save_top_k: 1}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint   # last.ckpt every 800 steps: --ckpt_path last
      init_args: {save_last: true, save_top_k: 0, every_n_train_steps: 800}
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: step}
