# Dynamic point tracking: CoTracker2 on VGGT's tracking features (the paper's Table 8), trained end to end.
#
# As it is, this runs on a fresh machine in a few minutes on a CPU: synthetic dynamic scenes with exact tracks
# (no download), the `tiny` backbone from random init, a small CoTracker2 (one time and one space block), trained
# fully. For the paper setup (VGGT-1B weights, CoTracker2 initialisation, Kubric MOVi-F training, TAP-Vid
# evaluation, CoTracker2's optimiser, bf16) add `configs/paper/tracking-kubric.yaml` and set its paths.
#
#   vggt-ft fit tracking
#   vggt-ft fit tracking configs/paper/tracking-kubric.yaml --trainer.devices 8
#   vggt-ft test tracking configs/paper/tracking-kubric.yaml --ckpt_path runs/tracking/checkpoints/last.ckpt
#   vggt-ft predict tracking --ckpt_path runs/tracking/checkpoints/last.ckpt   # tracks (.npz) + MP4s
#   vggt-ft predict tracking --ckpt_path runs/tracking/checkpoints/last.ckpt \
#       --data.init_args.predict.class_path=vggt_ft.tasks.tracking.VideoQueries \
#       --data.init_args.predict.init_args.paths=my_video.mp4 --data.init_args.predict.init_args.queries=queries.txt
#     # your video (or frames folder); queries.txt: 't x y' rows, pixels of the video (or .csv / .npy [N, 3]);
#     # without queries a grid_size x grid_size grid on frame 0. Out: <run>/predictions/my_video.{npz,mp4}
#   vggt-ft test tracking configs/paper/tracking-kubric.yaml configs/paper/tapvid-table8.yaml --ckpt_path ...
#     # TAP-Vid in CoTracker2's protocol (each query alone with support points), as the paper's Table 8
#
# Known limitation (issue 13, open): in the CPU budget this default runs the pipeline but does not learn to track
# held-out scenes; its AJ / delta_avg stay at or below "points do not move". Measure it with
#   OMP_NUM_THREADS=1 python benchmarks/tracking_learning.py --size 112 --tracks 64 --hidden 96 --latent-dim 128 \
#       --virtual-tracks 16 --lr 1e-3 --vis-weight 10      # this recipe's model and data; --help for the others
# What was measured, on held-out seeds (16 rigid / 16 deforming scenes, trained on both kinds; 56 px unless said):
# - the training loss hardly falls in 300-800 steps (56 or 112 px, lr 1e-3..3e-3, backbone full or frozen, VGGT
#   at 2x the frame size, a plain patch conv for tiny's DINOv2 patch embedding), nor in 1500 steps on 256 scenes;
#   8 scenes are memorised (600 steps: delta_avg 0.49 on them) and held-out ones do worse than "do not move".
# - finer tokens do not help: 4-pixel conv patches (aggregator frozen, DPT training), 400 steps on 256 scenes
#   (433 s): delta_avg 0.178 / 0.171 (rigid / deform) vs 0.175 / 0.169 for "do not move", AJ 0.001 vs 0.09.
#   Untrained, tiny's features match worse than "do not move" (local nearest neighbour, delta_avg: 14-px patches
#   0.09-0.10, 4-px 0.08-0.09, 2-px 0.14; "do not move" 0.19, raw 5x5 RGB patches 0.25-0.27).
# - the tracker's training is a bottleneck of its own: with `--fnet pixels` (every 4x4 pixel cell through two 1x1
#   convs in VGGT's place: lossless features) it does not learn either (1000 steps, lr 3e-3: 0.198 / 0.183 vs
#   0.204 / 0.188; 600 steps at 112 px: 0.208 / 0.191 vs 0.206 / 0.191).
# - it starts to learn once the features have CoTracker2's scale: the same pixel features standardised per channel
#   over the frame (`--pixel-norm`), 112 px, 64 tracks, lr 2e-3, 1000 steps (~5 CPU minutes): loss 0.082 -> 0.067
#   and still falling, delta_avg 0.221 / 0.218 vs 0.206 / 0.191 (+0.015 / +0.027), AJ 0.058 / 0.054 vs 0.109 / 0.094
#   (at 56 px, 400 steps, still nothing: 0.206 / 0.188 vs 0.204 / 0.188).
#   2000 steps (~10 CPU minutes): loss 0.081 -> 0.049, still falling; delta_avg 0.236 / 0.224 (+0.030 / +0.033),
#   AJ 0.095 / 0.088 vs 0.109 / 0.094, OA 0.53 / 0.55 vs 0.74 / 0.67: short of +0.05 even with ideal features.
# Why: CoTracker2's correlation tokens are dot products of features, and tiny's untrained DPT features hardly vary
# over a frame (per-channel spatial std 0.012 against a mean |x| of 0.076: a correlation map varies by ~0.003) next
# to the tokens' position and time embeddings of size 1, so the tracker gets no correlation signal, and the 1x1
# adapter that could amplify it grows by ~lr per AdamW step. Next, outside this recipe: standardise the adapter's
# output in VGGTTrackingFeatures (features.py) as `--pixel-norm` does, then train longer; visibility (AJ, a 0.9
# threshold) follows the tracking. With VGGT-1B weights the features are distinctive (the paper preset).

