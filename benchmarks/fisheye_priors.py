"""Known fisheye lenses as priors: the fisheye recipe trained with its scenes' Kannala-Brandt intrinsics fed in
(``--model.init_args.priors=[intrinsics]``, each withheld per frame with probability 0.5), validated with the lens
given and without, against the fisheye recipe as shipped (the same model, data and steps, no adapters).

    python benchmarks/fisheye_priors.py --steps 300

Stated before the run (PASS / FAIL per row; "none" = the same checkpoint with ``eval_priors: []``):

- lens given: median ray error below 0.5x none's (the rays are given: the model has only to keep them);
- lens given: pose AUC@30 above none's;
- lens given: range AbsRel at most 1.05x none's.

Scores are the last validation of each run (the recipe's held-out scenes), through ``vggt-ft validate``.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from priors_learning import CSV, last_scores, run

KEYS = ("val/ray_error_median", "val/auc@30", "val/abs_rel")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=300)
    args = parser.parse_args()
    steps = [f"--trainer.max_steps={args.steps}", f"--trainer.val_check_interval={args.steps}"]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        seconds = {
            "with lens": run(["fit", "fisheye", *steps, f"--trainer.default_root_dir={tmp / 'priors'}", CSV,
                              "--model.init_args.priors=[intrinsics]"]),
            "shipped": run(["fit", "fisheye", *steps, f"--trainer.default_root_dir={tmp / 'plain'}", CSV]),
        }
        scores = {"fisheye recipe": last_scores(tmp / "plain", KEYS)}
        ckpt = tmp / "priors" / "checkpoints" / "last.ckpt"
        for name, given in (("none", "[]"), ("lens given", "[intrinsics]")):
            folder = tmp / f"validate-{name.replace(' ', '-')}"
            run(["validate", "fisheye", f"--ckpt_path={ckpt}", f"--model.init_args.eval_priors={given}",
                 f"--trainer.default_root_dir={folder}", CSV])
            scores[name] = last_scores(folder, KEYS)
    print(f"{args.steps} steps: fit with lens priors {seconds['with lens']:.0f} s, shipped {seconds['shipped']:.0f} s")
    print("| given | median ray error (deg) | AUC@30 | range AbsRel |")
    print("| --- | --- | --- | --- |")
    for name, s in scores.items():
        print(f"| {name} | {s[KEYS[0]]:.3f} | {s[KEYS[1]]:.4f} | {s[KEYS[2]]:.4f} |")
    none, lens = scores["none"], scores["lens given"]
    checks = {
        "lens given: median ray error below 0.5x none's": lens[KEYS[0]] < 0.5 * none[KEYS[0]],
        "lens given: AUC@30 above none's": lens[KEYS[1]] > none[KEYS[1]],
        "lens given: range AbsRel at most 1.05x none's": lens[KEYS[2]] <= 1.05 * none[KEYS[2]],
    }
    for what, ok in checks.items():
        print(f"{'PASS' if ok else 'FAIL'}  {what}")


if __name__ == "__main__":
    main()
