"""A fitted tracking checkpoint on videos of more than its own generator, against "points do not move" (issue 30).

Four sets, each written as a TAP-Vid DAVIS file and scored through ``vggt-ft test tracking`` as a user scores
TAP-Vid (``--data.init_args.test`` a :class:`TapVidDataset` on that file):

- ``recipe``: the recipe's own generator, held out (:class:`SyntheticTracks`, seeds 100000.., rigid and
  deforming, 8 frames);
- ``sprites``: :class:`SpriteTracks`, an independent generator (2D sprites over a panning textured background,
  24 frames);
- ``identical``: SpriteTracks videos whose frames are all the same (every track must stay at its query);
- ``shift``: SpriteTracks videos translated by (1.5, 0.5) pixels a frame (every track moves by that);
- ``photos`` (with ``--photos DIR``): :class:`PhotoWarpTracks`, a third generator: real photos under a moving
  virtual camera (pan, zoom, roll, tilt) with a sliding occluder cut from another photo, 24 frames.

Then, in this process, the same checkpoint's per-point errors (pixels, on frames after each query where the point
is visible), split by what might explain them: static vs moving points (ground truth more than 1 px from the
query), near vs far from the query frame (1-2 frames vs 5 and more), background vs sprite and textured vs
flat surfaces (SpriteTracks knows each point's), beside the error "points do not move" makes on the same points;
on identical frames also how the drift changes with the number of tracker updates per window.

    vggt-ft fit tracking                                            # the recipe as shipped (or any fit)
    python benchmarks/tracking_generalisation.py runs/tracking/checkpoints/last.ckpt --photos ../shared/images
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
import yaml

from vggt_ft.cli import resolve_recipe
from vggt_ft.tasks.tracking import PhotoWarpTracks, SpriteTracks, SyntheticTracks, write_tapvid
from vggt_ft.tasks.tracking.metrics import static_baseline


def sets(scenes: int, photos: Path | None = None) -> dict[str, list[dict]]:
    recipe = SyntheticTracks(scenes, num_frames=8, height=112, width=112, num_tracks=64, motion=["rigid", "deform"],
                             texture_noise=0.2, seed=100000)
    return {
        "recipe": [recipe[i] for i in range(len(recipe))],
        "sprites": [SpriteTracks(scenes, num_frames=24, point_labels=True, seed=500000)[i] for i in range(scenes)],
        "identical": [SpriteTracks(scenes // 2, num_frames=24, motion="identical", point_labels=True, seed=600000)[i]
                      for i in range(scenes // 2)],
        "shift": [SpriteTracks(scenes // 2, num_frames=24, motion="shift", shift=(1.5, 0.5), point_labels=True,
                               seed=700000)[i]
                  for i in range(scenes // 2)],
    } | ({"photos": list(PhotoWarpTracks(scenes, photos, num_frames=24, seed=800000))} if photos else {})


def cli_test(ckpt: Path, tapvid: Path, run: Path, eval_iters: int | None = None) -> dict[str, float]:
    """``vggt-ft test tracking --ckpt_path CKPT`` on the TAP-Vid file ``tapvid``: its test/AJ, delta_avg, OA."""
    extra = [] if eval_iters is None else [f"--model.init_args.eval_iters={eval_iters}"]
    command = [sys.executable, "-m", "vggt_ft.cli", "test", "tracking", f"--ckpt_path={ckpt}", *extra,
               # One flag for the whole dataset: jsonargparse rejects `...init_args.resize=null` after a class_path
               "--data.init_args.test={class_path: vggt_ft.tasks.tracking.TapVidDataset, init_args: "
               f"{{path: '{tapvid}', resize: null}}}}",
               "--data.init_args.batch_size=1", f"--trainer.default_root_dir={run}",
               "--trainer.logger=[{class_path: vggt_ft.loggers.CSVLogger}]", "--trainer.enable_progress_bar=false"]
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(command)} failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}")
    rows = list(csv.DictReader(next(run.glob("csv/version_*/metrics.csv")).open()))
    return {k: float(next(r[f"test/{k}"] for r in rows if r.get(f"test/{k}"))) for k in ("AJ", "delta_avg", "OA")}


@torch.no_grad()
def point_errors(task, samples: list[dict]) -> dict[str, np.ndarray]:
    """Per (point, frame) after the query where the point is visible: the model's and "do not move"'s errors (px),
    and the categories of the module docstring."""
    columns: dict[str, list[np.ndarray]] = {k: [] for k in ("ours", "static", "moving", "dt", "background",
                                                            "textured")}
    for s in samples:
        keep = s["valid"].any(0)
        queries = s["queries"][keep]
        tracks, _ = task(s["video"][None], queries[None])
        gt, vis = s["tracks"][:, keep], (s["visibility"] & s["valid"])[:, keep]
        T = gt.shape[0]
        t = torch.arange(T)[:, None].expand_as(vis)
        after = vis & (t > queries[None, :, 0].long())
        ours = (tracks[0] - gt).norm(dim=-1)
        static = (queries[None, :, 1:] - gt).norm(dim=-1)
        n = int(keep.sum())
        on_background = s.get("on_background", torch.zeros(len(keep), dtype=torch.bool))[keep]
        textured = s.get("textured", torch.ones(len(keep), dtype=torch.bool))[keep]
        columns["ours"].append(ours[after].numpy())
        columns["static"].append(static[after].numpy())
        columns["moving"].append((static > 1.0)[after].numpy())
        columns["dt"].append((t - queries[None, :, 0].long())[after].numpy())
        columns["background"].append(on_background[None].expand(T, n)[after].numpy())
        columns["textured"].append(textured[None].expand(T, n)[after].numpy())
    return {k: np.concatenate(v) for k, v in columns.items()}


def describe(errors: dict[str, np.ndarray], sprites: bool) -> list[str]:
    groups = {"all": np.ones_like(errors["moving"]), "static points": ~errors["moving"],
              "moving points": errors["moving"], "1-2 frames after query": errors["dt"] <= 2,
              "5+ frames after query": errors["dt"] >= 5}
    if sprites:
        groups.update({"background": errors["background"], "sprites": ~errors["background"],
                       "textured surface": errors["textured"], "flat surface": ~errors["textured"]})
    lines = []
    for name, mask in groups.items():
        mask = mask.astype(bool)
        if not mask.any():
            continue
        ours, static = errors["ours"][mask], errors["static"][mask]
        lines.append(f"    {name:24s} n={mask.sum():6d}  median error ours {np.median(ours):6.2f} px  "
                     f"do-not-move {np.median(static):6.2f} px   within 2 px: ours {np.mean(ours < 2):.2f}  "
                     f"do-not-move {np.mean(static < 2):.2f}")
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", type=Path, help="a `vggt-ft fit tracking` checkpoint")
    parser.add_argument("--scenes", type=int, default=16, help="videos of recipe and sprites (half for the others)")
    parser.add_argument("--photos", type=Path, default=None,
                        help="a folder of photos: also score PhotoWarpTracks videos of them (e.g. ../shared/images)")
    parser.add_argument("--sets", nargs="+", default=None, help="score only these sets (default: all)")
    parser.add_argument("--eval-iters", type=int, default=None,
                        help="tracker updates per window in evaluation (default: the recipe's eval_iters), as "
                             "`vggt-ft test ... --model.init_args.eval_iters=N`")
    args = parser.parse_args()
    from vggt_ft.export import load_task

    data = sets(args.scenes, args.photos)
    unknown = set(args.sets or ()) - set(data)
    if unknown:
        parser.error(f"--sets: no set {sorted(unknown)}; the sets are {sorted(data)} (photos needs --photos)")
    data = {k: v for k, v in data.items() if args.sets is None or k in args.sets}
    task = load_task(args.checkpoint).eval()
    # `vggt-ft test` evaluates as the recipe says (TrackingTask.evaluation_hparams), not as the checkpoint was fitted:
    # the per-point errors below use the same number of tracker updates.
    recipe = yaml.safe_load(resolve_recipe("tracking").read_text())["model"]["init_args"]
    evaluation_iters = int(recipe["eval_iters"]) if args.eval_iters is None else args.eval_iters
    task.eval_iters = evaluation_iters
    print(f"{args.checkpoint}: the recipe's evaluation (visibility threshold {recipe['visibility_threshold']}, "
          f"{task.eval_iters} tracker updates per window)")
    with tempfile.TemporaryDirectory() as tmp:
        for name, samples in data.items():
            path = write_tapvid(samples, Path(tmp) / f"{name}.pkl")
            ours = cli_test(args.checkpoint.resolve(), path, Path(tmp) / f"run-{name}", args.eval_iters)
            static = static_baseline(samples)
            print(f"\n{name}: {len(samples)} videos of {samples[0]['video'].shape[0]} frames, through vggt-ft test")
            for k in ("delta_avg", "AJ", "OA"):
                print(f"  {k:9s} ours {ours[k]:.3f}   points do not move {static[k]:.3f}   ours - static "
                      f"{ours[k] - static[k]:+.3f}")
            errors = point_errors(task, samples)
            print("  per point (frames after the query where visible):")
            print("\n".join(describe(errors, "on_background" in samples[0])))
            if name == "identical":
                print(f"  identical frames: tracks move {np.median(errors['ours']):.2f} px (median), "
                      f"{np.percentile(errors['ours'], 95):.2f} px (95th percentile) from their queries")
                # A tracker's update at the right place should be ~0: does the drift settle or grow with updates?
                by_updates = []
                for iters in (1, 2, 4, 8):
                    task.eval_iters = iters
                    by_updates.append(f"{iters}: {np.median(point_errors(task, samples)['ours']):.2f}")
                task.eval_iters = evaluation_iters
                print(f"  identical frames, median drift (px) by tracker updates per window: {', '.join(by_updates)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
