"""Our VGGT against the reference implementation (facebookresearch/vggt), side by side.

VGGT-1B with its camera, depth and point heads; the same seeded random weights (one safetensors file with the
released checkpoint's names) loaded into both; images ``[1, S, 3, 336, 518]``, seeded uniform. Each
(implementation, S, dtype) runs in a fresh subprocess: it loads the weights, resets the process's peak resident
set (``/proc/self/clear_refs``), runs one forward (the cold run: its peak is the memory we report), then
``--repeats`` more (their median is the time we report). The parent prints ours / reference ratios (below 1 is
better) and how far our outputs are from the reference's.

The reference is read from a checkout given on the command line and never installed by this project; use the
version the parity fixtures name (facebookresearch/vggt as of October 2025, e.g. chenxiex/vggt at 44b3afb)::

    git clone https://github.com/facebookresearch/vggt /tmp/vggt-ref && git -C /tmp/vggt-ref checkout 44b3afb
    pip install einops                                  # the reference imports it; vggt-ft does not
    python benchmarks/backbone_vs_reference.py --reference /tmp/vggt-ref --frames 1 4 8 --rounds 2 [--compile]
    python benchmarks/backbone_vs_reference.py --reference /tmp/vggt-ref --device cuda --dtype bfloat16 \
        --frames 1 2 4 8 10 20 50 100 200 --repeats 3       # the paper's Table 9 shapes on a GPU

``--rounds N`` runs each (implementation, S) N times in fresh processes, alternating reference and ours with the
order flipped each round, and prints every round's ratio: on a shared or thermally throttled machine the ratio of
one pair moves by 10 % or more, and the median over rounds is the number to quote.

``--profile`` adds, per run, where the time goes (wall time per part, from forward hooks) and the top ATen ops.
``--compile`` runs ours with ``VGGT.compile_blocks()``; a first forward compiles before the measured ones.
Nothing else may run on the machine meanwhile: on a 2-core CPU one other busy process moves times by 10-50 %.

Memory on the CPU is resident-set size (it includes allocator slack and the Python process, ~0.4 GB): "above
weights" is the peak during the cold run minus the resident set once the weights are loaded, "total" the peak
itself. On CUDA both are ``torch.cuda.max_memory_allocated``-based. Weights are float32 in both; ``--dtype
bfloat16`` runs the forward under autocast, as the reference's README does (note: on the CPU the reference's heads
stay under autocast, since it turns off CUDA autocast only, while ours run the heads in float32 as on a GPU).
``--ours-weights-dtype bfloat16`` loads our aggregator's weights as bfloat16 (``VGGT.from_pretrained(dtype=...)``).
``--ours-frames-chunk-size N`` runs our DPT heads N frames at a time (``VGGT.set_frames_chunk_size``; the
reference's and our default: 8), which bounds the heads' full-resolution activations.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from contextlib import nullcontext
from pathlib import Path

import torch

OUTPUT_KEYS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")
PARTS = ("aggregator.patch_embed", "aggregator.frame_blocks", "aggregator.global_blocks", "camera_head",
         "depth_head", "point_head")


def default_weights() -> Path:
    return Path(tempfile.gettempdir()) / "vggt-ft-bench" / "vggt-1b-seed0.safetensors"


def make_weights(path: Path) -> None:
    """Seeded random VGGT-1B weights (no track head) in the released checkpoint's names, written atomically."""
    from safetensors.torch import save_file

    from vggt_ft.backbone import VGGT

    torch.manual_seed(0)
    model = VGGT("vggt-1b", enable_track=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    part = path.with_name(path.name + f".{os.getpid()}.part")
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(part))
    os.replace(part, path)


# ---------------------------------------------------------------------------------------------------- child
def rss_bytes(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) * 1024
    raise RuntimeError(f"/proc/self/status has no {field}")


def reset_peak_rss() -> None:
    Path("/proc/self/clear_refs").write_text("5")  # Linux >= 4.0: VmHWM := VmRSS


