# The paper's VGGT-NVS setting (Sec. 5, Table: GSO), layered on the nvs recipe:
#
#   vggt-ft fit nvs configs/paper/nvs-gso.yaml --data.root /data/objects_train --data.val_root /data/gso
#
# VGGT-1B weights, fine-tuned fully; 4 input views at 224 px (the paper's size; LVSM's is 256); ObjectViewsDataset on
# GS-LRM / LaCT-style renders (one folder per object with opencv_cameras.json; the layout is in
# vggt_ft/tasks/nvs/data.py): root holds the training objects, val_root the ones to validate on (without it,
# validation reads root's). The paper trains on an internal Objaverse-like set (about 20% of Objaverse's size) and
# evaluates on GSO.
#
# Optimiser, schedule, clipping and loss follow LVSM's released config (Haian-Jin/LVSM,
# configs/LVSM_scene_decoder_only.yaml, training: lr 0.0004, beta1 0.9, beta2 0.95, weight_decay 0.05, warmup 3000,
# train_steps 100000, grad_clip_norm 1.0, amp_dtype bf16, l2_loss_weight 1.0, perceptual_loss_weight 0.5), with its
# cosine decay to 0 (utils/training_utils.py, create_lr_scheduler, the default scheduler_type of train.py).
# Not reproduced: LVSM skips steps whose gradient norm exceeds 5x the clip (allowed_gradnorm_factor), and its
# perceptual term is a VGG19 feature loss, here LPIPS-VGG (see vggt_ft/tasks/nvs/losses.py). LVSM trains from
# scratch; fine-tuning VGGT-1B at its 4e-4 is the paper's "follow LVSM closely" read literally: if training is
# unstable, lower backbone_lr_mult (VGGT's own fine-tuning runs at 5e-5, i.e. 0.125).
#
# LPIPS must be available (torchvision and the VGG16 ImageNet weights in the torch hub cache; vggt_ft.tasks.nvs.
# lpips_available() says what is missing): without it this preset stops at start with the file to place.
#
# At this size on a CPU (random VGGT-1B, float32, the smallest inputs its data take), one training step peaks at
# 15.8 GB resident, 909 M backbone parameters training: benchmarks/presets_full_size.py
# (tests/test_presets_full_size.py runs that step). Real image sizes add activations; bf16 autocast shrinks those,
# not the float32 parameters, gradients and AdamW moments.

model:
  init_args:
    backbone:
      init_args:
        config: vggt-1b
        weights: facebook/VGGT-1B
        heads: []
        trainable: full
        grad_checkpointing: true   # 4 + 1 frames x 4 targets x 256 patches per scene at 1B parameters
    loss:
      init_args:
        mse_weight: 1.0
        perceptual_weight: 0.5
    target_chunk_size: 4           # evaluation / orbit rendering: 4 targets per forward pass
    optimizer:
      class_path: torch.optim.AdamW
      init_args:
        lr: 4.0e-4
        betas: [0.9, 0.95]
        weight_decay: 0.05
    lr_scheduler:
      class_path: vggt_ft.optim.WarmupCosine
      init_args:
        warmup_steps: 3000
        min_lr_ratio: 0.0
    backbone_lr_mult: 1.0
    grad_clip:
      "*": 1.0

data:
  init_args:
    root: null                     # --data.root: the training renders (one folder per object)
    val_root: null                 # --data.val_root: GSO renders in the same layout
    train:
      class_path: vggt_ft.tasks.nvs.ObjectViewsDataset
      init_args:
        num_context: 4
        num_target: 4
        image_size: 224
        split: train
        seed: 0
    val:
      class_path: vggt_ft.tasks.nvs.ObjectViewsDataset
      init_args:
        num_context: 4
        num_target: 4
        image_size: 224
        index_file: null                       # or a fixed {"<object>": {"context": [...], "target": [...]}} index
        split: val
        seed: 0
    frames: null
    batch_size: 4                  # per GPU; LVSM uses 8 per GPU (training.batch_size_per_gpu)
    num_workers: 8
    limit_val_scenes: 64

trainer:
  max_steps: 100000
  val_check_interval: 2000
  log_every_n_steps: 50
  precision: bf16-mixed
  accelerator: gpu
  devices: auto
  default_root_dir: runs/nvs-gso        # the run folder: logs, checkpoints/, images/, predictions/ (the recipe's loggers follow it)
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint   # the best so far, judged at each validation
      init_args: {filename: "best-{step}", monitor: val/psnr, mode: max, save_top_k: 1}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint   # last.ckpt every 2000 steps: --ckpt_path last
      init_args: {save_last: true, save_top_k: 0, every_n_train_steps: 2000}
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: step}
    - class_path: vggt_ft.tasks.nvs.NVSVideoWriter
      init_args: {fps: 24}
