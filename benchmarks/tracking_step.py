"""Training step time of the tracking recipe's model: backbone fully trained against frozen (the frozen variant).

    OMP_NUM_THREADS=1 python benchmarks/tracking_step.py [--steps 10] [--config tiny] [--size 112]

Builds the recipe's TrackingTask (``recipes/tracking.yaml``: tiny VGGT, its small CoTracker2, feature_norm) twice
from the same seed: ``full`` (``trainable: full``, what the recipe trains) and ``frozen`` (``trainable: frozen``,
``train_heads: false``, as ``configs/cache/tracking-frozen.yaml``: VGGT fixed, the 1x1 adapter and CoTracker2
train; without its feature cache, so the frozen VGGT still runs forward). Both time CoTracker2-phase steps
(forward, backward, AdamW step; no feature warm-up) on the same batches of synthetic clips, after one untimed
step; printed: median seconds per step and the frozen / full ratio, and the trainable parameter counts.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
import yaml
from torch.utils.data import default_collate

from vggt_ft.backbone import VGGTBackbone
from vggt_ft.cli import RECIPES_DIR
from vggt_ft.tasks.tracking import SyntheticTracks, TrackingTask


def build(mode: str, args) -> TrackingTask:
    recipe = yaml.safe_load((RECIPES_DIR / "tracking.yaml").read_text())["model"]["init_args"]
    torch.manual_seed(0)
    frozen = mode == "frozen"
    backbone = VGGTBackbone(args.config, heads=["track_features"], trainable="frozen" if frozen else "full",
                            train_heads=not frozen, verbose=False)
    tracker = {**recipe["tracker"], "model_resolution": [args.size, args.size]}
    return TrackingTask(backbone, tracker=tracker, feature_norm=recipe["feature_norm"],
                        vis_weight=recipe["vis_weight"], train_iters=recipe["train_iters"])


def time_steps(task: TrackingTask, batches: list[dict], lr: float) -> list[float]:
    params = [p for p in task.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=lr)
    task.train()
    times = []
    for i, batch in enumerate(batches):
        start = time.perf_counter()
        losses, _ = task.compute_loss(batch, "train")
        opt.zero_grad(set_to_none=True)
        losses["loss"].backward()
        opt.step()
        if i:  # the first step warms allocators and caches
            times.append(time.perf_counter() - start)
    return times


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=10, help="timed steps per mode")
    p.add_argument("--config", default="tiny", help="backbone preset or config file")
    p.add_argument("--size", type=int, default=112, help="clip side (a multiple of 14) and model resolution")
    p.add_argument("--frames", type=int, default=8)
    p.add_argument("--tracks", type=int, default=64)
    p.add_argument("--batch-size", type=int, default=2)
    args = p.parse_args()

    data = SyntheticTracks(args.batch_size * (args.steps + 1), num_frames=args.frames, height=args.size,
                           width=args.size, num_tracks=args.tracks, motion=["rigid", "deform"], texture_noise=0.2)
    batches = [default_collate([data[i * args.batch_size + j] for j in range(args.batch_size)])
               for i in range(args.steps + 1)]
    medians = {}
    for mode in ("full", "frozen"):
        task = build(mode, args)
        trainable = sum(p.numel() for p in task.parameters() if p.requires_grad)
        medians[mode] = statistics.median(time_steps(task, batches, lr=2e-3))
        print(f"{mode:>6}: {medians[mode]:.3f} s/step (median of {args.steps}), {trainable / 1e6:.2f} M trainable")
    print(f"frozen / full step time: {medians['frozen'] / medians['full']:.2f}x")


if __name__ == "__main__":
    main()
