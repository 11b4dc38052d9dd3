"""The main job as a user runs it (`vggt-ft fit nvs`), from the shipped weights and from scratch, in one run.

Each is the recipe as shipped but for the backbone's weights (``tiny-synthetic`` against ``null``), run as a
subprocess of the CLI: wall time, and held-out PSNR on the recipe's 8 validation scenes at each validation. Two
baselines that need no training frame what the numbers mean on these scenes: each target filled with its
scene's mean input colour, and each target replaced by the input view whose camera centre is nearest (what a
model that ignores the target camera could at best do without blending).

    python benchmarks/nvs_main_job.py                  # both runs, about 2 x 4 minutes on 2 idle CPU cores
    python benchmarks/nvs_main_job.py --steps 100      # shorter
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import torch
from stand_in_vs_scratch import fit_recipe  # the same subprocess fit and CSV read (benchmarks/ is on sys.path)


def fit(weights: str, steps: int, run: Path, extra: list[str]) -> tuple[float, list[tuple[int, float]]]:
    return fit_recipe("nvs", weights, steps, run, "val/psnr", extra)


def baselines() -> dict[str, float]:
    """Mean-colour and nearest-input-view PSNR on the recipe's validation scenes (seed 100000)."""
    from vggt_ft.tasks.nvs import SyntheticObjectViews
    from vggt_ft.tasks.nvs.metrics import psnr_per_image

    views = SyntheticObjectViews(8, num_context=4, num_target=2, image_size=56, num_objects=4, fov_deg=40.0,
                                 seed=100000)
    mean, nearest = [], []
    for item in views:
        context, target = item["context_images"], item["target_images"]
        colour = context.mean(dim=(0, 2, 3))[None, :, None, None].expand_as(target)
        mean.append(psnr_per_image(colour, target).mean())

        def centres(e):  # camera centres of OpenCV camera-from-world [R | t]: -R^T t
            return -(e[..., :3].transpose(-1, -2) @ e[..., 3:])[..., 0]
        distance = torch.cdist(centres(item["target_extrinsics"]), centres(item["context_extrinsics"]))
        nearest.append(psnr_per_image(context[distance.argmin(dim=1)], target).mean())
    return {"mean input colour": float(torch.stack(mean).mean()),
            "nearest input view": float(torch.stack(nearest).mean())}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=500, help="training steps (the recipe's: 500)")
    parser.add_argument("extra", nargs="*", help="more overrides for both runs, e.g. --trainer.val_check_interval=50")
    args = parser.parse_args()
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for weights in ("tiny-synthetic", "null"):
            results[weights] = fit(weights, args.steps, Path(tmp) / weights, args.extra)
            print(f"{weights}: {results[weights][0]:.0f} s, held-out PSNR by step {results[weights][1]}", flush=True)
    base = baselines()
    (t_ours, ours), (t_scratch, scratch) = results["tiny-synthetic"], results["null"]
    print(f"\nvggt-ft fit nvs, {args.steps} steps, held-out PSNR (dB) on the recipe's 8 validation scenes:")
    print(f"  from tiny-synthetic  {ours[-1][1]:6.2f}   ({t_ours:.0f} s)")
    print(f"  from scratch         {scratch[-1][1]:6.2f}   ({t_scratch:.0f} s)")
    for name, value in base.items():
        print(f"  {name:20s} {value:6.2f}   (no training)")
    print(f"shipped - scratch: {ours[-1][1] - scratch[-1][1]:+.2f} dB; time ratio shipped / scratch: "
          f"{t_ours / t_scratch:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
