"""One training step of VGGT-1B, ours (``vggt-ft fit geometry`` with the paper preset) against the reference trainer's.

Both sides train the same seeded random VGGT-1B (one safetensors file in the released names) on synthetic scenes
of ``vggt_ft.data.SyntheticScenes`` (one scene of S frames per step, square images), CPU float32 (``--device
cuda``: bf16 autocast on both sides, the reference trainer's amp and the preset's ``bf16-mixed``):

- **reference**: facebookresearch/vggt's ``training/`` as its trainer runs a step (``trainer.py``: the model in
  train mode, so every aggregator block goes through ``torch.utils.checkpoint``; ``freeze_modules``;
  ``normalize_camera_extrinsics_and_points_batch``; ``loss.MultitaskLoss`` with ``default.yaml``'s camera and
  depth terms; ``zero_grad(set_to_none=True)``, backward, ``GradientClipper`` at 1.0 per module, AdamW lr 5e-5,
  weight decay 0.05 on every trainable parameter). Read from a checkout given on the command line, never
  installed or vendored here (it imports ``einops``, ``wcmatch`` and ``iopath``: ``pip install einops wcmatch
  iopath``). Its bf16 autocast is ``torch.cuda.amp``: off on a CPU, as ours is at ``precision: 32-true``.
- **ours**: ``vggt-ft fit geometry configs/paper/geometry-finetune.yaml`` itself (LightningCLI, the task's
  loss, parameter groups, per-module clipping), with the weights, the CPU and the data's sizes set on the
  command line.

Settings: ``frozen`` (aggregator frozen, camera + depth heads train: the reference's default fine-tuning),
``last4`` (also the last 4 frame and 4 global aggregator blocks; the reference clips the aggregator at 1.0, so
ours gets ``grad_clip`` for it too), ``lora`` (ours only: the reference has no LoRA; the policy's defaults, rank 8 on the qkv, proj and MLP
linears of every aggregator block and the camera trunk, the heads training as in ``frozen``).

Each (side, setting, S, size) runs in a fresh process, alternating sides with the order flipped each round.
``--steps`` steps run; the first creates AdamW's moments. For each later step the process measures, between the
batch in hand and the optimiser step done: wall time, and peak resident memory above the resident memory at its
start (weights, AdamW moments, the framework; freed heap returned to the OS first, large blocks mmapped so that
freeing returns them), which is the step's activations, gradients and workspace: "above weights + optimiser".
The parent prints ours / reference (below 1 is better) and each side's trainable parameter count.

    python benchmarks/train_step_vs_reference.py --reference /tmp/vggt-ref                  # 224 px, S = 2 4 8
    python benchmarks/train_step_vs_reference.py --reference /tmp/vggt-ref --size 336 --frames 4 --rounds 2
    python benchmarks/train_step_vs_reference.py --reference /tmp/vggt-ref --settings last4 --frames 2
    python benchmarks/train_step_vs_reference.py --reference /tmp/vggt-ref --settings frozen last4 --frames 4 12 \
        --budget-gib 22      # the largest S each side trains within 22 GiB (extrapolated; then check with --only)

Nothing else may run on the machine meanwhile (on 2 cores a busy neighbour moves times by 10-50 %).
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import backbone_vs_reference as bvr  # noqa: E402  (its weights, reference builder and memory readers)

REPO = HERE.parent
SETTINGS = ("frozen", "last4", "lora")
LAST_K = 4
# Large blocks are mmapped (and so returned to the OS when freed) in both sides' processes: the resident set then
# follows what is allocated, instead of keeping glibc's cached heap from the step before.
CHILD_ENV = {"MALLOC_MMAP_THRESHOLD_": str(1 << 20), "MALLOC_TRIM_THRESHOLD_": str(1 << 20)}


# ----------------------------------------------------------------------------------------------- measuring
class Meter:
    """Brackets one training step: ``start()`` before the forward, ``stop()`` after the optimiser step.

    On the CPU memory is the resident set; on CUDA what PyTorch's allocator hands out (``memory_allocated``)."""

    def __init__(self, device: str = "cpu") -> None:
        self.steps: list[dict] = []
        self.cuda = device == "cuda"
        self._libc = None if self.cuda else ctypes.CDLL("libc.so.6")

    def _now(self) -> int:
        return torch.cuda.memory_allocated() if self.cuda else bvr.rss_bytes("VmRSS")

    def _peak(self) -> int:
        return torch.cuda.max_memory_allocated() if self.cuda else bvr.rss_bytes("VmHWM")

    def start(self) -> None:
        if self.cuda:
            torch.cuda.synchronize()
            self._base = self._now()
            torch.cuda.reset_peak_memory_stats()
        else:
            self._libc.malloc_trim(0)
            self._base = self._now()
            bvr.reset_peak_rss()
        self._phases: dict[str, float] = {}
        self._t0 = time.perf_counter()

    def mark(self, phase: str) -> None:
        """The peak so far of this step, above its start, as of the end of ``phase`` (printed with ``--phases``)."""
        self._phases[phase] = (self._peak() - self._base) / 2 ** 30

    def stop(self) -> None:
        if self.cuda:
            torch.cuda.synchronize()
        seconds = time.perf_counter() - self._t0
        self.steps.append({"time_s": seconds, "base": self._base, "above": self._peak() - self._base,
                           "phases": dict(self._phases)})

    def report(self, trainable: int) -> None:
        measured = self.steps[1:]  # the first step creates AdamW's moments: not a step like the others
        print(json.dumps({"time_s": statistics.median(s["time_s"] for s in measured),
                          "above": max(s["above"] for s in measured), "base": measured[0]["base"],
                          "first_s": self.steps[0]["time_s"], "trainable": trainable,
                          "phases": measured[-1]["phases"]}))


