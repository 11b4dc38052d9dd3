"""Learning check of the fisheye task on held-out synthetic scenes wider than 180 degrees.

    python benchmarks/fisheye_learning.py [--steps 1500] [--train-scenes 1024] [--threads 1]

The tiny model trained from scratch on 1024 synthetic fisheye scenes (fields of view 150-220 degrees, one lens per
scene), validated on 32 unseen scenes of 180-220 degrees, against (a) the same model at step 0 and (b) the best
constant prediction: the training set's mean ray per pixel and mean normalised range per pixel. Prints median ray
error (degrees, overall and past 90 degrees) and range AbsRel of each, the trained / baseline ratios, and the
trained model on as many training scenes (far better there than held out: it memorises scenes rather than
learning lenses; try more scenes). About 4 minutes per 600 steps on 2 idle CPU cores.
"""

from __future__ import annotations

import argparse
import time
from functools import partial

import lightning as L
import torch
from torch.utils.data import Subset, default_collate

from vggt_ft.backbone import VGGTBackbone
from vggt_ft.data import SceneConfig, SceneDataModule, SyntheticScenes
from vggt_ft.optim import WarmupCosine
from vggt_ft.tasks.fisheye import FisheyeTask, RangeMetrics, RayErrorMetrics, normalize_wide_scene

QUIET = dict(logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
             accelerator="cpu", devices=1)


def constant_prediction_errors(train, val) -> dict[str, float]:
    """Scores of the training set's mean ray field and mean range map, with the model's metrics."""
    ray_sum, range_sum, count = 0.0, 0.0, 0.0
    for i in range(len(train)):
        target, _ = normalize_wide_scene(default_collate([train[i]]))
        valid = target["valid"][0].float()
        ray_sum = ray_sum + (target["rays"][0] * valid[..., None]).sum(0)
        range_sum = range_sum + (target["ray_depth"][0] * valid).sum(0)
        count = count + valid.sum(0)
    mean_ray = ray_sum / count.clamp_min(1)[..., None]
    mean_range = range_sum / count.clamp_min(1)
    rays, ranges = RayErrorMetrics(), RangeMetrics()
    for i in range(len(val)):
        target, _ = normalize_wide_scene(default_collate([val[i]]))
        S = target["rays"].shape[1]
        pred = mean_ray.expand(1, S, *mean_ray.shape)
        rays.update(pred, torch.ones(pred.shape[:-1], dtype=torch.bool), target["rays"], target["valid"])
        ranges.update(mean_range.expand(1, S, *mean_range.shape), target["ray_depth"], target["valid"], target["rays"])
    out = {f"val/{k}": float(v) for k, v in {**rays.compute(), **ranges.compute()}.items()}
    return out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--train-scenes", type=int, default=1024)
    parser.add_argument("--size", type=int, default=56)
    parser.add_argument("--val-scenes", type=int, default=32)
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    L.seed_everything(0)
    cfg = dict(height=args.size, width=args.size, num_objects=3, num_tracks=0, camera="fisheye", num_frames=3,
               fov_deg=150.0, fov_deg_max=220.0)
    train = SyntheticScenes(args.train_scenes, SceneConfig(**cfg), seed=0)
    val = SyntheticScenes(args.val_scenes, SceneConfig(**{**cfg, "fov_deg": 180.0}), seed=100000)
    data = SceneDataModule(train=train, val=val, frames=None, batch_size=4)
    task = FisheyeTask(VGGTBackbone("tiny", heads=["camera", "depth", "point"], trainable="full", verbose=False),
                       optimizer=partial(torch.optim.AdamW, lr=args.lr, weight_decay=0.0),
                       lr_scheduler=partial(WarmupCosine, warmup_steps=20, min_lr_ratio=0.05),
                       log_images_every_n_epochs=0)
    before = L.Trainer(**QUIET).validate(task, datamodule=data, verbose=False)[0]
    start = time.perf_counter()
    L.Trainer(max_steps=args.steps, limit_val_batches=0, **QUIET).fit(task, datamodule=data)
    seconds = time.perf_counter() - start
    after = L.Trainer(**QUIET).validate(task, datamodule=data, verbose=False)[0]
    # The same model on training scenes: tells overfitting (train far better than held-out) from underfitting.
    seen = Subset(train, range(min(len(train), args.val_scenes)))
    on_train = L.Trainer(**QUIET).validate(task, datamodule=SceneDataModule(train=train, val=seen, frames=None,
                                                                            batch_size=4), verbose=False)[0]
    constant = constant_prediction_errors(train, val)
    print(f"{args.steps} steps in {seconds:.0f} s, {args.train_scenes} training scenes, {len(val)} held-out scenes")
    print(f"{'metric':32} {'step 0':>8} {'constant':>9} {'trained':>8} {'vs step 0':>10} {'vs constant':>12} "
          f"{'on train':>9}")
    for key in ("val/ray_error_median", "val/ray_error_median/90-180", "val/ray_error_mean", "val/abs_rel",
                "val/abs_rel/90-180", "val/auc@30"):
        b, c, a = before.get(key, float("nan")), constant.get(key, float("nan")), after[key]
        print(f"{key:32} {b:8.3f} {c:9.3f} {a:8.3f} {a / b:9.2f}x {a / c if c == c else float('nan'):11.2f}x "
              f"{on_train[key]:9.3f}")


if __name__ == "__main__":
    main()
