# Dynamic point tracking: CoTracker2 on VGGT's tracking features (the paper's Table 8), trained end to end.
#
# As it is, this runs on a fresh machine on a CPU (35 minutes on one thread, 4000 steps): synthetic
# dynamic scenes with exact tracks (no download), the `tiny` backbone from random init, a small CoTracker2 (one
# time and one space block), trained fully. For the paper setup (VGGT-1B weights, CoTracker2 initialisation,
# Kubric MOVi-F training, TAP-Vid evaluation, CoTracker2's optimiser, bf16) add
# `configs/paper/tracking-kubric.yaml`, give its data folders (--data.root: Kubric, --data.val_root: TAP-Vid) and
# set its CoTracker2 checkpoint.
#
#   vggt-ft fit tracking
#   vggt-ft fit tracking configs/paper/tracking-kubric.yaml --data.root data/kubric_movi_f --data.val_root data/tapvid \
#     --trainer.devices 8
#   vggt-ft test tracking configs/paper/tracking-kubric.yaml --data.root data/kubric_movi_f --data.val_root data/tapvid \
#     --ckpt_path runs/tracking/checkpoints/last.ckpt
#   vggt-ft predict tracking --ckpt_path runs/tracking/checkpoints/last.ckpt   # tracks (.npz) + MP4s
#   vggt-ft predict tracking --ckpt_path runs/tracking/checkpoints/last.ckpt \
#       --data.init_args.predict.class_path=vggt_ft.tasks.tracking.VideoQueries \
#       --data.init_args.predict.init_args.paths=my_video.mp4 --data.init_args.predict.init_args.queries=queries.txt
#     # your video (or frames folder); queries.txt: 't x y' rows, pixels of the video (or .csv / .npy [N, 3]);
#     # without queries a grid_size x grid_size grid on frame 0. Out: <run>/predictions/my_video.{npz,mp4}
#   vggt-ft test tracking configs/paper/tracking-kubric.yaml configs/paper/tapvid-table8.yaml --data.root ... \
#     --data.val_root ... --ckpt_path ...
#     # TAP-Vid in CoTracker2's protocol (each query alone with support points), as the paper's Table 8
#
# Random init, not the shipped `tiny-synthetic` stand-in: its track head learned little in its 1000 steps (held-out
# track error 2.63 -> 2.53 px), 100 steps from it track no better (AJ 0.103 against 0.106:
# benchmarks/stand_in_vs_scratch.py), and the numbers below are from random init.
#
# From scratch (this default), CoTracker2 trains on VGGT features that do not yet tell points apart: untrained,
# tiny's tracking features are mostly a function of position (75 % of their spatial variance is the same in
# every scene; nearest-neighbour matching on them: delta_avg 0.03 against 0.21 for "points do not move"), and a
# tracker trained on them from step 0 learns to hold points still and stays there (+0.008 delta_avg after 1000
# steps; with 7-px patches too). So the recipe trains the features alone first, for `feature_warmup_steps`, with
# a correspondence loss on the exact synthetic tracks (each query's feature against every cell of every frame;
# TrackingTask's docstring), then CoTracker2 itself, unchanged, with its own losses, on a learning-rate schedule
# of its own (`restarts`). Also for from scratch: `feature_norm` (CoTracker2's correlations need features of
# unit scale), `texture_noise` (every point a neighbourhood of its own), a smaller tracker and vis_weight 1.
#
# Visibility threshold 0.25: CoTracker2's visibility loss is balanced (the visible and the occluded entries'
# losses are averaged apart, then added), so the probability it learns is the posterior with the training prior's
# odds divided out: it exceeds the prior's occluded fraction where the posterior exceeds 1/2 (approximately: the
# loss balances each batch's entries, the prior is pooled over the data). Here 75 % of the loss's entries (valid,
# from each query's frame on) are visible, so 0.25 is where a point is more likely visible than not, what TAP-Vid's
# OA and AJ count. Derived, not tuned: 0.1 scores OA a little higher, 0.5 AJ and OA lower (table). CoTracker2's
# evaluator uses 0.9, for its fully trained model; the paper preset sets 0.9 back.
#
# Measured (issue 13): `vggt-ft fit tracking` as shipped, then `vggt-ft test` on 16 rigid / 16 deforming scenes
# never trained on (seeds 100000..; the long test test_recipe_as_shipped_tracks_held_out_scenes, 37-40 min on one
# thread with its validations and tests):
#                 points do not move   trained (4000 steps)
#   delta_avg     0.206 / 0.191        0.271 / 0.254  (+0.065 / +0.063; rigid / deforming scenes)
#   AJ            0.109 / 0.094        0.157 / 0.136  (threshold 0.25; 0.5: 0.142 / 0.126; 0.9: 0.059 / 0.058)
#   OA            0.735 / 0.673        0.750 / 0.702  (threshold 0.25; 0.1: 0.762 / 0.710; 0.5: 0.654 / 0.628)
# On 16 + 16 other unseen scenes (seeds 300000..): delta_avg +0.085 / +0.077, AJ 0.165 / 0.150 (static 0.103 /
# 0.096), OA 0.742 / 0.722 (static 0.720 / 0.684). "Points do not move" calls every point visible, and ~70 % are.
# 3000 steps (1000 + 2000) were not enough through the CLI: +0.046 / +0.051 (the benchmark, with another scene
# order, +0.066 / +0.053: runs move by ~0.02). The benchmark with this recipe's model, data and schedule (another
# scene order) scores 4000 steps on the same held-out scenes at delta_avg +0.082 / +0.069, AJ 0.169 / 0.145, OA
# 0.735 / 0.708 (rigid OA only ties the baseline: its margin is the thinnest; 35 min on one thread):
#   OMP_NUM_THREADS=1 python benchmarks/tracking_learning.py --size 112 --tracks 64 --texture-noise 0.2 \
#       --train-motion mix --feature-norm --lr 2e-3 --steps 4000 --feature-warmup 1000 --restarts 1000 \
#       --visibility-threshold 0.25 --thresholds 0.5 0.9 --tapvid-protocols
# Before the per-phase schedule (one constant lr after 2000 feature steps, 3000 in all): +0.051 / +0.053.
# CoTracker2's evaluation protocol (each query alone with support grids, `eval_protocol: single_point`) against the
# joint one on the same 32 held-out scenes written as a TAP-Vid file (that run): AJ 0.142 vs 0.156, delta_avg
# 0.261 vs 0.274, OA 0.692 vs 0.719; 138 s vs 4 s.
#
# Beyond its generator (issue 30; not solved): `python benchmarks/tracking_generalisation.py CKPT` scores a fit
# through `vggt-ft test` on SpriteTracks videos (another generator: 2D sprites over a textured background that pans
# in half of them, 24 frames), on videos whose frames are all identical, on a constant shift, and on this recipe's
# generator (16 videos of 8 frames). Numbers are delta_avg for the fit against "points do not move", measured:
#   this recipe, as shipped:                 sprites 0.136 / 0.490, identical 0.251 / 1.000, shift 0.137 / 0.071,
#                                            own generator 0.260 / 0.205
#   trained on its generator + SpriteTracks: sprites 0.293 / 0.490, identical 0.549 / 1.000, shift 0.356 / 0.071,
#   (256 scenes each, 8 frames)              own generator 0.256 / 0.205
# On identical frames the shipped fit moves tracks by 4.9 px (median; 95th percentile 50.8 px), the mixture by
# 1.55 px (4.6 px). Per point, static points drift (median 8.1 px on sprites). The error grows with the distance
# from the query frame, across the 24-frame videos' several tracker windows: this recipe trains on clips of one
# window (8 frames), and nearly all its points move (5 % of observations are of still points: the camera always
# moves). SyntheticTracks' `camera_motion: [1.0, 0.0]` gives half the scenes a still camera. Training on that, and
# on longer clips, is the next measurement. The target (tests/test_tracking_task.py, long) is still to meet:
# +0.05 delta_avg and AJ over "points do not move" on every generator, and identical frames within 0.5 px.

