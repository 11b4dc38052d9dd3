"""Training step time and peak memory of NVSTask: full fine-tuning against gradient checkpointing and a frozen backbone.

One step = forward (rays, aggregator over ``Sc + 1`` frames per target, DPT RGB head on the targets), MSE loss,
backward and an AdamW step, on random images and cameras. Modes, all in the same run:

- ``full``: every backbone parameter trains (the baseline of the ratios);
- ``full_ckpt``: the same with gradient checkpointing of the aggregator blocks;
- ``frozen``: the aggregator frozen (kept in eval); the ray embedding and the RGB head train;
- ``joint``: full, all targets in one sequence (``joint_targets=True``) instead of one sequence each.

    python benchmarks/nvs.py                                    # tiny and small on the CPU
    python benchmarks/nvs.py --configs vggt-1b --device cuda --dtype bfloat16 --size 224 --context 4 --targets 4

Memory: on CUDA ``torch.cuda.max_memory_allocated`` above the model and optimiser state; on the CPU the growth of
the peak resident set of a fresh subprocess over its first step (``ru_maxrss``), allocator slack included. Ratios
are mode / full (below 1 is better).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
import warnings

import torch

MODES = ("full", "full_ckpt", "frozen", "joint")


def build(config: str, mode: str, device: str):
    from vggt_ft.backbone import VGGTBackbone
    from vggt_ft.tasks.nvs import NVSTask

    torch.manual_seed(0)
    backbone = VGGTBackbone(config, heads=[], trainable="frozen" if mode == "frozen" else "full",
                            grad_checkpointing=mode == "full_ckpt", verbose=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # NVSMetrics warns where LPIPS is missing; it is not used here
        task = NVSTask(backbone, joint_targets=mode == "joint", lpips_metric=False).to(device)
    task.train()
    params = [p for p in task.parameters() if p.requires_grad]
    return task, torch.optim.AdamW(params, lr=1e-4, betas=(0.9, 0.95), weight_decay=0.05)


def make_batch(args, device: str) -> dict:
    from vggt_ft.tasks.nvs import orbit_cameras, pinhole_intrinsics

    B, Sc, St, s = args.batch, args.context, args.targets, args.size
    extrinsics = orbit_cameras(St + 1, distance=1.0, degrees=90)[1:]
    return {"context_images": torch.rand(B, Sc, 3, s, s, device=device),
            "target_images": torch.rand(B, St, 3, s, s, device=device),
            "target_extrinsics": extrinsics.expand(B, St, 3, 4).to(device),
            "target_intrinsics": pinhole_intrinsics(s, s, 50.0).expand(B, St, 3, 3).to(device),
            "name": [f"scene{b}" for b in range(B)]}


def step(task, optimizer, batch: dict, dtype: torch.dtype) -> None:
    device = batch["context_images"].device
    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=dtype == torch.bfloat16):
        losses, _ = task.compute_loss(batch, "train")
    losses["loss"].backward()
    optimizer.step()
    optimizer.zero_grad(set_to_none=True)


def measure(args, config: str, mode: str) -> dict:
    """Median step time and peak memory of ``mode``; on the CPU in a fresh subprocess."""
    if args.device == "cpu" and not args.in_child:
        cmd = [sys.executable, __file__, "--child", mode, "--configs", config, "--device", args.device,
               "--dtype", args.dtype, "--repeats", str(args.repeats), "--size", str(args.size),
               "--context", str(args.context), "--targets", str(args.targets), "--batch", str(args.batch)]
        if args.threads:
            cmd += ["--threads", str(args.threads)]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        return json.loads(out.splitlines()[-1])
    if args.threads:
        torch.set_num_threads(args.threads)
    dtype = getattr(torch, args.dtype)
    task, optimizer = build(config, mode, args.device)
    batch = make_batch(args, args.device)
    if args.device == "cuda":
        step(task, optimizer, batch, dtype)  # warm-up; also allocates the optimiser state
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
    else:
        # The process peak only grows: measure around the first (cold) step, optimiser state included.
        base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        step(task, optimizer, batch, dtype)
        cold_peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - base
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        step(task, optimizer, batch, dtype)
        if args.device == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    peak = torch.cuda.max_memory_allocated() - base if args.device == "cuda" else cold_peak
    return {"time_s": sorted(times)[len(times) // 2], "peak_bytes": peak}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--configs", nargs="+", default=["tiny", "small"], help="backbone presets or config files")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    p.add_argument("--size", type=int, default=112, help="image side in pixels (multiple of 14)")
    p.add_argument("--context", type=int, default=4, help="input views per scene")
    p.add_argument("--targets", type=int, default=2, help="target views per scene")
    p.add_argument("--batch", type=int, default=2, help="scenes per step")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    p.add_argument("--threads", type=int, default=0, help="CPU threads (0: torch's default)")
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    args.in_child = args.child is not None
    if args.in_child:
        print(json.dumps(measure(args, args.configs[0], args.child)))
        return

    modes = ["full"] + [m for m in args.modes if m != "full"]
    print(f"# NVSTask training step on {args.device} ({args.dtype}), batch {args.batch} x ({args.context} inputs + "
          f"{args.targets} targets) at {args.size} px, median of {args.repeats}; ratios are mode / full")
    print(f"{'config':>8} {'mode':>10} {'step s':>9} {'peak MiB':>10} {'time ratio':>11} {'mem ratio':>10}")
    for config in args.configs:
        results = {m: measure(args, config, m) for m in modes}
        base = results["full"]
        for m in modes:
            r = results[m]
            print(f"{config:>8} {m:>10} {r['time_s']:9.3f} {r['peak_bytes'] / 2**20:10.1f} "
                  f"{r['time_s'] / base['time_s']:11.3f} {r['peak_bytes'] / max(base['peak_bytes'], 1):10.3f}",
                  flush=True)


if __name__ == "__main__":
    main()
