# The reference trainer's fine-tuning setup (facebookresearch/vggt, training/config/default.yaml), layered on
# recipes/geometry.yaml:
#
#   vggt-ft fit geometry configs/data/co3d.yaml configs/paper/geometry-finetune.yaml --data.root /data/co3d \
#     --data.annotation_root /data/co3d_anno --trainer.devices 8
#
# VGGT-1B weights, aggregator frozen (kept in eval mode), camera + depth heads trained (the reference turns the
# point head off), AdamW lr 5e-5 / weight decay 0.05, 5 % linear warm-up then cosine to 1e-8, each module's
# gradient clipped at norm 1.0, bf16 autocast, 2-24 frames per scene under 48 images per GPU, 518 px,
# 20 epochs of 800 steps. One deviation: the reference decays every parameter; vggt-ft's parameter groups never
# decay norms, biases and tokens (timm's convention), which only touches the heads here.
#
# At this size on a CPU (random VGGT-1B, float32, the smallest inputs its data take), one training step peaks at
# 8.3 GB resident, 249 M backbone parameters training: benchmarks/presets_full_size.py
# (tests/test_presets_full_size.py runs that step). Real image sizes add activations; bf16 autocast shrinks those,
# not the float32 parameters, gradients and AdamW moments.
model:
  init_args:
    backbone:
      init_args:
        config: vggt-1b
        weights: facebook/VGGT-1B      # or a local model.safetensors
        heads: [camera, depth]
        trainable: frozen
        # The depth head's frame chunks are recomputed in backward instead of kept: at 336 px and 8 frames a step
        # takes 1.17 GiB above the weights and AdamW moments against the reference trainer's 3.12 (0.37x), for
        # 1.04x its time; without it 2.31 GiB (0.74x) at 0.91x (benchmarks/train_step_vs_reference.py, 2-core CPU,
        # float32, one round). The maps it saves grow with every frame and pixel, the heads' gradients (0.93 GiB)
        # do not.
        grad_checkpointing: true
    loss:
      init_args: {camera_weight: 5.0, depth_weight: 1.0, point_weight: 0.0}
    optimizer:
      class_path: torch.optim.AdamW
      init_args: {lr: 5.0e-5, weight_decay: 0.05, betas: [0.9, 0.999]}
    lr_scheduler:
      class_path: vggt_ft.optim.WarmupCosine
      init_args: {warmup_steps: 800, min_lr_ratio: 2.0e-4}   # 5 % of 16000 steps; 5e-5 -> 1e-8
    grad_clip:                         # the reference clips aggregator, camera and depth at 1.0; the aggregator is frozen here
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
  default_root_dir: runs/geometry-vggt1b        # the run folder: logs, checkpoints/, images/, predictions/ (the recipe's loggers follow it)
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint   # the best so far, judged at each validation
      init_args: {filename: "best-{step}", monitor: val/auc@30, mode: max,
                  save_top_k: 1}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint   # last.ckpt every 800 steps: --ckpt_path last
      init_args: {save_last: true, save_top_k: 0, every_n_train_steps: 800}
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: step}
    - class_path: vggt_ft.tasks.geometry.GeometryPredictionWriter