seed_everything: 0

model:
  class_path: vggt_ft.tasks.tracking.TrackingTask
  init_args:
    backbone:
      class_path: vggt_ft.backbone.VGGTBackbone
      init_args:
        config: tiny               # a preset (tiny, small, vggt-1b) or a config file
        weights: null              # random init (header); or tiny-synthetic (shipped), a file, a folder, a Hub id
        heads: [track_features]    # the track head's DPT feature extractor alone: CoTracker's fnet
        trainable: full            # frozen | full | last_k | patterns | lora (the paper fine-tunes everything)
        grad_checkpointing: false
    tracker:                       # CoTrackerConfig fields; omitted ones are the released CoTracker2's
      window_len: 8
      stride: 4
      model_resolution: [112, 112] # (H, W) the tracker runs at; videos of another size are resized to it
      num_virtual_tracks: 8
      hidden_size: 64
      num_heads: 4
      space_depth: 1
      time_depth: 1
      latent_dim: 32
    tracker_weights: null          # a released CoTracker2 checkpoint (everything but its fnet loads)
    train_iters: 4                 # tracker updates per window (CoTracker2: 4 in training, 6 in evaluation)
    eval_iters: 6
    query_mode: first              # TAP-Vid evaluation mode: queries at each track's first visible frame; or
                                   # strided (every 5th frame, earlier frames tracked backward, as CoTracker);
                                   # must equal the evaluation data's query_mode (checked per batch)
    eval_protocol: joint           # joint: a video's queries tracked together; single_point: CoTracker2's
                                   # published protocol, each query alone with support points (tapvid-table8.yaml)
    visibility_threshold: 0.25     # visible where p > 0.25 (metrics, overlays): the training data's occluded
                                   # fraction, for a balanced loss (header); CoTracker2's evaluator: 0.9 (paper presets)
    max_frames_per_chunk: null     # frames per VGGT pass; later chunks repeat frame 0 as their reference
    vis_weight: 1.0                # CoTracker2: 10; from scratch the positions must come first (header)
    feature_norm: true             # standardise VGGT's features per frame: untrained ones hardly vary (header)
    feature_warmup_steps: 1000     # the features trained alone first, on the exact tracks; then the tracker
    correspondence_weight: 0.0     # that feature loss after the warm-up (0: CoTracker2's losses alone)
    optimizer:
      class_path: torch.optim.AdamW
      init_args:
        lr: 2.0e-3                 # from scratch; CoTracker2 fine-tuning uses 5e-4 (the paper preset)
        weight_decay: 1.0e-5
    lr_scheduler:
      class_path: vggt_ft.optim.WarmupCosine
      init_args:
        warmup_steps: 20
        min_lr_ratio: 0.05
        restarts: [1000]           # = feature_warmup_steps: the tracker's phase gets a schedule of its own
    grad_clip:                     # max gradient norm (CoTracker2 clips all parameters together at 10)
      "*": 10.0

