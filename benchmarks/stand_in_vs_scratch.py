"""Each recipe's embedded default fine-tuned from the shipped ``tiny-synthetic`` weights against the same recipe
from random init (with the recipe's backbone config, which for nvs is not the weights' ``tiny``), same steps,
same run: the metric each recipe's best checkpoint is judged by (its first
``ModelCheckpoint``'s ``monitor``) at the last validation, and wall time.

    python benchmarks/stand_in_vs_scratch.py --steps 100                 # every recipe
    python benchmarks/stand_in_vs_scratch.py --steps 300 --recipes geometry fisheye

(``benchmarks/nvs_main_job.py`` is the main job's own comparison, with baselines.)
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

RECIPES = ("geometry", "nvs", "tracking", "fisheye", "dynamic", "priors")
ROOT = Path(__file__).resolve().parents[1]


def monitor(recipe: str) -> tuple[str, str]:
    """``(metric, "max" | "min")`` of the recipe's first monitored ModelCheckpoint."""
    config = yaml.safe_load((ROOT / "recipes" / f"{recipe}.yaml").read_text())
    for callback in config["trainer"]["callbacks"]:
        args = callback.get("init_args") or {}
        if args.get("monitor"):
            return args["monitor"], args.get("mode", "min")
    raise SystemExit(f"recipes/{recipe}.yaml has no monitored ModelCheckpoint")


def fit_recipe(recipe: str, weights: str, steps: int, run: Path, metric: str,
               extra: list[str] | tuple[str, ...] = ()) -> tuple[float, list[tuple[int, float]]]:
    """``vggt-ft fit RECIPE`` from ``weights`` for ``steps`` steps in a subprocess, CSV logs under ``run``: its wall
    time and ``(step, value)`` of ``metric`` at each validation."""
    command = [sys.executable, "-m", "vggt_ft.cli", "fit", recipe,
               f"--model.init_args.backbone.init_args.weights={weights}", f"--trainer.max_steps={steps}",
               f"--trainer.default_root_dir={run}", "--trainer.logger=[{class_path: vggt_ft.loggers.CSVLogger}]",
               *extra]
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(command)} failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}")
    rows = list(csv.DictReader(next(run.glob("csv/version_*/metrics.csv")).open()))
    return seconds, [(int(r["step"]), float(r[metric])) for r in rows if r.get(metric)]


def fit(recipe: str, weights: str, steps: int, run: Path, metric: str) -> tuple[float, float]:
    """:func:`fit_recipe` validating twice; the wall time and the last validation's ``metric``."""
    extra = [f"--trainer.val_check_interval={max(steps // 2, 1)}"]
    if recipe == "tracking":  # its feature phase would take every step of a short run
        extra += [f"--model.init_args.feature_warmup_steps={steps // 4}",
                  f"--model.init_args.lr_scheduler.init_args.restarts=[{steps // 4}]"]
    if weights != "null":  # the weights' own architecture (tiny), whatever the recipe's is (nvs: tiny-p7)
        extra.append("--model.init_args.backbone.init_args.config=null")
    seconds, values = fit_recipe(recipe, weights, steps, run, metric, extra)
    return seconds, values[-1][1]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--recipes", nargs="+", default=list(RECIPES), choices=RECIPES)
    args = parser.parse_args()
    lines = []
    with tempfile.TemporaryDirectory() as tmp:
        for recipe in args.recipes:
            metric, mode = monitor(recipe)
            shipped = fit(recipe, "tiny-synthetic", args.steps, Path(tmp) / recipe / "shipped", metric)
            scratch = fit(recipe, "null", args.steps, Path(tmp) / recipe / "scratch", metric)
            better = shipped[1] > scratch[1] if mode == "max" else shipped[1] < scratch[1]
            lines.append(f"{recipe:9s} {metric:14s} ({mode}) tiny-synthetic {shipped[1]:8.4f} ({shipped[0]:4.0f} s)  "
                         f"scratch {scratch[1]:8.4f} ({scratch[0]:4.0f} s)  -> {'shipped' if better else 'scratch'} "
                         f"better; time ratio {shipped[0] / scratch[0]:.2f}")
            print(lines[-1], flush=True)
    print(f"\n{args.steps} steps per run:\n" + "\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
