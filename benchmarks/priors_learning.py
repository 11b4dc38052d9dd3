"""Does the priors recipe use its priors? One checkpoint of ``vggt-ft fit priors`` validated with each prior given
and with none, against the geometry recipe (the same model, data and steps, no adapters), on the recipe's
held-out scenes.

    python benchmarks/priors_learning.py --steps 300

Stated before the run (printed PASS / FAIL per row, on the same checkpoint, "none" = ``eval_priors: []``):

- intrinsics given: pose AUC@30 above none's;
- poses given: pose AUC@30 above none's by at least 0.05;
- depth given (1 % of the pixels): depth AbsRel below 0.9x none's;
- all given: AbsRel below and AUC@30 above the geometry recipe's.

Scores are the last validation of each run (8 scenes of 4 frames, 112 px), through ``vggt-ft validate``.
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CSV = "--trainer.logger=[{class_path: vggt_ft.loggers.CSVLogger}]"
SETTINGS = {"none": "[]", "intrinsics": "[intrinsics]", "pose": "[pose]", "depth": "[depth]",
            "all": "[intrinsics, pose, depth]"}


def run(command: list[str]) -> float:
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "vggt_ft.cli", *command], capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"vggt-ft {' '.join(command)} failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}")
    return time.perf_counter() - start


def last_scores(folder: Path) -> dict[str, float]:
    rows = list(csv.DictReader(next(folder.glob("csv/version_*/metrics.csv")).open()))
    out: dict[str, float] = {}
    for row in rows:
        for key in ("val/abs_rel", "val/auc@30"):
            if row.get(key):
                out[key] = float(row[key])
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--priors-flags", nargs="*", default=[],
                        help="more flags for the priors fit, e.g. --model.init_args.backbone.init_args.trainable=full")
    args = parser.parse_args()
    steps = [f"--trainer.max_steps={args.steps}", f"--trainer.val_check_interval={args.steps}"]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        seconds = {}
        for recipe in ("priors", "geometry"):
            flags = args.priors_flags if recipe == "priors" else []
            seconds[recipe] = run(["fit", recipe, *steps, f"--trainer.default_root_dir={tmp / recipe}", CSV, *flags])
        scores = {"geometry": last_scores(tmp / "geometry")}
        ckpt = tmp / "priors" / "checkpoints" / "last.ckpt"
        for name, given in SETTINGS.items():
            folder = tmp / f"validate-{name}"
            run(["validate", "priors", f"--ckpt_path={ckpt}", f"--model.init_args.eval_priors={given}",
                 f"--trainer.default_root_dir={folder}", CSV])
            scores[name] = last_scores(folder)
    print(" ".join(["priors flags:", *args.priors_flags]) if args.priors_flags else "priors as shipped")
    print(f"{args.steps} steps: priors fit {seconds['priors']:.0f} s, geometry fit {seconds['geometry']:.0f} s")
    print("| given | AbsRel | AUC@30 |")
    print("| --- | --- | --- |")
    for name, s in scores.items():
        print(f"| {name} | {s['val/abs_rel']:.4f} | {s['val/auc@30']:.4f} |")
    none, geometry = scores["none"], scores["geometry"]
    checks = {
        "intrinsics: AUC@30 above none's": scores["intrinsics"]["val/auc@30"] > none["val/auc@30"],
        "pose: AUC@30 above none's by >= 0.05": scores["pose"]["val/auc@30"] >= none["val/auc@30"] + 0.05,
        "depth: AbsRel below 0.9x none's": scores["depth"]["val/abs_rel"] < 0.9 * none["val/abs_rel"],
        "all: AbsRel below geometry's": scores["all"]["val/abs_rel"] < geometry["val/abs_rel"],
        "all: AUC@30 above geometry's": scores["all"]["val/auc@30"] > geometry["val/auc@30"],
    }
    for what, ok in checks.items():
        print(f"{'PASS' if ok else 'FAIL'}  {what}")


if __name__ == "__main__":
    main()