def scene_batch(S: int, size: int) -> dict[str, torch.Tensor]:
    """One synthetic scene of S frames, batched (B = 1), in ``render_scene``'s keys."""
    from vggt_ft.data import SyntheticScenes
    from vggt_ft.data.synthetic import SceneConfig

    scenes = SyntheticScenes(1, SceneConfig(num_frames=S, height=size, width=size, num_objects=4, motion="static",
                                            num_tracks=0), seed=0)
    return {k: v[None] for k, v in scenes[0].items() if isinstance(v, torch.Tensor)}


# ----------------------------------------------------------------------------------------------- reference
def reference_batch(S: int, size: int) -> dict[str, torch.Tensor]:
    """The reference trainer's batch keys from a synthetic scene (OpenCV camera-from-world, depth in z)."""
    scene = scene_batch(S, size)
    depth, K, E = scene["depth"], scene["intrinsics"], scene["extrinsics"]
    H, W = depth.shape[-2:]
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    fx, fy = K[..., 0, 0, None, None], K[..., 1, 1, None, None]
    cx, cy = K[..., 0, 2, None, None], K[..., 1, 2, None, None]
    cam_points = torch.stack([(xs - cx) / fx * depth, (ys - cy) / fy * depth, depth], dim=-1)
    return {"images": scene["images"], "depths": depth, "extrinsics": E, "intrinsics": K,
            "cam_points": cam_points, "world_points": scene["world_points"], "point_masks": scene["valid"].bool()}


def build_reference(checkout: Path, weights: Path):
    from safetensors.torch import load_file

    model = bvr.build_reference(checkout, enable_camera=True, enable_depth=True, enable_point=False,
                                enable_track=False)
    own = model.state_dict()
    state = {k: v for k, v in load_file(str(weights)).items() if k in own}
    missing = sorted(set(own) - set(state))
    if missing:
        raise RuntimeError(f"{weights} lacks {missing[:5]}...")
    model.load_state_dict(state, strict=True)
    return model


