# Dynamic point tracking: CoTracker2 on VGGT's tracking features (the paper's Table 8), trained end to end.
#
# As it is, this runs on a fresh machine on a CPU (4000 steps: 77 minutes on 2 cores, measured beside other work):
# videos with exact tracks from two generators that share no code, SyntheticTracks (3D rooms and objects) and
# SpriteTracks (2D sprites over a panning background), plus still clips (no download), the `tiny-p7` backbone
# (`tiny` with 7-px patches and LayerScale 1.0, as the nvs recipe) from random init, a small CoTracker2 (one time
# and one space block), trained fully. For the paper
# setup (VGGT-1B weights, CoTracker2 initialisation, Kubric MOVi-F training, TAP-Vid evaluation, CoTracker2's
# optimiser, bf16) add `configs/paper/tracking-kubric.yaml`, give its data folders (--data.root: Kubric,
# --data.val_root: TAP-Vid) and set its CoTracker2 checkpoint.
#
#   vggt-ft fit tracking
#   vggt-ft fit tracking configs/paper/tracking-kubric.yaml --data.root data/kubric_movi_f --data.val_root data/tapvid \
#     --trainer.devices 8
#   vggt-ft test tracking configs/paper/tracking-kubric.yaml --data.root data/kubric_movi_f --data.val_root data/tapvid \
#     --ckpt_path runs/tracking-kubric/checkpoints/last.ckpt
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
# 7-px patches (`tiny-p7`), not `tiny`'s 14: at 112 px, 16 x 16 tokens a frame instead of 8 x 8. The coarser grid
# was the limit on every held-out set: with `tiny` (the same recipe otherwise) delta_avg was lower on each of
# them (the history below), at 2.4x less time a step.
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
# Visibility threshold 0.14: CoTracker2's visibility loss is balanced (the visible and the occluded entries'
# losses are averaged apart, then added), so the probability it learns is the posterior with the training prior's
# odds divided out: it exceeds the prior's occluded fraction where the posterior exceeds 1/2 (approximately: the
# loss balances each batch's entries, the prior is pooled over the data). Here 86 % of the loss's entries (valid,
# from each query's frame on) are visible, so 0.14 is where a point is more likely visible than not, what TAP-Vid's
# OA and AJ count. Derived, not tuned (tests/test_tracking_task.py derives it from this file's data; with the one
# generator it was 0.25, and there 0.1 scored OA a little higher, 0.5 AJ and OA lower). CoTracker2's evaluator uses
# 0.9, for its fully trained model; the paper preset sets 0.9 back.
#
# Four updates per window in evaluation, as in training (CoTracker2 evaluates with 6): this small tracker's update
# is no contraction. On identical frames each update moves a track further (median drift 0.29 / 0.41 / 0.62 / 1.38
# px after 1 / 2 / 4 / 8 updates), and 6 scored below 4 on every held-out set (measured on `tiny`; delta_avg on 8
# videos each: own generator 0.282 vs 0.286, sprites 0.369 vs 0.395, photos 0.272 vs 0.278).
#
# Measured (issues 13 and 30): `vggt-ft fit tracking` as shipped, then `vggt-ft test` on videos it never trained
# on, against "points do not move" (which calls every point visible): issue 13's 16 rigid / 16 deforming scenes of
# its own generator (seeds 100000..), then `python benchmarks/tracking_generalisation.py CKPT --photos
# ../shared/images`: held-out SpriteTracks (24 frames: several tracker windows), SpriteTracks' identical frames and
# constant shift (1.5, 0.5) px a frame, and PhotoWarpTracks, a third generator it never saw (real photos under a
# moving virtual camera with a sliding occluder, 24 frames):
#                              delta_avg ours / static   AJ ours / static   OA ours / static
#   own generator, rigid       0.345 / 0.206             0.204 / 0.109      0.755 / 0.735
#   own generator, deforming   0.323 / 0.191             0.179 / 0.094      0.701 / 0.673
#   sprites                    0.469 / 0.490             0.318 / 0.302      0.870 / 0.855
#   identical frames           0.787 / 1.000             0.714 / 1.000      0.999 / 1.000
#   constant shift             0.522 / 0.071             0.393 / 0.034      0.891 / 0.843
#   photos (never trained on)  0.344 / 0.095             0.217 / 0.048      0.823 / 0.797
# On identical frames tracks move 0.62 px from their queries (median; 95th percentile 1.97 px). Still short of
# issue 30's target (tests/test_tracking_task.py, long): +0.05 delta_avg and AJ over "points do not move" on every
# generator (sprites falls short: half its points stand still, and a still point tracked to within 1-2 px, here
# 1.15 px median, loses to one copied exactly) and every track on identical frames within 0.5 px of its query.
#
# How the data got here (same held-out sets, delta_avg ours / static):
#   its own generator alone, camera always moving, 6 updates, threshold 0.25 (issue 13's recipe): rigid 0.271 /
#     0.206, deforming 0.254 / 0.191; sprites 0.136 / 0.490, identical 0.251 (drift 4.9 px median, 50.8 px 95th
#     percentile), shift 0.137 / 0.071, photos 0.126 / 0.095. It had learned its generator, not tracking: static
#     points drifted (8.1 px median on sprites), and 5 % of its training observations were of still points.
#   + SpriteTracks (256 scenes): sprites 0.293, identical 0.549 (1.55 px), shift 0.356, photos 0.240, own
#     generator 0.256 / 0.205 (16 mixed videos): a second generator is what lifts the third.
#   + a still camera in half of SyntheticTracks' scenes and 32 still clips (this file), 4 updates, on `tiny`:
#     rigid 0.299 / 0.206, deforming 0.275 / 0.191, sprites 0.409 / 0.490 (AJ 0.266 / 0.302), identical 0.754
#     (0.71 px median drift, 2.31 px 95th percentile), shift 0.469, photos 0.283 (AJ 0.172).
#   + `tiny-p7` (7-px patches, LayerScale 1.0): the table; every set up by 0.03 to 0.06. LayerScale 1.0 alone on
#     `tiny` (14-px patches) did not lift them: sprites 0.389, identical 0.805 (0.55 px), shift 0.376, photos
#     0.228, own generator 0.243 (16 mixed videos). The variants below are of the recipe on `tiny`.
#   Alone, the still camera (no SpriteTracks) lifted little: sprites 0.221, identical 0.459, shift 0.177.
#   The table's data in 12-frame clips (two tracker windows: the hand-over trains; 90 min instead of 47 beside
#   another training): sprites 0.406, identical 0.725 (0.83 px), shift 0.477, photos 0.292: no better.
#   128 still clips instead of 32: identical 0.895 (0.34 px median drift, 1.16 px 95th percentile), sprites 0.413,
#   but photos 0.245 and its own validation 0.268 against 0.285 at step 3500: still clips trade motion for rest.
#   8 updates per window in training (train_iters: 8, every update supervised, 60 min beside other work), so
#     that the update learns to settle: it does not. Drift 0.46 / 0.79 / 1.08 / 1.43 px after 1 / 2 / 4 / 8
#     updates, larger than this file's at every count; with 8 in evaluation sprites 0.332, identical 0.570, shift
#     0.457, photos 0.283, 16 mixed videos of its own generator 0.266 / 0.205; with 4: sprites 0.357, identical
#     0.649 (1.08 px), shift 0.461, photos 0.289. More supervised updates do not make the update a contraction.
# Issue 13's recipe, also measured: 3000 steps (1000 + 2000) were not enough (+0.046 / +0.051); before the
# per-phase schedule (one constant lr after 2000 feature steps, 3000 in all) +0.051 / +0.053; CoTracker2's
# evaluation protocol (each query alone with support grids, `eval_protocol: single_point`) against the joint one
# on 32 held-out scenes: AJ 0.142 vs 0.156, delta_avg 0.261 vs 0.274, OA 0.692 vs 0.719; 138 s vs 4 s. The
# one-generator learning benchmark (its own scene order; 35 min on one thread):
#   OMP_NUM_THREADS=1 python benchmarks/tracking_learning.py --size 112 --tracks 64 --texture-noise 0.2 \
#       --train-motion mix --feature-norm --lr 2e-3 --steps 4000 --feature-warmup 1000 --restarts 1000 \
#       --visibility-threshold 0.25 --thresholds 0.5 0.9 --tapvid-protocols