data:
  class_path: vggt_ft.data.SceneDataModule
  init_args:
    train:
      class_path: vggt_ft.tasks.tracking.SyntheticTracks
      init_args:
        num_scenes: 256
        num_frames: 8
        height: 112
        width: 112
        num_tracks: 64
        motion: [rigid, deform]    # in turn: objects that move rigidly, and objects that also deform
        texture_noise: 0.2         # colour noise on every surface: each point's neighbourhood is its own
        keep_in_memory: true       # each scene rendered once (~0.25 s, more than a training step)
        seed: 0
    val:
      class_path: vggt_ft.tasks.tracking.SyntheticTracks
      init_args:
        num_scenes: 8
        num_frames: 8
        height: 112
        width: 112
        num_tracks: 64
        motion: [rigid, deform]
        texture_noise: 0.2
        keep_in_memory: true
        seed: 100000               # scenes never seen in training
    predict:                       # `vggt-ft predict`: tracks a grid of points; VideoQueries reads your videos
      class_path: vggt_ft.tasks.tracking.SyntheticTracks
      init_args: {num_scenes: 2, num_frames: 8, height: 112, width: 112, num_tracks: 64, motion: rigid,
                  texture_noise: 0.2, seed: 200000}
    frames: null                   # fixed-length clips: batch_size clips per batch
    batch_size: 2
    num_workers: 0

trainer:
  max_steps: 4000                  # 1000 feature steps + 3000 tracker steps (~0.5 s each on one thread)
  val_check_interval: 500
  check_val_every_n_epoch: null    # validate by steps: an epoch is 128 steps
  precision: 32-true               # bf16-mixed on GPUs (the paper preset)
  accelerator: auto
  devices: 1
  default_root_dir: runs/tracking        # the run folder: logs, checkpoints/, images/, predictions/
  logger:
    - class_path: vggt_ft.loggers.WandbLogger      # offline unless WANDB_MODE=online or WANDB_API_KEY is set
      init_args: {name: tracking}
    - class_path: vggt_ft.loggers.CSVLogger         # <run>/csv/version_N/metrics.csv
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint   # the best so far, judged at each validation
      init_args: {filename: "best-{step}", monitor: val/AJ, mode: max, save_top_k: 1}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint   # last.ckpt every 250 steps: --ckpt_path last
      init_args: {save_last: true, save_top_k: 0, every_n_train_steps: 250}
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: step}
    - class_path: vggt_ft.tasks.tracking.TrackWriter             # used by `vggt-ft predict` only
      init_args: {fps: 8}