def reference_child(args) -> None:
    checkout = Path(args.reference)
    sys.path[:0] = [str(checkout), str(checkout / "training")]
    from loss import MultitaskLoss
    from train_utils.freeze import freeze_modules
    from train_utils.gradient_clip import GradientClipper
    from train_utils.normalization import normalize_camera_extrinsics_and_points_batch

    torch.manual_seed(0)
    device = args.device
    model = build_reference(checkout, Path(args.weights)).to(device)
    if args.setting == "frozen":
        frozen = ["*aggregator*"]
    elif args.setting == "last4":
        depth = len(model.aggregator.frame_blocks)
        frozen = ["aggregator.patch_embed"] + [
            f"aggregator.{kind}.{i}" for kind in ("frame_blocks", "global_blocks") for i in range(depth - LAST_K)]
    else:
        raise SystemExit(f"the reference has no {args.setting!r} setting")
    model = freeze_modules(model, patterns=frozen)
    if args.setting == "last4":  # tokens are parameters, not modules: freeze_modules' globs name modules
        model.aggregator.camera_token.requires_grad_(False)
        model.aggregator.register_token.requires_grad_(False)
    loss_fn = MultitaskLoss(camera={"weight": 5.0, "loss_type": "l1"},
                            depth={"weight": 1.0, "gradient_loss_fn": "grad", "valid_range": 0.98})
    clipper = GradientClipper([{"module_name": ["aggregator"], "max_norm": 1.0, "norm_type": 2},
                               {"module_name": ["depth"], "max_norm": 1.0, "norm_type": 2},
                               {"module_name": ["camera"], "max_norm": 1.0, "norm_type": 2}])
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=5e-5, weight_decay=0.05)
    # Its trainer's amp (default.yaml: bf16) is torch.cuda.amp: on for CUDA, a no-op on the CPU.
    cuda = device == "cuda"
    autocast = torch.autocast("cuda", dtype=torch.bfloat16, enabled=cuda)
    scaler = torch.amp.GradScaler("cuda", enabled=cuda)
    model.train()
    clipper.setup_clipping(model)
    meter = Meter(device)
    for step in range(args.steps):
        batch = {k: v.to(device) for k, v in reference_batch(args.S, args.size).items()}
        optimizer.zero_grad(set_to_none=True)  # as the trainer does first: the step's gradients are its own
        meter.start()
        e, cp, wp, d = normalize_camera_extrinsics_and_points_batch(
            extrinsics=batch["extrinsics"], cam_points=batch["cam_points"], world_points=batch["world_points"],
            depths=batch["depths"], point_masks=batch["point_masks"])
        batch.update(extrinsics=e, cam_points=cp, world_points=wp, depths=d)
        with autocast:
            loss = loss_fn(model(images=batch["images"]), batch)["objective"]
        if not torch.isfinite(loss):
            raise RuntimeError(f"reference step {step}: loss {loss.item()}")
        meter.mark("forward")
        scaler.scale(loss).backward()
        meter.mark("backward")
        scaler.unscale_(optimizer)
        clipper(model=model)
        scaler.step(optimizer)
        scaler.update()
        meter.stop()
    meter.report(sum(p.numel() for p in params))


# ----------------------------------------------------------------------------------------------- ours
def ours_argv(args) -> list[str]:
    backbone = "--model.init_args.backbone.init_args"
    argv = ["fit", "geometry", str(REPO / "configs/paper/geometry-finetune.yaml"),
            f"{backbone}.weights={args.weights}",
            *(["--trainer.accelerator=gpu", "--trainer.devices=1"] if args.device == "cuda" else
              ["--trainer.accelerator=cpu", "--trainer.devices=1", "--trainer.precision=32-true"]),
            f"--trainer.max_steps={args.steps}", "--trainer.limit_val_batches=0", "--trainer.num_sanity_val_steps=0",
            "--trainer.val_check_interval=null", "--trainer.check_val_every_n_epoch=null",
            "--trainer.enable_checkpointing=false", "--trainer.logger=false", "--trainer.enable_progress_bar=false",
            "--trainer.callbacks=[{class_path: __main__.StepCallback}]",
            f"--trainer.default_root_dir={args.run_dir}",
            f"--data.init_args.frames=[{args.S}, {args.S}]", f"--data.init_args.max_images={args.S}",
            "--data.init_args.batch_size=1", "--data.init_args.num_workers=0",
            "--data.init_args.train.init_args.num_scenes=8",
            f"--data.init_args.train.init_args.cfg_template={{height: {args.size}, width: {args.size}, "
            "num_objects: 4, motion: static, num_tracks: 0}"]
    if args.setting == "last4":
        argv += [f"{backbone}.trainable=last_k", f"{backbone}.last_k={LAST_K}",
                 "--model.init_args.grad_clip={backbone.model.camera_head: 1.0, backbone.model.depth_head: 1.0, "
                 "backbone.model.aggregator: 1.0}"]
    elif args.setting == "lora":
        argv += [f"{backbone}.trainable=lora"]
    return argv + list(args.ours_flag)


