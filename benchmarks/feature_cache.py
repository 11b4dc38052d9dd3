"""Epoch time of head-only training on a frozen VGGT, with and without the feature cache (vggt_ft/backbone/cache.py).

Two workloads, each trained for ``--epochs`` epochs twice in the same process from the same initial weights and
data order: ``uncached`` (the frozen backbone runs every step) and ``cached`` (float32 entries; epoch 1 writes them,
epochs 2+ read them back):

- ``tracking``: the frozen tracking preset (configs/cache/tracking-frozen.yaml): aggregator and DPT feature
  extractor frozen, CoTracker2 and the 1x1 adapter train; the cache holds the dense features.
- ``geometry``: camera + depth heads trained on a frozen aggregator (the paper's fine-tuning preset); the cache
  holds the four aggregated layers the heads read, so the DPT and camera heads still run forward and backward.

Printed per workload: seconds per epoch (epoch 1, and the mean of epochs 2+) for both, the speed-up of epochs 2+
(uncached / cached), the frozen backbone's share of an uncached step, disk bytes per frame of an entry, the largest
difference between the two runs' per-step losses (0 means the cached run trained exactly as the uncached one:
float32 entries are exact), and, for float16 and bfloat16 storage, the largest absolute error of the cached
outputs against the computed ones (also relative to their largest magnitude).

``--checksum`` also prices the check of each entry's data checksum on reads: from the filled float32 cache, epochs
(2+, all read back) and reads of every entry (``FeatureCache._read``) with the check and with it skipped, in
alternating order in the same process, their medians and the ratio checked / unchecked; and the throughput of each
checksum algorithm over the entries' bytes. On a 2-core EPYC (``--checksum --flops --scenes 2``, one thread, xxh3):
epochs from the cache 0.99x (tracking) and 1.03x (geometry), i.e. within noise; a lone entry read 3.8 vs 0.17 ms
(24.5 MiB tracking entry: an unchecked read only maps the file, the check reads every byte, which training does
next anyway) and 0.55 vs 0.29 ms (2.2 MiB geometry entry); xxh3 hashed at 8-16 GB/s, BLAKE2b at 0.3-0.4 GB/s.

    OMP_NUM_THREADS=1 python benchmarks/feature_cache.py                    # CPU defaults: a few minutes
    OMP_NUM_THREADS=1 python benchmarks/feature_cache.py --checksum --flops  # the checksum's cost too, no FLOPs
    python benchmarks/feature_cache.py --device cuda --config vggt-1b --weights facebook/VGGT-1B \
        --tracker release --size 384 512 --frames 24 --tracks 256 --scenes 16 --geometry-size 518

Data are synthetic scenes rendered once before timing (a training loader prefetches in workers), so the epoch
times are model time. The speed-up depends on how much the trained part costs next to the frozen backbone's
forward. ``--flops`` first prints that share at the paper's scale from FLOP counts (VGGT-1B on 24 frames against the
released CoTracker2 with 768, 256, 64 tracks); the CPU defaults (``small`` backbone, the tracking recipe's small
CoTracker2 at 224x224, 8 frames) give the backbone about the share it has with 768 tracks (Kubric training);
the printed share says what this run had.
"""

from __future__ import annotations

import argparse
import random
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import default_collate

TRACKERS = {
    # The tracking recipe's small CoTracker2, and the released one (CoTracker2: 43M parameters).
    "small": dict(window_len=8, stride=4, num_virtual_tracks=16, hidden_size=96, num_heads=4, space_depth=1,
                  time_depth=1, latent_dim=128),
    "release": dict(window_len=8, stride=4, num_virtual_tracks=64, hidden_size=384, num_heads=8, space_depth=6,
                    time_depth=6, latent_dim=128),
}


def build_backbone(args, heads, cache_dir: str | None, dtype: str = "float32", train_heads: bool = True):
    from vggt_ft.backbone import VGGTBackbone

    torch.manual_seed(0)  # the same random-init weights in every run
    cache = None if cache_dir is None else {"dir": cache_dir, "dtype": dtype}
    return VGGTBackbone(args.config, weights=args.weights, heads=heads, trainable="frozen", train_heads=train_heads,
                        cache=cache, verbose=False)


def build_task(args, workload: str, cache_dir: str | None):
    if workload == "tracking":
        from vggt_ft.tasks.tracking import TrackingTask

        backbone = build_backbone(args, ["track_features"], cache_dir, train_heads=False)
        tracker = {**TRACKERS[args.tracker], "model_resolution": list(args.size)}
        torch.manual_seed(1)
        task = TrackingTask(backbone, tracker=tracker, train_iters=4)
    else:
        from vggt_ft.tasks.geometry import GeometryLoss, GeometryTask

        backbone = build_backbone(args, ["camera", "depth"], cache_dir)
        torch.manual_seed(1)
        task = GeometryTask(backbone, loss=GeometryLoss(point_weight=0.0))
    return task.to(args.device).train()