def build_reference(checkout: Path, device: str = "cpu", **heads) -> torch.nn.Module:
    """The reference's ``VGGT(**heads)`` from ``checkout``, its parameters left uninitialised (weights follow)."""
    if str(checkout) not in sys.path:
        sys.path.insert(0, str(checkout))
    from vggt.models.vggt import VGGT as RefVGGT

    # Its constructor calls .item() (so no meta device): build it with the random initialisers switched off.
    skipped = {name: getattr(torch.nn.init, name) for name in
               ("kaiming_uniform_", "uniform_", "normal_", "trunc_normal_", "zeros_", "ones_", "constant_")}
    for name in skipped:
        setattr(torch.nn.init, name, lambda tensor, *a, **k: tensor)
    try:
        with torch.device(device):
            return RefVGGT(**heads)
    finally:
        for name, fn in skipped.items():
            setattr(torch.nn.init, name, fn)


def load_reference(checkout: Path, weights: Path, device: str) -> torch.nn.Module:
    from safetensors.torch import load_file

    model = build_reference(checkout, device, enable_track=False)
    state = load_file(str(weights), device=device)
    model.load_state_dict(state, strict=True)
    del state
    return model


def load_ours(weights: Path, device: str, weights_dtype: torch.dtype) -> torch.nn.Module:
    from vggt_ft.backbone import VGGT

    return VGGT.from_pretrained(weights, "vggt-1b", enable_track=False, dtype=weights_dtype, device=device)


def part_timer(model: torch.nn.Module, device: str) -> dict[str, float]:
    """Wall seconds per part of the model, accumulated by forward hooks."""
    totals = {p: 0.0 for p in PARTS}
    modules = dict(model.named_modules())
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)

    def attach(name: str, module: torch.nn.Module, part: str) -> None:
        start: list[float] = []

        def pre(*_):
            sync()
            start.append(time.perf_counter())

        def post(*_):
            sync()
            totals[part] += time.perf_counter() - start.pop()

        module.register_forward_pre_hook(pre)
        module.register_forward_hook(post)

    for part in PARTS:
        mod = modules.get(part)
        if isinstance(mod, torch.nn.ModuleList):
            for i, block in enumerate(mod):
                attach(f"{part}.{i}", block, part)
        elif mod is not None:
            attach(part, mod, part)
    return totals


def child(args) -> None:
    torch.manual_seed(0)
    device = args.device
    dtype = getattr(torch, args.dtype)
    if args.impl == "reference":
        model = load_reference(Path(args.reference), Path(args.weights), device)
    else:
        model = load_ours(Path(args.weights), device, getattr(torch, args.ours_weights_dtype))
        model.set_frames_chunk_size(args.ours_frames_chunk_size or None)
        if args.compile:
            model.compile_blocks()
    model.eval()
    images = torch.rand(1, args.S, 3, args.height, args.width, generator=torch.Generator().manual_seed(1)).to(device)
    weights_bytes = sum(t.numel() * t.element_size() for t in model.state_dict().values())
    autocast = torch.autocast(device, dtype=dtype) if dtype != torch.float32 else nullcontext()
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)

    def forward():
        with torch.inference_mode(), autocast:
            out = model(images)
        sync()
        return out

    if args.compile:
        forward()  # compiles: not what a forward costs; the measured "cold" run follows it
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
    else:
        # Memory-mapped weights become resident when first read: read them all now, so that the base counts them.
        with torch.no_grad():
            for t in model.state_dict().values():
                t.float().sum()
        base = rss_bytes("VmRSS")
        reset_peak_rss()
    t0 = time.perf_counter()
    out = forward()
    cold = time.perf_counter() - t0
    if device == "cuda":
        peak_total = torch.cuda.max_memory_allocated()
    else:
        peak_total = rss_bytes("VmHWM")
    if args.outputs:
        from safetensors.torch import save_file
        save_file({k: out[k].float().cpu().contiguous() for k in OUTPUT_KEYS}, args.outputs)
    del out
    totals = part_timer(model, device) if args.profile else None
    times = []
    for r in range(args.repeats):
        if args.profile and r == args.repeats - 1:
            for k in totals:
                totals[k] = 0.0
            with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
                t0 = time.perf_counter()
                forward()
                times.append(time.perf_counter() - t0)
            print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25), file=sys.stderr)
        else:
            t0 = time.perf_counter()
            forward()
            times.append(time.perf_counter() - t0)
    print(json.dumps({"cold_s": cold, "time_s": statistics.median(times) if times else cold, "base": base,
                      "weights": weights_bytes, "peak_total": peak_total, "peak_above": peak_total - base,
                      "parts": totals}))


