"""The main job as a user runs it (`vggt-ft fit nvs`), against the same recipe on the `tiny` backbone, from random
init and from the shipped weights, in one run.

Each is the recipe as shipped but for the backbone (its ``tiny-p7`` from random init; ``tiny`` from random init;
``tiny`` from ``tiny-synthetic``), run as a subprocess of the CLI: wall time, and held-out PSNR on the recipe's 8
validation scenes at each validation. Two baselines that need no training frame what the numbers mean on these
scenes: each target filled with its scene's mean input colour, and each target replaced by the input view whose
camera centre is nearest (what a model that ignores the target camera could at best do without blending).

    python benchmarks/nvs_main_job.py                  # three runs, about 3 x 3 minutes on 2 idle CPU cores
    python benchmarks/nvs_main_job.py --steps 100      # shorter
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import torch
from stand_in_vs_scratch import fit_recipe  # the same subprocess fit and CSV read (benchmarks/ is on sys.path)


#: name -> (backbone config, weights); the first is the recipe as shipped
RUNS = {"recipe (tiny-p7, random init)": ("tiny-p7", "null"),
        "tiny, random init": ("tiny", "null"),
        "tiny from tiny-synthetic": ("tiny", "tiny-synthetic")}


def fit(config: str, weights: str, steps: int, run: Path, extra: list[str]) -> tuple[float, list[tuple[int, float]]]:
    return fit_recipe("nvs", weights, steps, run, "val/psnr",
                      [f"--model.init_args.backbone.init_args.config={config}", *extra])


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
    parser.add_argument("extra", nargs="*", help="more overrides for every run, e.g. --trainer.val_check_interval=50")
    args = parser.parse_args()
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for i, (name, (config, weights)) in enumerate(RUNS.items()):
            results[name] = fit(config, weights, args.steps, Path(tmp) / str(i), args.extra)
            print(f"{name}: {results[name][0]:.0f} s, held-out PSNR by step {results[name][1]}", flush=True)
    base = baselines()
    print(f"\nvggt-ft fit nvs, {args.steps} steps, held-out PSNR (dB) on the recipe's 8 validation scenes:")
    recipe_seconds, recipe_values = results[next(iter(RUNS))]
    for name, (seconds, values) in results.items():
        print(f"  {name:30s} {values[-1][1]:6.2f}   ({seconds:.0f} s; recipe - this: "
              f"{recipe_values[-1][1] - values[-1][1]:+.2f} dB, time ratio recipe / this {recipe_seconds / seconds:.2f})")
    for name, value in base.items():
        print(f"  {name:30s} {value:6.2f}   (no training)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