def render(args, workload: str) -> list[dict]:
    """The training samples, rendered once."""
    if workload == "tracking":
        from vggt_ft.tasks.tracking import SyntheticTracks

        data = SyntheticTracks(args.scenes, num_frames=args.frames, height=args.size[0], width=args.size[1],
                               num_tracks=args.tracks, motion="rigid")
    else:
        from vggt_ft.data import SyntheticScenes
        from vggt_ft.data.synthetic import SceneConfig

        side = args.geometry_size
        data = SyntheticScenes(args.scenes, SceneConfig(num_frames=args.geometry_frames, height=side, width=side,
                                                        num_tracks=0))
    return [data[i] for i in range(len(data))]


def batches(samples: list[dict], batch_size: int, epoch: int, device: str) -> list[dict]:
    """A shuffled epoch (the same order in every run), batched and on ``device``."""
    order = list(range(len(samples)))
    random.Random(epoch).shuffle(order)
    out = []
    for i in range(0, len(order), batch_size):
        batch = default_collate([samples[j] for j in order[i:i + batch_size]])
        out.append({k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()})
    return out


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def train(args, workload: str, samples: list[dict], cache_dir: str | None) -> tuple[list[float], list[float]]:
    """``(seconds per epoch, loss per step)`` of ``--epochs`` epochs of AdamW on the trained parameters."""
    task = build_task(args, workload, cache_dir)
    params = [p for p in task.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=1e-4)
    times, losses = [], []
    for epoch in range(args.epochs):
        epoch_batches = batches(samples, args.batch_size, epoch, args.device)
        sync(args.device)
        start = time.perf_counter()
        for batch in epoch_batches:
            with torch.autocast(args.device.split(":")[0], dtype=torch.bfloat16, enabled=args.bf16):
                loss = task.compute_loss(batch, "train")[0]["loss"]
            loss.backward()
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            losses.append(loss.item())
        sync(args.device)
        times.append(time.perf_counter() - start)
    return times, losses


def backbone_inputs(args, workload: str, samples: list[dict]) -> list[torch.Tensor]:
    """``[1, S, 3, H, W]`` backbone inputs of some samples (clips resized to sides that are multiples of 14)."""
    import torch.nn.functional as F

    from vggt_ft.tasks.tracking.features import round_to_multiple

    out = []
    for s in samples:
        x = s["images" if workload == "geometry" else "video"].to(args.device)
        size = round_to_multiple(tuple(x.shape[-2:]), 14)
        if tuple(x.shape[-2:]) != size:
            x = F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=True)
        out.append(x[None])
    return out


def storage_errors(args, workload: str, samples: list[dict], root: Path) -> dict[str, tuple[float, float]]:
    """``{dtype: (max abs error, error / max |value|)}`` of half-precision entries against float32 outputs: the
    dense features (tracking) or the aggregated layers the heads read (geometry)."""
    inputs = backbone_inputs(args, workload, samples[: args.error_samples])
    tracking = workload == "tracking"
    heads = ["track_features"] if tracking else ["camera", "depth"]
    plain = build_backbone(args, heads, None, train_heads=not tracking).to(args.device)
    layers = plain.model.layers_for(False)

    def outputs(backbone, x):
        with torch.no_grad():
            if tracking:
                return [backbone.forward_features(x, layers=(), dense=True)["dense"]]
            tokens = backbone.forward_features(x, layers=layers)["tokens"]
            return [tokens[i] for i in layers]

    result = {}
    for dtype in ("float16", "bfloat16"):
        cached = build_backbone(args, heads, str(root / dtype), dtype, train_heads=not tracking).to(args.device)
        err = scale = 0.0
        for x in inputs:
            outputs(cached, x)  # writes the entry
            for got, want in zip(outputs(cached, x), outputs(plain, x)):  # reads it back
                err = max(err, (got.float() - want.float()).abs().max().item())
                scale = max(scale, want.float().abs().max().item())
        result[dtype] = (err, err / max(scale, 1e-30))
    return result


def bytes_per_frame(cache_dir: Path) -> tuple[float, int]:
    """Mean entry bytes per frame, and the number of entries (frames: the leading dim of an entry's tensors)."""
    from safetensors import safe_open

    files = sorted(cache_dir.glob("*/*.safetensors"))
    frames = 0
    for f in files:
        with safe_open(str(f), framework="pt") as entry:
            frames += entry.get_slice(entry.keys()[0]).get_shape()[0]
    return sum(f.stat().st_size for f in files) / max(frames, 1), len(files)