def ours_child(args) -> None:
    import lightning.pytorch as L

    meter = Meter(args.device)

    class StepCallback(L.Callback):
        def on_train_batch_start(self, trainer, module, batch, batch_idx):
            module.zero_grad(set_to_none=True)  # Lightning zeroes them in its closure: the step's gradients are its own
            meter.start()

        def on_before_backward(self, trainer, module, loss):
            meter.mark("forward")

        def on_after_backward(self, trainer, module):
            meter.mark("backward")

        def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
            meter.stop()

        def on_train_end(self, trainer, module):
            meter.report(sum(p.numel() for p in module.parameters() if p.requires_grad))

    sys.modules["__main__"].StepCallback = StepCallback
    from vggt_ft.cli import main as vggt_ft_main

    code = vggt_ft_main(ours_argv(args))
    if code:
        raise SystemExit(code)


# ----------------------------------------------------------------------------------------------- parent
def run_child(args, side: str, setting: str, S: int, size: int, run_dir: Path) -> dict:
    cmd = [sys.executable, __file__, "--child", side, "--setting", setting, "--S", str(S), "--size", str(size),
           "--reference", str(args.reference), "--weights", str(args.weights), "--steps", str(args.steps),
           "--run-dir", str(run_dir), "--device", args.device] + [f"--ours-flag={f}" for f in args.ours_flag]
    proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, **CHILD_ENV})
    if proc.returncode != 0:
        raise RuntimeError(f"{side} {setting} S={S} {size}px failed:\n{proc.stderr[-4000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def measure(args, setting: str, size: int, S: int, tmp: Path) -> dict:
    """One row: per side, the median step time (s), the first round's peak above weights + moments (GiB), trainable
    parameters and peaks per phase. ``args``: this script's options (reference, weights, steps, rounds, only,
    device, ours_flag)."""
    sides = [args.only] if args.only else (["ours"] if setting == "lora" else ["reference", "ours"])
    rounds = []
    for k in range(args.rounds):
        order = sides if k % 2 == 0 else sides[::-1]
        rounds.append({side: run_child(args, side, setting, S, size, tmp / f"run{k}") for side in order})
    return {"setting": setting, "size": size, "S": S,
            "time_s": {side: statistics.median(r[side]["time_s"] for r in rounds) for side in sides},
            "above_gib": {side: rounds[0][side]["above"] / 2 ** 30 for side in sides},
            "total_gib": {side: (rounds[0][side]["base"] + rounds[0][side]["above"]) / 2 ** 30 for side in sides},
            "trainable": {side: rounds[0][side]["trainable"] for side in sides},
            "phases": {side: rounds[0][side]["phases"] for side in sides}}


def largest_S(rows: list[dict], side: str, budget_gib: float) -> str:
    """The largest S whose whole peak stays within ``budget_gib``, on the least-squares line of the whole peak against
    S through ``rows`` (``measure``'s), with the GiB per frame; the peak grows about linearly in S (activations per
    frame; attention is CPU flash attention, not a materialised S^2 matrix)."""
    slope, offset = np.polyfit([r["S"] for r in rows], [r["total_gib"][side] for r in rows], 1)
    if slope <= 0:
        return "unbounded by this line (the peak did not grow with S)"
    return f"{int((budget_gib - offset) // slope)} ({slope:.3f} GiB a frame above {offset:.2f})"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--reference", required=True, help="a facebookresearch/vggt checkout (holding vggt/, training/)")
    p.add_argument("--weights", type=Path, default=None,
                   help="VGGT-1B safetensors (reference names); seeded random weights when not given")
    p.add_argument("--settings", nargs="+", default=["frozen", "last4", "lora"], choices=SETTINGS)
    p.add_argument("--frames", type=int, nargs="+", default=[2, 4, 8])
    p.add_argument("--size", type=int, nargs="+", default=[224], help="square image side, a multiple of 14")
    p.add_argument("--steps", type=int, default=2, help="steps per process (>= 2: the first is not measured)")
    p.add_argument("--rounds", type=int, default=1, help="fresh-process pairs, order flipped each round")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"],
                   help="cuda: both sides in bf16 autocast, as the reference trainer's default.yaml and the preset's "
                        "precision (bf16-mixed) have it; memory from PyTorch's allocator")
    p.add_argument("--only", choices=["ours", "reference"])
    p.add_argument("--phases", action="store_true",
                   help="also print each side's peak as of the end of the forward (loss included) and the backward")
    p.add_argument("--ours-flag", action="append", default=[],
                   help="one more vggt-ft command-line flag for ours (e.g. a lever under test); repeatable")
    p.add_argument("--budget-gib", type=float, default=None,
                   help="also print, per side, the largest S whose whole peak (weights, moments, the step) stays "
                        "within this many GiB: the line through the measured S values, extrapolated (run that S "
                        "with --only to measure it)")
    p.add_argument("--child", dest="side", help=argparse.SUPPRESS)
    p.add_argument("--setting", help=argparse.SUPPRESS)
    p.add_argument("--S", type=int, help=argparse.SUPPRESS)
    p.add_argument("--run-dir", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.side is not None:
        args.size = args.size[0]
        (reference_child if args.side == "reference" else ours_child)(args)
        return
    if args.steps < 2:
        p.error(f"--steps: the first step is not measured, so at least 2; got {args.steps}")
    if not (Path(args.reference) / "training" / "loss.py").is_file():
        p.error(f"--reference {args.reference}: no training/loss.py there; pass a facebookresearch/vggt checkout")
    bad = [s for s in args.size if s % 14]
    if bad:
        p.error(f"--size {bad}: VGGT takes sides that are multiples of its patch size, 14")
    if args.weights is None:
        args.weights = bvr.default_weights()
        if not args.weights.exists():
            print(f"# writing seeded random VGGT-1B weights to {args.weights}", flush=True)
            bvr.make_weights(args.weights)
    where = (f"CUDA ({torch.cuda.get_device_name()}), bf16 autocast" if args.device == "cuda" else
             f"the CPU, {torch.get_num_threads()} threads, float32")
    print(f"# VGGT-1B training step on {where}; time: median of steps "
          f"2..{args.steps}{f', median over {args.rounds} rounds' if args.rounds > 1 else ''}; memory: peak "
          f"{'allocated' if args.device == 'cuda' else 'RSS'} above the step's start (weights + AdamW moments), GiB, "
          "first round")
    print(f"{'setting':>7} {'px':>4} {'S':>3} | {'ref s':>7} {'ours s':>7} {'ratio':>6} | {'ref GiB':>7} "
          f"{'ours GiB':>8} {'ratio':>6} | trainable ref / ours")
    with tempfile.TemporaryDirectory() as tmp:
        for setting in args.settings:
            for size in args.size:
                rows = []
                for S in args.frames:
                    row = measure(args, setting, size, S, Path(tmp))
                    rows.append(row)
                    t, m, n = row["time_s"], row["above_gib"], row["trainable"]
                    print("#   whole peak, GiB: " + ", ".join(f"{side} {v:.2f}" for side, v in row["total_gib"].items()))
                    if args.phases:
                        print("#   peak so far, GiB: " + "; ".join(
                            f"{side} " + ", ".join(f"{k} {v:.2f}" for k, v in phases.items())
                            for side, phases in row["phases"].items()))
                    if len(t) == 1:
                        (side,) = t
                        print(f"{setting:>7} {size:>4} {S:>3} | {side}: {t[side]:.2f} s, {m[side]:.2f} GiB above, "
                              f"{n[side]:,} trainable", flush=True)
                        continue
                    print(f"{setting:>7} {size:>4} {S:>3} | {t['reference']:7.2f} {t['ours']:7.2f} "
                          f"{t['ours'] / t['reference']:6.3f} | {m['reference']:7.2f} {m['ours']:8.2f} "
                          f"{m['ours'] / m['reference']:6.3f} | {n['reference']:,} / {n['ours']:,}", flush=True)
                if args.budget_gib is not None and len(rows) >= 2:
                    print(f"# largest S within {args.budget_gib:g} GiB ({setting}, {size} px), extrapolated: " +
                          ", ".join(f"{side} {largest_S(rows, side, args.budget_gib)}" for side in rows[0]["total_gib"]))

if __name__ == "__main__":
    main()