# ---------------------------------------------------------------------------------------------------- parent
def run_child(args, impl: str, S: int, dtype: str, outputs: Path) -> dict:
    cmd = [sys.executable, __file__, "--child", impl, "--S", str(S), "--dtype", dtype, "--reference", args.reference,
           "--weights", str(args.weights), "--device", args.device, "--height", str(args.height),
           "--width", str(args.width), "--repeats", str(args.repeats), "--outputs", str(outputs),
           "--ours-weights-dtype", args.ours_weights_dtype,
           "--ours-frames-chunk-size", str(args.ours_frames_chunk_size)] + (["--profile"] if args.profile else []) \
        + (["--compile"] if args.compile else [])
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{impl} S={S} {dtype} failed:\n{proc.stderr[-4000:]}")
    if args.profile:
        print(f"## {impl} S={S} {dtype}\n{proc.stderr}", file=sys.stderr)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def max_rel_diff(ours: Path, ref: Path) -> float:
    from safetensors.torch import load_file

    a, b = load_file(str(ours)), load_file(str(ref))
    return max(float(((a[k] - b[k]).abs() / (1 + b[k].abs())).max()) for k in OUTPUT_KEYS)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--reference", required=True, help="a facebookresearch/vggt checkout (the folder holding vggt/)")
    p.add_argument("--weights", type=Path, default=default_weights(),
                   help="VGGT-1B safetensors (reference names); made from seeded random weights when missing")
    p.add_argument("--frames", type=int, nargs="+", default=[1, 4, 8])
    p.add_argument("--dtype", nargs="+", default=["float32"], choices=["float32", "bfloat16"])
    p.add_argument("--height", type=int, default=336)
    p.add_argument("--width", type=int, default=518)
    p.add_argument("--device", default="cpu")
    p.add_argument("--repeats", type=int, default=1, help="timed runs after the cold one (0: time the cold run)")
    p.add_argument("--rounds", type=int, default=1,
                   help="fresh-process pairs per S, order flipped each round; time: medians over rounds")
    p.add_argument("--ours-weights-dtype", default="float32", choices=["float32", "bfloat16"])
    p.add_argument("--ours-frames-chunk-size", type=int, default=8,
                   help="frames per DPT chunk in ours (the reference's heads: 8); 0: all frames at once")
    p.add_argument("--compile", action="store_true", help="ours with VGGT.compile_blocks() (the cold run compiles)")
    p.add_argument("--only", choices=["ours", "reference"], help="run one implementation (profiling)")
    p.add_argument("--profile", action="store_true")
    p.add_argument("--child", dest="impl", default=None, help=argparse.SUPPRESS)
    p.add_argument("--S", type=int, help=argparse.SUPPRESS)
    p.add_argument("--outputs", default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.impl is not None:
        args.dtype = args.dtype[0]
        child(args)
        return
    if args.ours_frames_chunk_size < 0:
        p.error(f"--ours-frames-chunk-size: expected frames per chunk >= 1, or 0 for all, got "
                f"{args.ours_frames_chunk_size}")
    if args.rounds < 1:
        p.error(f"--rounds: expected 1 or more, got {args.rounds}")
    if not (Path(args.reference) / "vggt" / "models" / "vggt.py").is_file():
        p.error(f"--reference {args.reference}: no vggt/models/vggt.py there; pass a facebookresearch/vggt checkout")
    if not args.weights.exists():
        print(f"# writing seeded random VGGT-1B weights to {args.weights}", flush=True)
        make_weights(args.weights)
    impls = [args.only] if args.only else ["reference", "ours"]
    gib = 2 ** 30
    chunk = args.ours_frames_chunk_size or "all"
    print(f"# VGGT-1B (camera + depth + point heads) on {args.device}, {torch.get_num_threads()} threads, "
          f"{args.height}x{args.width}, ours' weights {args.ours_weights_dtype}, DPT frames per chunk {chunk}"
          f"{', compiled' if args.compile else ''}; time: median of {args.repeats} warm runs"
          f"{f', median over {args.rounds} rounds' if args.rounds > 1 else ''} (first round's cold run in brackets); "
          f"memory: the cold run's peak RSS, GiB")
    print(f"{'dtype':>8} {'S':>4} | {'ref s':>13} {'ours s':>13} {'ratio':>6} | {'ref above':>9} {'ours above':>10} "
          f"{'ratio':>6} | {'ref total':>9} {'ours total':>10} {'ratio':>6} | {'max rel diff':>12}")
    with tempfile.TemporaryDirectory() as tmp:
        for dtype in args.dtype:
            for S in args.frames:
                rounds = []  # reference and ours alternate, the order flipped each round (ABBA): drift cancels
                for k in range(args.rounds):
                    order = impls if k % 2 == 0 else impls[::-1]
                    rounds.append({impl: run_child(args, impl, S, dtype, Path(tmp) / f"{impl}.safetensors")
                                   for impl in order})
                r = rounds[0]
                median_s = {impl: statistics.median(x[impl]["time_s"] for x in rounds) for impl in impls}
                if len(r) == 1:
                    (impl, v), = r.items()
                    print(f"{dtype:>8} {S:>4} | {impl}: {median_s[impl]:.2f} s (cold {v['cold_s']:.2f}), above "
                          f"{v['peak_above'] / gib:.2f}, total {v['peak_total'] / gib:.2f} GiB, parts "
                          + json.dumps({k: round(t, 2) for k, t in (v['parts'] or {}).items()}), flush=True)
                    continue
                a, b = r["ours"], r["reference"]
                diff = max_rel_diff(Path(tmp) / "ours.safetensors", Path(tmp) / "reference.safetensors")
                ratios = [x["ours"]["time_s"] / x["reference"]["time_s"] for x in rounds]
                print(f"{dtype:>8} {S:>4} | {median_s['reference']:6.2f} ({b['cold_s']:5.1f}) "
                      f"{median_s['ours']:6.2f} ({a['cold_s']:5.1f}) "
                      f"{statistics.median(ratios):6.3f} | {b['peak_above'] / gib:9.2f} {a['peak_above'] / gib:10.2f} "
                      f"{a['peak_above'] / b['peak_above']:6.3f} | {b['peak_total'] / gib:9.2f} "
                      f"{a['peak_total'] / gib:10.2f} {a['peak_total'] / b['peak_total']:6.3f} | {diff:12.2e}", flush=True)
                if args.rounds > 1:
                    pairs = ", ".join(f"({x['reference']['time_s']:.2f}, {x['ours']['time_s']:.2f})" for x in rounds)
                    print(f"#   time ratio per round: {' '.join(f'{x:.3f}' for x in ratios)}; seconds per round "
                          f"(reference, ours): {pairs}", flush=True)
                if args.profile:
                    for impl in impls:
                        print(f"#   {impl} parts (s): " + json.dumps({k: round(t, 2) for k, t in r[impl]['parts'].items()}))


if __name__ == "__main__":
    main()