def run(args, workload: str, root: Path) -> None:
    samples = render(args, workload)
    uncached_t, uncached_l = train(args, workload, samples, None)
    cache_dir = root / f"{workload}-float32"
    cached_t, cached_l = train(args, workload, samples, str(cache_dir))
    later_u, later_c = statistics.mean(uncached_t[1:]), statistics.mean(cached_t[1:])
    per_frame, count = bytes_per_frame(cache_dir)
    diff = max(abs(a - b) for a, b in zip(uncached_l, cached_l))
    print(f"\n{workload}: {len(samples)} samples, batch {args.batch_size}, {args.epochs} epochs, {args.config} "
          f"backbone on {args.device}")
    print(f"  epoch 1        uncached {uncached_t[0]:8.2f} s   cached {cached_t[0]:8.2f} s   (writes the entries)")
    print(f"  epochs 2+      uncached {later_u:8.2f} s   cached {later_c:8.2f} s   speed-up {later_u / later_c:6.1f}x")
    print(f"  frozen backbone's share of an uncached epoch: {1 - later_c / later_u:.1%}")
    print(f"  disk: {per_frame / 2**10:.1f} KiB per frame in float32 ({count} entries); half that in float16/bfloat16")
    print(f"  max |loss cached - loss uncached| over {len(cached_l)} steps: {diff:.3g}")
    for dtype, (err, rel) in storage_errors(args, workload, samples, root / f"{workload}-half").items():
        print(f"  {dtype:8s} storage: max abs error {err:.3g} ({rel:.2g} of the largest |value|)")
    if args.checksum:
        checksum_cost(args, workload, samples, cache_dir)


def checksum_cost(args, workload: str, samples: list[dict], cache_dir: Path) -> None:
    """Epochs and entry reads from the filled cache ``cache_dir`` with the checksum check and without it."""
    from unittest import mock

    from safetensors import safe_open

    import vggt_ft.backbone.cache as cache_module

    def unchecked(*args) -> None:
        return None

    files = sorted(cache_dir.glob("*/*.safetensors"))
    entries = []
    for path in files:
        with safe_open(str(path), framework="pt") as f:
            entries.append((path, f.metadata()["key"], list(f.keys())))
    reader = cache_module.FeatureCache(cache_dir)
    epochs: dict[bool, list[float]] = {True: [], False: []}
    reads: dict[bool, list[float]] = {True: [], False: []}
    for round_ in range(args.checksum_rounds):
        for check in (True, False) if round_ % 2 == 0 else (False, True):
            with mock.patch.object(cache_module, "_verify", cache_module._verify if check else unchecked):
                times, _ = train(args, workload, samples, str(cache_dir))  # every epoch reads every entry back
                epochs[check] += times[1:]
                for _ in range(args.read_repeats):
                    start = time.perf_counter()
                    for path, key, names in entries:
                        if reader._read(path, key, names) is None:
                            raise RuntimeError(f"{path} did not read back")
                    reads[check].append(time.perf_counter() - start)
    epoch_c, epoch_u = statistics.median(epochs[True]), statistics.median(epochs[False])
    read_c, read_u = (statistics.median(reads[c]) / len(entries) for c in (True, False))
    mib = sum(p.stat().st_size for p in files) / len(files) / 2**20
    print(f"  checksum ({next(iter(cache_module.CHECKSUMS))}), medians of {args.checksum_rounds} rounds "
          "in alternating order:")
    print(f"    epoch from the cache   checked {epoch_c:8.3f} s    unchecked {epoch_u:8.3f} s    "
          f"ratio {epoch_c / epoch_u:.3f}")
    print(f"    entry read ({mib:.2f} MiB)  checked {read_c * 1e3:8.3f} ms   unchecked {read_u * 1e3:8.3f} ms   "
          f"ratio {read_c / read_u:.3f}")
    path, key, names = entries[0]
    with safe_open(str(path), framework="pt") as f:
        tensors = {n: f.get_tensor(n) for n in names}
        dtypes = f.metadata()["dtypes"]
    nbytes = sum(t.numel() * t.element_size() for t in tensors.values())
    speeds = []
    for algorithm in cache_module.CHECKSUMS:
        start = time.perf_counter()
        for _ in range(args.read_repeats):
            cache_module.entry_checksum(key, dtypes, tensors, algorithm)
        speeds.append(f"{algorithm} {nbytes * args.read_repeats / (time.perf_counter() - start) / 1e9:.2f} GB/s")
    print(f"    checksum throughput: {', '.join(speeds)}")


