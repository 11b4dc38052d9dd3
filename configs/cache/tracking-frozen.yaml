# Tracking on a frozen VGGT, from a feature cache: the aggregator and the track head's DPT feature extractor stay
# fixed; the 1x1 adapter and CoTracker2 train. VGGT's dense features are computed once per clip, kept on disk
# (vggt_ft.backbone.cache) and read back in every later epoch, so epochs 2+ cost about what the tracker costs.
# Layer it on the tracking recipe:
#
#   vggt-ft fit tracking configs/cache/tracking-frozen.yaml
#   vggt-ft fit tracking configs/cache/tracking-frozen.yaml --model.init_args.backbone.init_args.config vggt-1b \
#     --model.init_args.backbone.init_args.weights facebook/VGGT-1B
#
# `vggt-ft cache warm` with the same arguments fills the cache first (the first epoch then reads from disk too);
# `vggt-ft cache info runs/tracking-frozen/feature-cache` lists it, `vggt-ft cache clean ... --keep-newest 1`
# removes the namespaces of older weights / configs / dtypes.
#
# Frozen features are only worth training on when they are pretrained: set the backbone's weights (the second
# line). Training data must give the same items every epoch: datasets with per-epoch windows, crops or
# augmentations (set_epoch, augment: true, e.g. Kubric's KubricMovifDataset) are refused. Entries of other
# weights, configs or inputs are never read: `vggt-ft cache clean` reclaims their space.
model:
  init_args:
    feature_warmup_steps: 0        # fixed features: nothing for the recipe's feature warm-up to train but the adapter
    lr_scheduler:
      init_args:
        restarts: []               # one phase: one schedule
    backbone:
      init_args:
        trainable: frozen          # the aggregator...
        train_heads: false         # ...and the DPT feature extractor: their output is what the cache keeps
        cache:
          dir: runs/tracking-frozen/feature-cache
          dtype: float32           # exact; float16 / bfloat16 halve the bytes (error: benchmarks/feature_cache.py)
          max_bytes: 20000000000   # 20 GB; past it, new clips are computed every time (said once)
trainer:
  default_root_dir: runs/tracking-frozen