seed_everything: 0

model:
  class_path: vggt_ft.tasks.tracking.TrackingTask
  init_args:
    backbone:
      class_path: vggt_ft.backbone.VGGTBackbone
      init_args:
        config: tiny               # a preset (tiny, small, vggt-1b) or a config file
        weights: null              # or a .safetensors / .pt file, a folder, or a Hub id (facebook/VGGT-1B)
        heads: [track_features]    # the track head's DPT feature extractor alone: CoTracker's fnet
        trainable: full            # frozen | full | last_k | patterns | lora (the paper fine-tunes everything)
        grad_checkpointing: false
    tracker:                       # CoTrackerConfig fields; omitted ones are the released CoTracker2's
      window_len: 8
      stride: 4
      model_resolution: [112, 112] # (H, W) the tracker runs at; videos of another size are resized to it
      num_virtual_tracks: 16
      hidden_size: 96
      num_heads: 4
      space_depth: 1
      time_depth: 1
      latent_dim: 128
    tracker_weights: null          # a released CoTracker2 checkpoint (everything but its fnet loads)
    train_iters: 4                 # tracker updates per window (CoTracker2: 4 in training, 6 in evaluation)
    eval_iters: 6
    query_mode: first              # TAP-Vid evaluation mode: queries at each track's first visible frame; or
                                   # strided (every 5th frame, earlier frames tracked backward, as CoTracker);
                                   # must equal the evaluation data's query_mode (checked per batch)
    eval_protocol: joint           # joint: a video's queries tracked together; single_point: CoTracker2's
                                   # published protocol, each query alone with support points (tapvid-table8.yaml)
    visibility_threshold: 0.9      # visible where p > 0.9 in the metrics: CoTracker2's TAP-Vid evaluator's thr
    max_frames_per_chunk: null     # frames per VGGT pass; later chunks repeat frame 0 as their reference
    optimizer:
      class_path: torch.optim.AdamW
      init_args:
        lr: 1.0e-3                 # from scratch; CoTracker2 fine-tuning uses 5e-4 (the paper preset)
        weight_decay: 1.0e-5
    lr_scheduler:
      class_path: vggt_ft.optim.WarmupCosine
      init_args:
        warmup_steps: 20
        min_lr_ratio: 0.01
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
        motion: rigid              # objects translate and rotate while the camera moves
        seed: 0
    val:
      class_path: vggt_ft.tasks.tracking.SyntheticTracks
      init_args:
        num_scenes: 8
        num_frames: 8
        height: 112
        width: 112
        num_tracks: 64
        motion: rigid
        seed: 100000               # scenes never seen in training
    predict:                       # `vggt-ft predict`: tracks a grid of points; VideoQueries reads your videos
      class_path: vggt_ft.tasks.tracking.SyntheticTracks
      init_args: {num_scenes: 2, num_frames: 8, height: 112, width: 112, num_tracks: 64, motion: rigid, seed: 200000}
    frames: null                   # fixed-length clips: batch_size clips per batch
    batch_size: 2
    num_workers: 0

trainer:
  max_steps: 300
  val_check_interval: 100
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
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint   # last.ckpt every 100 steps: --ckpt_path last
      init_args: {save_last: true, save_top_k: 0, every_n_train_steps: 100}
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: step}
    - class_path: vggt_ft.tasks.tracking.TrackWriter             # used by `vggt-ft predict` only
      init_args: {fps: 8}