def flop_shares(frames: int, tracks: list[int]) -> None:
    """FLOPs (matmuls, convolutions, attention; counted on meta tensors, nothing computed) of VGGT-1B's frozen
    forward (aggregator + track DPT, 378x518) against a training step of the released CoTracker2 (384x512, 4
    iterations): the backbone's share bounds what the cache can give, ``1 / (1 - share)``."""
    from unittest import mock

    from torch.utils.flop_counter import FlopCounterMode

    from vggt_ft.backbone import VGGT
    from vggt_ft.tasks.tracking.cotracker import CoTracker2Tracker, CoTrackerConfig

    with torch.device("meta"):
        vggt = VGGT("vggt-1b", enable_camera=False, enable_depth=False, enable_point=False, enable_track=True)
        x = torch.empty(1, frames, 3, 378, 518)
        layers = vggt.config.dense_head.intermediate_layer_idx
        with FlopCounterMode(display=False) as counter, torch.no_grad():
            tokens, start = vggt.aggregator(x, layers=layers)
            vggt.track_head.feature_extractor(tokens, (378, 518), start)
        backbone = counter.get_total_flops()
        tracker = CoTracker2Tracker(CoTrackerConfig())
        fmaps = torch.empty(1, tracker.padded_length(frames), 128, 96, 128)
        print(f"\nFLOPs at the paper's scale ({frames} frames): VGGT-1B forward {backbone / 1e12:.1f} TFLOP")
        for n in tracks:
            # The tracker's input checks read values, which meta tensors do not have.
            with mock.patch.object(CoTracker2Tracker, "_check_inputs", lambda *a, **k: None), \
                    FlopCounterMode(display=False) as counter:
                coords, vis = tracker.forward_fmaps(fmaps, torch.empty(1, n, 3), frames, iters=4)[:2]
                (coords.sum() + vis.sum()).backward()
            step = counter.get_total_flops()
            share = backbone / (backbone + step)
            print(f"  CoTracker2 step with {n:4d} tracks {step / 1e12:6.2f} TFLOP: backbone share {share:.1%}, "
                  f"cache speed-up at most {1 / (1 - share):.1f}x")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workloads", nargs="+", default=["tracking", "geometry"], choices=["tracking", "geometry"])
    parser.add_argument("--config", default="small", help="backbone preset or config file")
    parser.add_argument("--weights", default=None, help="backbone weights (default: random init)")
    parser.add_argument("--tracker", default="small", choices=sorted(TRACKERS))
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--bf16", action="store_true", help="bf16 autocast (GPUs)")
    parser.add_argument("--scenes", type=int, default=4, help="training samples per epoch")
    parser.add_argument("--epochs", type=int, default=3, help="epochs per run (>= 2: epoch 1 fills the cache)")
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--frames", type=int, default=8, help="tracking clip length")
    parser.add_argument("--size", type=int, nargs=2, default=[224, 224], help="tracking clip (and tracker) H W")
    parser.add_argument("--tracks", type=int, default=64)
    parser.add_argument("--geometry-frames", type=int, default=4)
    parser.add_argument("--geometry-size", type=int, default=112, help="geometry frame side, a multiple of 14")
    parser.add_argument("--error-samples", type=int, default=2, help="samples for the float16 / bfloat16 errors")
    parser.add_argument("--checksum", action="store_true",
                        help="also time epochs and entry reads with the entries' checksum check and without it")
    parser.add_argument("--checksum-rounds", type=int, default=4, help="alternating rounds of --checksum (>= 2)")
    parser.add_argument("--read-repeats", type=int, default=5, help="reads of every entry per --checksum round")
    parser.add_argument("--cache-root", default=None, help="where the caches go (default: a temporary folder)")
    parser.add_argument("--flops", type=int, nargs="*", default=[768, 256, 64], metavar="TRACKS",
                        help="also print the paper-scale FLOP shares for these track counts (none: skip)")
    args = parser.parse_args()
    if args.epochs < 2:
        parser.error("--epochs must be >= 2: epoch 1 fills the cache, epochs 2+ are the ones compared")
    if args.checksum and args.checksum_rounds < 2:
        parser.error("--checksum-rounds must be >= 2: one round of each order")
    if args.flops:
        flop_shares(24, args.flops)
    root = Path(args.cache_root or tempfile.mkdtemp(prefix="vggt-ft-cache-bench-"))
    try:
        for workload in args.workloads:
            run(args, workload, root)
    finally:
        if args.cache_root is None:
            shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