seed_everything: 0

model:
  class_path: vggt_ft.tasks.tracking.TrackingTask
  init_args:
    backbone:
      class_path: vggt_ft.backbone.VGGTBackbone
      init_args:
        config: tiny-p7            # a preset (tiny, tiny-p7, small, vggt-1b) or a config file (header)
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
    eval_iters: 4                  # = train_iters: this small tracker drifts with updates it never trained (header)
    query_mode: first              # TAP-Vid evaluation mode: queries at each track's first visible frame; or
                                   # strided (every 5th frame, earlier frames tracked backward, as CoTracker);
                                   # must equal the evaluation data's query_mode (checked per batch)
    eval_protocol: joint           # joint: a video's queries tracked together; single_point: CoTracker2's
                                   # published protocol, each query alone with support points (tapvid-table8.yaml)
    visibility_threshold: 0.14     # visible where p > 0.14 (metrics, overlays): the training data's occluded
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
    train:                         # two generators that share no code, and still clips (header)
      class_path: vggt_ft.data.SceneMixture
      init_args:
        datasets:
          - class_path: vggt_ft.tasks.tracking.SyntheticTracks     # 3D rooms and objects, pinhole renderer
            init_args:
              num_scenes: 256
              num_frames: 8
              height: 112
              width: 112
              num_tracks: 64
              motion: [rigid, deform]      # in turn: objects that move rigidly, and objects that also deform
              camera_motion: [1.0, 0.0]    # in turn after the motions: a moving camera, a still one (static points)
              texture_noise: 0.2           # colour noise on every surface: each point's neighbourhood is its own
              keep_in_memory: true         # each scene rendered once (~0.25 s, more than a training step)
              seed: 0
          - class_path: vggt_ft.tasks.tracking.SpriteTracks        # 2D sprites over a textured, panning background
            init_args: {num_scenes: 256, num_frames: 8, height: 112, width: 112, num_tracks: 64, seed: 0}
          - class_path: vggt_ft.tasks.tracking.SpriteTracks        # still clips: every track stays at its query
            init_args: {num_scenes: 32, num_frames: 8, height: 112, width: 112, num_tracks: 64, motion: identical,
                        seed: 50000}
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
  max_steps: 4000                  # 1000 feature steps + 3000 tracker steps (~1.2 s each on 2 busy cores)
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
