"""Forward time and peak memory of our VGGT against the reference's "keep every layer" behaviour.

Both paths run the same model in the same process run: ``ours`` keeps only the aggregated layers the
enabled heads read; ``keep_all`` keeps all ``depth`` layers as the reference aggregator does. With
``--train`` it times forward + backward and also compares gradient checkpointing on / off.

    python benchmarks/backbone.py                       # the small preset on the CPU, a few (S, H, W)
    python benchmarks/backbone.py --config vggt-1b --device cuda --dtype bfloat16 \
        --shapes 1x336x518 10x336x518 50x336x518 100x336x518 --aggregator-only

Memory: on CUDA ``torch.cuda.max_memory_allocated`` above the model; on the CPU the growth of the peak
resident set of a fresh subprocess over its first run (``ru_maxrss``), so numbers include allocator slack. Printed ratios are ours / keep_all (below 1 is better).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import torch


def parse_shape(text: str) -> tuple[int, int, int]:
    s, h, w = (int(v) for v in text.lower().split("x"))
    return s, h, w


def build(config: str, device: str, aggregator_only: bool):
    """Float32 weights; bfloat16 runs under autocast, as training with bf16-mixed does."""
    from vggt_ft.backbone import VGGT

    kwargs = dict(enable_camera=True, enable_depth=not aggregator_only, enable_point=not aggregator_only,
                  enable_track=False)
    torch.manual_seed(0)
    with torch.device(device):
        return VGGT(config, **kwargs)


def run_once(model, images: torch.Tensor, mode: str, train: bool, dtype: torch.dtype) -> None:
    """One forward (+ backward) in ``mode``: ``ours``, ``keep_all`` or ``ours_ckpt``."""
    model.train(train)
    model.set_grad_checkpointing(mode == "ours_ckpt")
    autocast = torch.autocast(images.device.type, dtype=torch.bfloat16, enabled=dtype == torch.bfloat16)
    with autocast, torch.set_grad_enabled(train):
        if model.depth_head is None:  # aggregator + camera head: the paper's runtime table measures these
            layers = None if mode == "keep_all" else model.required_layers()
            tokens, _ = model.aggregator(images, layers=layers)
            out = model.camera_head(tokens[model.config.num_layers - 1].float())[-1]
            loss = out.float().mean()
        else:
            extra = range(model.config.num_layers) if mode == "keep_all" else ()
            out = model(images, extra_layers=extra)
            loss = out["depth"].mean() + out["pose_enc"].mean()
        if train:
            loss.backward()
            model.zero_grad(set_to_none=True)


def measure(args, shape, mode: str) -> dict:
    """Time and peak memory of ``mode`` at ``shape``; on the CPU this runs in a fresh subprocess."""
    if args.device == "cpu" and not args.in_child:
        cmd = [sys.executable, __file__, "--child", mode, "--config", args.config, "--device", args.device,
               "--dtype", args.dtype, "--repeats", str(args.repeats), "--shapes", "x".join(map(str, shape))]
        cmd += ["--train"] if args.train else []
        cmd += ["--aggregator-only"] if args.aggregator_only else []
        return json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.splitlines()[-1])
    dtype = getattr(torch, args.dtype)
    model = build(args.config, args.device, args.aggregator_only)
    S, H, W = shape
    images = torch.rand(1, S, 3, H, W, device=args.device)
    if args.device == "cuda":
        run_once(model, images, mode, args.train, dtype)  # warm-up (kernels, allocator)
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
    else:
        # The process peak only grows: take it around the first (cold) run, before any warm-up.
        base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        run_once(model, images, mode, args.train, dtype)
        cold_peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - base
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        run_once(model, images, mode, args.train, dtype)
        if args.device == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    if args.device == "cuda":
        peak = torch.cuda.max_memory_allocated() - base
    else:
        peak = cold_peak
    return {"time_s": sorted(times)[len(times) // 2], "peak_bytes": peak}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="small", help="backbone preset or config file")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    p.add_argument("--shapes", nargs="+", default=["2x112x112", "8x168x224", "24x168x224"])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--train", action="store_true", help="time forward + backward, and gradient checkpointing")
    p.add_argument("--aggregator-only", action="store_true", help="aggregator + camera head only (paper's table)")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    args.in_child = args.child is not None
    if args.in_child:
        print(json.dumps(measure(args, parse_shape(args.shapes[0]), args.child)))
        return

    modes = ["keep_all", "ours"] + (["ours_ckpt"] if args.train else [])
    what = "forward+backward" if args.train else "forward"
    print(f"# {args.config} on {args.device} ({args.dtype}), {what}, median of {args.repeats}")
    header = f"{'S x H x W':>14} " + " ".join(f"{m + ' s':>12} {m + ' MiB':>14}" for m in modes)
    print(header + f" {'time ratio':>11} {'mem ratio':>10}" + (f" {'ckpt mem ratio':>15}" if args.train else ""))
    for text in args.shapes:
        shape = parse_shape(text)
        r = {m: measure(args, shape, m) for m in modes}
        row = f"{text:>14} " + " ".join(f"{r[m]['time_s']:12.4f} {r[m]['peak_bytes'] / 2**20:14.1f}" for m in modes)
        base = r["keep_all"]
        row += f" {r['ours']['time_s'] / base['time_s']:11.3f} {r['ours']['peak_bytes'] / max(base['peak_bytes'], 1):10.3f}"
        if args.train:
            row += f" {r['ours_ckpt']['peak_bytes'] / max(r['ours']['peak_bytes'], 1):15.3f}"
        print(row, flush=True)


if __name__ == "__main__":
    main()
