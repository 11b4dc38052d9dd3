# TAP-Vid evaluation as in the paper's Table 8 ("CoTracker + Ours": CoTracker2 on VGGT features; AJ, delta_avg^vis
# and OA on TAP-Vid Kinetics, RGB-Stacking and DAVIS). Layer it on the Kubric preset, which builds the same model:
#
#   vggt-ft test tracking configs/paper/tracking-kubric.yaml configs/paper/tapvid-table8.yaml \
#       --data.root data/kubric_movi_f --data.val_root data/tapvid --ckpt_path runs/tracking-kubric/checkpoints/last.ckpt
#   (RGB-Stacking / Kinetics: add --data.init_args.test.init_args.kind rgb_stacking, or kinetics: the file, or the
#    folder of *_of_0010.pkl shards, is found below --data.val_root)
#   vggt-ft fit tracking configs/paper/tracking-kubric.yaml configs/paper/tapvid-table8.yaml \
#       --data.root data/kubric_movi_f --data.val_root data/tapvid   # validate this way too
#
# What the paper says (vggt-cvpr2025.tex, "Dynamic Point Tracking" and Table 8): CoTracker2 with its feature
# network replaced by VGGT's tracking features, fine-tuned on Kubric, evaluated on TAP-Vid with AJ, delta_avg^vis
# and OA "following standard practices". It does not state the query mode, the resolution or the support points.
# Everything below is therefore CoTracker2's own published evaluation (co-tracker at the CoTracker2 release,
# commit 721fcc2 "remove assert B==1", unchanged until the CoTracker3 release 0b6edd2), the protocol of the
# CoTracker2 numbers the table compares against (its CoTracker row: DAVIS AJ 61.8, delta 76.1, OA 88.3) and the
# most likely one for "CoTracker + Ours" (the paper does not say). Each value names its source line.
# delta_avg uses TAP-Vid's 1, 2, 4, 8, 16 pixel thresholds at 256x256 (cotracker/evaluation/core/eval_utils.py).
# Cost: one VGGT pass per distinct query frame of a video (on the clip from that frame on) and one tracker row per
# query, where the joint protocol needs one of each per video.
#
# At this size on a CPU (random VGGT-1B, float32, the smallest inputs its data take), one training step peaks at
# 16.9 GB resident, 932 M backbone parameters training: benchmarks/presets_full_size.py
# (tests/test_presets_full_size.py runs that step). Real image sizes add activations; bf16 autocast shrinks those,
# not the float32 parameters, gradients and AdamW moments.

model:
  init_args:
    tracker:
      model_resolution: [384, 512] # EvaluationPredictor(interp_shape=(384, 512)) (evaluation_predictor.py:19);
                                   # videos resized bilinear with align_corners=True, queries and tracks scaled by
                                   # (W' - 1) / (W - 1) (evaluation_predictor.py:43-49, 74-75)
    eval_iters: 6                  # n_iters: int = 6 (evaluate.py:52; evaluation_predictor.py:23)
    eval_protocol: single_point    # single_point: bool = True, "evaluate one ground truth point at a time"
                                   # (evaluate.py:50; evaluation_predictor.py:51-61): each query alone on
                                   # video[:, t:] with its query time set to 0 (evaluation_predictor.py:98-102)
    support_grid: 5                # grid_size: int = 5, a 5x5 grid over the frame queried at frame 0
                                   # (evaluate.py:46; evaluation_predictor.py:94-97; get_points_on_a_grid in
                                   # cotracker/models/core/model_utils.py:20-76, margin W / 64)
    local_grid: 8                  # local_grid_size: int = 8 (evaluate.py:48; evaluation_predictor.py:82-92)
    local_extent: 50.0             # the local grid spans (50, 50) model pixels centred on the query
                                   # (evaluation_predictor.py:83-87)
    single_point_batch: 16         # ours: queries of one frame run as independent rows of one tracker call
                                   # (CoTracker: one call each; rows do not interact, rounding may differ)
    visibility_threshold: 0.9      # thr = 0.9 on the predicted visibility (evaluator.py:43, 49-50)
    query_mode: first              # the tapvid_*_first datasets (configs/eval_tapvid_davis_first.yaml,
                                   # eval_tapvid_kinetics_first.yaml; evaluate.py:121 queried_first); strided mode
                                   # adds backward tracking from each query (evaluator.py:221-237), here too

data:
  init_args:
    val:
      class_path: vggt_ft.tasks.tracking.TapVidDataset
      init_args:
        kind: davis                # <val_root>/tapvid_davis/tapvid_davis.pkl (--data.val_root, else --data.root)
        query_mode: first
        resize: [256, 256]         # resize_to_256=True (cotracker/datasets/tap_vid_datasets.py:141, 180-182)
        point_scale: cotracker     # target_points *= 255: 1 maps to 256 - 1 (tap_vid_datasets.py:182)
    test:
      class_path: vggt_ft.tasks.tracking.TapVidDataset
      init_args:
        kind: davis                # davis | rgb_stacking | kinetics, found below the same folder
        query_mode: first
        resize: [256, 256]
        point_scale: cotracker
    batch_size: 1                  # batch_size=1 (evaluate.py:129); TAP-Vid videos differ in length
