# The paper's dynamic point tracking (Table 8): CoTracker2 with VGGT-1B as its feature network, initialised from
# both released models, fine-tuned entirely on Kubric MOVi-F with CoTracker2's recipe, evaluated on TAP-Vid.
# Layer it on the tracking recipe, give the data folders and set the CoTracker2 checkpoint (marked SET ME):
#
#   vggt-ft fit tracking configs/paper/tracking-kubric.yaml --data.root data/kubric_movi_f --data.val_root data/tapvid \
#     --trainer.devices 8
#   vggt-ft test tracking configs/paper/tracking-kubric.yaml --data.root data/kubric_movi_f --data.val_root data/tapvid \
#     --ckpt_path runs/tracking-kubric/checkpoints/last.ckpt
#
# root: CoTracker's Kubric MOVi-F export (<seq>/frames/*.png, <seq>/<seq>.npy); val_root: the folder the TAP-Vid
# downloads unpack into (tapvid_davis/tapvid_davis.pkl, tapvid_rgb_stacking/..., tapvid_kinetics/), which the val
# and test sets' kind picks from. Every dataset is built, so `test` needs the Kubric folder too.
# `vggt-ft test` prints test/AJ, test/delta_avg (the paper's delta_avg^vis) and test/OA, the table's columns
# (in [0, 1]; the paper reports percentages). For RGB-Stacking or Kinetics change data.test's kind.
# CoTracker2 trained with 1 clip per GPU on 32 GPUs; the per-device batch below is 1, so match the global
# batch with devices x num_nodes (or trainer.accumulate_grad_batches).
#
# At this size on a CPU (random VGGT-1B, float32, the smallest inputs its data take), one training step peaks at
# 16.8 GB resident, 932 M backbone parameters training: benchmarks/presets_full_size.py
# (tests/test_presets_full_size.py runs that step). Real image sizes add activations; bf16 autocast shrinks those,
# not the float32 parameters, gradients and AdamW moments.

model:
  init_args:
    backbone:
      init_args:
        config: vggt-1b
        weights: facebook/VGGT-1B  # the Hub id, or a local checkpoint file / folder
        heads: [track_features]
        trainable: full            # the paper fine-tunes the entire modified tracker
        grad_checkpointing: true   # 24 frames of ~1000 tokens through 24 global blocks, with gradients
    tracker:                       # the released CoTracker2 (every field, so that none of the recipe's stays)
      window_len: 8
      stride: 4
      model_resolution: [384, 512]
      num_virtual_tracks: 64
      hidden_size: 384
      num_heads: 8
      space_depth: 6
      time_depth: 6
      latent_dim: 128
    tracker_weights: checkpoints/cotracker2.pth  # SET ME: the released CoTracker2 checkpoint (its fnet is unused)
    train_iters: 4
    eval_iters: 6
    vis_weight: 10.0               # CoTracker2's; the recipe's from-scratch aids off (pretrained features):
    feature_norm: false
    feature_warmup_steps: 0
    correspondence_weight: 0.0
    visibility_threshold: 0.9      # CoTracker2's evaluator's thr (the recipe's 0.14 suits its from-scratch model)
    query_mode: first              # must match data.val / data.test query_mode (checked per batch); strided
                                   # also tracks backward from each query, as CoTracker's backward_tracking
    vggt_size: null                # 384x512 clips run through VGGT at 378x518 (nearest multiples of 14)
    max_frames_per_chunk: 48       # TAP-Vid videos run to ~250 frames; Kubric's 24-frame clips are one chunk
    optimizer:
      class_path: torch.optim.AdamW
      init_args: {lr: 5.0e-4, weight_decay: 1.0e-5, eps: 1.0e-8}
    lr_scheduler:                  # CoTracker2's one-cycle schedule; called with the optimiser only, hence total_steps
      class_path: torch.optim.lr_scheduler.OneCycleLR
      # max_lr is the tracker's peak; each group's lr_mult scales its own (vggt_ft.optim.apply_lr_mults), so
      # model.init_args.backbone_lr_mult gives the aggregator its share of this schedule. CoTracker2 trains one
      # group at one rate: backbone_lr_mult 1.0 is that.
      init_args: {max_lr: 5.0e-4, total_steps: 50100, pct_start: 0.05, cycle_momentum: false,
                  anneal_strategy: linear}   # total_steps = trainer.max_steps + 100, as CoTracker2 sets it
    grad_clip: {"*": 10.0}         # one norm over all trainable parameters, as CoTracker2 clips

data:
  init_args:
    root: null                     # --data.root: CoTracker's Kubric MOVi-F export (<seq>/frames/*.png, <seq>/<seq>.npy)
    val_root: null                 # --data.val_root: the TAP-Vid folder (tapvid_davis/tapvid_davis.pkl, ...)
    train:
      class_path: vggt_ft.tasks.tracking.KubricMovifDataset
      init_args:
        seq_len: 24
        traj_per_sample: 768
        crop_size: [384, 512]
        augment: true              # CoTracker2's photometric and spatial augmentations
    val:
      class_path: vggt_ft.tasks.tracking.TapVidDataset
      init_args:
        kind: davis                # <val_root>/tapvid_davis/tapvid_davis.pkl
        query_mode: first
        resize: [256, 256]         # the protocol's grid; the task resizes to the tracker's 384x512 itself
    test:
      class_path: vggt_ft.tasks.tracking.TapVidDataset
      init_args:
        kind: davis                # or rgb_stacking / kinetics, from the same val_root
        query_mode: first
        resize: [256, 256]
    predict:
      class_path: vggt_ft.tasks.tracking.VideoQueries
      init_args: {paths: assets/video.mp4, grid_size: 20, resize: [384, 512]}  # your video (or frames folder)
    frames: null
    batch_size: 1                  # TAP-Vid videos differ in length and track count: one per batch
    num_workers: 8

trainer:
  max_steps: 50000
  val_check_interval: 5000
  check_val_every_n_epoch: null
  log_every_n_steps: 50
  precision: bf16-mixed
  devices: 8
  default_root_dir: runs/tracking-kubric        # the run folder: logs, checkpoints/, images/, predictions/ (the recipe's loggers follow it)
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint   # the best so far, judged at each validation
      init_args: {filename: "best-{step}", monitor: val/AJ, mode: max, save_top_k: 1}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint   # last.ckpt every 1000 steps: --ckpt_path last
      init_args: {save_last: true, save_top_k: 0, every_n_train_steps: 1000}
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: step}
    - class_path: vggt_ft.tasks.tracking.TrackWriter
      init_args: {fps: 10}
