"""Does the priors recipe use its priors? One checkpoint of ``vggt-ft fit priors`` validated with each prior given
and with none, against the geometry recipe (the same model, data and steps, no adapters), on the recipe's
held-out scenes.

    python benchmarks/priors_learning.py --steps 300

Stated before the run (printed PASS / FAIL per row, on the same checkpoint, "none" = ``eval_priors: []``):

- intrinsics given: pose AUC@30 above none's;
- poses given: pose AUC@30 above none's by at least 0.05;
- depth given (1 % of the pixels): depth AbsRel below 0.9x none's;
- all given: AbsRel below and AUC@30 above the geometry recipe's;
- metric scale (the outputs moved to the priors' unit as ``vggt-ft infer`` moves them, scenes given in metres x 2.5):
  with depth given, the median of output / true depth over every valid pixel within 5 % of 1; with poses alone
  (the scale from the parallax of the given poses between the predicted depth maps), within 10 %.

Scores are the last validation of each run (8 scenes of 4 frames, 112 px), through ``vggt-ft validate``; the scale
errors are the median over the same scenes, in this process.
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


def last_scores(folder: Path, keys: tuple[str, ...] = ("val/abs_rel", "val/auc@30")) -> dict[str, float]:
    """The last logged value of each of ``keys`` in a run folder's CSV log; an error naming the ones never logged."""
    rows = list(csv.DictReader(next(folder.glob("csv/version_*/metrics.csv")).open()))
    out: dict[str, float] = {}
    for row in rows:
        for key in keys:
            if row.get(key):
                out[key] = float(row[key])
    missing = [k for k in keys if k not in out]
    if missing:
        raise SystemExit(f"{folder}: no {missing} in the metrics (keys: {sorted(rows[-1])})")
    return out


# The recipe's validation scenes (recipes/priors.yaml: data.val: 8 scenes, seed 100000).
NUM_SCALE_SCENES = 8
SCALE_SCENES = dict(num_frames=4, height=112, width=112, num_objects=4, motion="static", num_tracks=0)


def scale_errors(checkpoint: Path, metres: float = 2.5) -> dict[str, float]:
    """The median over the recipe's validation scenes of ``|median(output depth / true depth) - 1|`` after
    :func:`~vggt_ft.tasks.priors.inference.fit_similarity`, per set of priors that fixes a scale."""
    import torch

    from vggt_ft.cameras import pose_encoding_to_extri_intri
    from vggt_ft.data import SyntheticScenes
    from vggt_ft.data.synthetic import SceneConfig
    from vggt_ft.export import load_task
    from vggt_ft.tasks.priors.inference import apply_similarity, fit_similarity

    task = load_task(checkpoint).eval()
    scenes = SyntheticScenes(NUM_SCALE_SCENES, SceneConfig(**SCALE_SCENES), seed=100000)
    errors: dict[str, list[float]] = {"depth": [], "pose": []}
    for i in range(len(scenes)):
        batch = {k: v[None] for k, v in scenes[i].items() if isinstance(v, torch.Tensor)}
        batch["depth"] = batch["depth"] * metres
        batch["extrinsics"] = torch.cat([batch["extrinsics"][..., :3], batch["extrinsics"][..., 3:] * metres], -1)
        valid = batch["valid"][0].bool() & (batch["depth"][0] > 0)
        for name, given in (("depth", ("intrinsics", "pose", "depth")), ("pose", ("intrinsics", "pose"))):
            priors = task.batch_priors(batch, given, drop=False)
            with torch.no_grad():
                out = task(batch["images"], None, priors)
            extrinsics, intrinsics = pose_encoding_to_extri_intri(out["pose_enc"], batch["images"].shape[-2:])
            similarity = fit_similarity(extrinsics[0], intrinsics[0], out["depth"][0, ..., 0], priors)
            if similarity.unit != ("metre" if name == "depth" else "poses"):
                # No scale from the poses: their parallax leaves it unseen (parallax_scale). Counted as a failure
                # of that scene.
                errors[name].append(float("inf"))
                continue
            _, depth, _ = apply_similarity(similarity, extrinsics[0].double(), out["depth"][0, ..., 0].double(),
                                           torch.zeros(1, 3, dtype=torch.float64))
            ratio = depth[valid] / batch["depth"][0][valid].double()
            errors[name].append(abs(float(ratio.median()) - 1.0))
    return {name: float(torch.tensor(e).median()) for name, e in errors.items()} | {
        f"{name} scenes without a scale": sum(v == float("inf") for v in e) for name, e in errors.items()}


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
        scale = scale_errors(ckpt)
    print(" ".join(["priors flags:", *args.priors_flags]) if args.priors_flags else "priors as shipped")
    print(f"{args.steps} steps: priors fit {seconds['priors']:.0f} s, geometry fit {seconds['geometry']:.0f} s")
    print("| given | AbsRel | AUC@30 |")
    print("| --- | --- | --- |")
    for name, s in scores.items():
        print(f"| {name} | {s['val/abs_rel']:.4f} | {s['val/auc@30']:.4f} |")
    print(f"median scale error over {NUM_SCALE_SCENES} scenes: depth given {scale['depth']:.4f}, poses alone "
          f"{scale['pose']:.4f} (scenes whose poses gave no scale, counted as failures: "
          f"{scale['pose scenes without a scale']})")
    none, geometry = scores["none"], scores["geometry"]
    checks = {
        "intrinsics: AUC@30 above none's": scores["intrinsics"]["val/auc@30"] > none["val/auc@30"],
        "pose: AUC@30 above none's by >= 0.05": scores["pose"]["val/auc@30"] >= none["val/auc@30"] + 0.05,
        "depth: AbsRel below 0.9x none's": scores["depth"]["val/abs_rel"] < 0.9 * none["val/abs_rel"],
        "all: AbsRel below geometry's": scores["all"]["val/abs_rel"] < geometry["val/abs_rel"],
        "all: AUC@30 above geometry's": scores["all"]["val/auc@30"] > geometry["val/auc@30"],
        "metric, depth given: scale error below 5 %": scale["depth"] < 0.05,
        "metric, poses alone: scale error below 10 %": scale["pose"] < 0.10,
    }
    for what, ok in checks.items():
        print(f"{'PASS' if ok else 'FAIL'}  {what}")


if __name__ == "__main__":
    main()
