"""Learning check of the dynamic task on held-out synthetic deforming scenes.

    python benchmarks/dynamic_learning.py [--steps 300]

Three tiny models from the same random init, the same steps and the same optimiser, all validated on unseen
deforming scenes: (a) step 0; (b) a static baseline, trained on static scenes only (VGGT's assumption of one
rigid world); (c) the dynamic task trained on deforming scenes mixed with static ones (``--static-share``, 0.5
as the recipe). Prints the dynamic- and static-region point errors, ATE and video depth AbsRel, and the ratios of (c) to (b).
"""

from __future__ import annotations

import argparse
import time
from functools import partial

import lightning as L
import torch

from vggt_ft.backbone import VGGTBackbone
from vggt_ft.data import SceneConfig, SceneDataModule, SceneMixture, SyntheticScenes
from vggt_ft.optim import WarmupCosine
from vggt_ft.tasks.dynamic import DynamicLoss, DynamicTask

QUIET = dict(logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
             accelerator="cpu", devices=1)
KEYS = ("val/point_error_dynamic", "val/point_error_static", "val/ate", "val/rpe_rot", "val/video_abs_rel",
        "val/mask_iou")


def build(dynamic_weight: float, seed: int = 0) -> DynamicTask:
    torch.manual_seed(seed)
    return DynamicTask(VGGTBackbone("tiny", heads=["camera", "depth", "point"], trainable="full", verbose=False),
                       loss=DynamicLoss(dynamic_weight=dynamic_weight),
                       optimizer=partial(torch.optim.AdamW, lr=2e-3, weight_decay=0.0),
                       lr_scheduler=partial(WarmupCosine, warmup_steps=20, min_lr_ratio=0.05),
                       log_images_every_n_epochs=0)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--train-scenes", type=int, default=64)
    parser.add_argument("--dynamic-weight", type=float, default=3.0, help="DynamicLoss.dynamic_weight (1: no reweighting)")
    parser.add_argument("--static-share", type=float, default=0.5,
                        help="share of static scenes in the dynamic task's training set (as the recipe mixes them)")
    args = parser.parse_args()
    cfg = dict(num_frames=4, height=56, width=56, num_objects=3, num_tracks=0)
    val = SyntheticScenes(8, SceneConfig(**cfg, motion="deform"), seed=100000)
    results = {}
    for name, motion in (("static baseline", "static"), ("dynamic task", "deform")):
        L.seed_everything(0)
        train = SyntheticScenes(args.train_scenes, SceneConfig(**cfg, motion=motion), seed=0)
        static = round(args.train_scenes * args.static_share)
        if motion != "static" and static:
            train = SceneMixture([SyntheticScenes(args.train_scenes - static, SceneConfig(**cfg, motion=motion), seed=0),
                                  SyntheticScenes(static, SceneConfig(**cfg, motion="static"), seed=50000)])
        data = SceneDataModule(train=train, val=val, frames=None, batch_size=4)
        task = build(args.dynamic_weight)
        if "step 0" not in results:
            results["step 0"] = L.Trainer(**QUIET).validate(task, datamodule=data, verbose=False)[0]
        start = time.perf_counter()
        L.Trainer(max_steps=args.steps, limit_val_batches=0, **QUIET).fit(task, datamodule=data)
        print(f"{name}: {args.steps} steps in {time.perf_counter() - start:.0f} s")
        results[name] = L.Trainer(**QUIET).validate(task, datamodule=data, verbose=False)[0]
    names = list(results)
    print(f"dynamic_weight {args.dynamic_weight}, static share {args.static_share}")
    print(f"{'metric':26}" + "".join(f"{n:>20}" for n in names) + f"{'dynamic / static':>18}")
    for key in KEYS:
        row = [results[n].get(key, float("nan")) for n in names]
        ours, baseline = results["dynamic task"].get(key, float("nan")), results["static baseline"].get(key, float("nan"))
        ratio = ours / baseline if baseline else float("nan")
        print(f"{key:26}" + "".join(f"{v:20.4f}" for v in row) + f"{ratio:17.2f}x")


if __name__ == "__main__":
    main()
