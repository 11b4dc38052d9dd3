"""Learning check of the tracking task on held-out synthetic scenes, against "points do not move".

    OMP_NUM_THREADS=1 python benchmarks/tracking_learning.py [--steps 300] [--train-scenes 256] [--size 56]

Trains a TrackingTask (tiny VGGT backbone from random init, a small CoTracker2) on ``--train-scenes`` synthetic
scenes (seeds 0..), then scores TAP-Vid AJ / delta_avg / OA on ``--eval-scenes`` held-out scenes (seeds 100000..,
never trained on) with rigid and with deforming motion, beside the "points do not move" baseline (each query's
position copied to every frame) on the same scenes. Also prints the training loss at the start and at the end,
and, with ``--train-eval``, the metrics on the first training scenes (over- vs under-fitting).

``--visibility-threshold``: the task's (default 0.9, CoTracker2's; the recipe's 0.25). ``--thresholds 0.5 ...``:
the trained model also scored at other visibility thresholds. ``--tapvid-protocols``: the held-out scenes are
also written as one TAP-Vid file (RGB-Stacking's layout: a list of ``{video, points, occluded}``), read back by
:class:`TapVidDataset` and scored by the trained model with both evaluation protocols, ``joint`` (a video's
queries tracked together) and ``single_point`` (CoTracker2's: each query alone with its support grids).

``--fnet pixels`` swaps VGGT for a lossless pixel stand-in (diagnosis: is it the features or the tracker's
training that does not learn?); ``--backbone`` / ``--patch-size`` / ``--patch-embed`` vary the VGGT config and
``--objects`` / ``--background`` the synthetic scenes.
"""

from __future__ import annotations

import argparse
import contextlib
import tempfile
import time
from pathlib import Path
from functools import partial

import lightning as L
import torch

from vggt_ft.backbone import VGGTBackbone
from vggt_ft.backbone.config import VGGTConfig
from vggt_ft.data import SceneDataModule
from vggt_ft.optim import WarmupCosine
from vggt_ft.tasks.tracking import SyntheticTracks, TapVidDataset, TrackingTask, write_tapvid
from vggt_ft.tasks.tracking.metrics import static_baseline

QUIET = dict(logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
             accelerator="cpu", devices=1)
HELD_OUT_SEED = 100000


class LossLog(L.Callback):
    def __init__(self) -> None:
        self.losses: list[float] = []

    def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx) -> None:
        loss = outputs["loss"] if isinstance(outputs, dict) else outputs
        if loss is not None:
            self.losses.append(float(loss))


def add_backbone_args(p: argparse.ArgumentParser) -> None:
    """The VGGT config flags (also benchmarks/tracking_features.py's, whose ``--save`` this script loads)."""
    p.add_argument("--backbone", default="tiny", help="a backbone preset or config file")
    p.add_argument("--patch-size", type=int, default=0, help="override the backbone's patch size (0: keep it)")
    p.add_argument("--patch-embed", default="", help="override the backbone's patch embedding: dinov2 or conv")


def backbone_config(args) -> dict:
    """The VGGT config :func:`add_backbone_args`' flags ask for."""
    config = VGGTConfig.resolve(args.backbone).to_dict()
    if args.patch_embed:  # e.g. a plain patch conv in place of a 2-block DINOv2
        config["patch_embed"] = {**config["patch_embed"], "kind": args.patch_embed}
    if args.patch_size:  # img_size (the DINOv2 position grid's) must stay a multiple of the patch
        config.update(patch_size=args.patch_size,
                      img_size=args.patch_size * round(config["img_size"] / args.patch_size))
    return config


def build(args) -> TrackingTask:
    torch.manual_seed(args.seed)
    backbone = VGGTBackbone(backbone_config(args), heads=["track_features"], trainable=args.trainable,
                            verbose=False)
    tracker = dict(window_len=args.window_len, stride=4, model_resolution=(args.size, args.size),
                   num_virtual_tracks=args.virtual_tracks, hidden_size=args.hidden, num_heads=4,
                   space_depth=args.depth, time_depth=args.depth, latent_dim=args.latent_dim)
    vggt_size = (args.vggt_size, args.vggt_size) if args.vggt_size else None
    task = TrackingTask(backbone, tracker=tracker, vggt_size=vggt_size, feature_norm=args.feature_norm,
                        correspondence_weight=args.correspondence_weight, feature_warmup_steps=args.feature_warmup,
                        train_iters=args.train_iters,
                        eval_iters=args.eval_iters,
                        vis_weight=args.vis_weight, visibility_threshold=args.visibility_threshold,
                        optimizer=partial(torch.optim.AdamW, lr=args.lr, weight_decay=1e-5),
                        lr_scheduler=partial(WarmupCosine, warmup_steps=args.warmup, min_lr_ratio=args.min_lr_ratio,
                                             restarts=args.restarts),
                        grad_clip={"*": 10.0}, log_images_every_n_epochs=0)
    if args.init_features:  # features trained by benchmarks/tracking_features.py --save
        state = torch.load(args.init_features, map_location="cpu")
        backbone.load_state_dict(state["backbone"])
        task.features.proj.load_state_dict(state["proj"])
    if args.fnet == "pixels":
        # Diagnosis only: the tracker on features that carry every pixel, so a run that still does not learn
        # puts the bottleneck in the tracker's training, not in VGGT's features. VGGT stays built but unused.
        task.pixel_fnet = PixelFeatures(args.latent_dim, stride=4, normalize=args.pixel_norm)
        task.features = task.pixel_fnet
    return task


class PixelFeatures(torch.nn.Module):
    """A lossless stand-in for VGGT's features: each 4x4 pixel cell (space-to-depth) through two 1x1 convs;
    ``normalize``: each channel standardised over the frame, so correlations are O(1) as CoTracker2's are."""

    def __init__(self, latent_dim: int, stride: int = 4, normalize: bool = False) -> None:
        super().__init__()
        self.stride, self.normalize = stride, normalize
        self.net = torch.nn.Sequential(torch.nn.Conv2d(3 * stride * stride, 64, 1), torch.nn.GELU(),
                                       torch.nn.Conv2d(64, latent_dim, 1))

    def forward(self, video: torch.Tensor) -> torch.Tensor:
        B, T = video.shape[:2]
        y = self.net(torch.nn.functional.pixel_unshuffle(video.flatten(0, 1) - 0.5, self.stride))
        if self.normalize:
            y = (y - y.mean(dim=(-2, -1), keepdim=True)) / (y.std(dim=(-2, -1), keepdim=True) + 1e-5)
        return y.unflatten(0, (B, T))


def scenes(args, n: int, seed: int, motion: str) -> list[dict]:
    """``n`` scenes rendered once (rendering is the costly part of an item); a list serves as the dataset."""
    kwargs = dict(num_frames=args.frames, height=args.size, width=args.size, num_tracks=args.tracks,
                  num_objects=args.objects, background=args.background, texture_noise=args.texture_noise)
    dataset = SyntheticTracks(n, motion=motion, seed=seed, **kwargs)
    return [dataset[i] for i in range(n)]


@contextlib.contextmanager
def setting(obj, name: str, value):
    """``obj.name = value`` for the block (``None``: left as it is), restored after it even if it fails."""
    saved = getattr(obj, name)
    setattr(obj, name, saved if value is None else value)
    try:
        yield
    finally:
        setattr(obj, name, saved)


def evaluate(task: TrackingTask, data, batch_size: int) -> dict:
    """TAP-Vid AJ / delta_avg / OA of ``task`` on ``data`` (a dataset or a list of items)."""
    dm = SceneDataModule(train=data, test=data, frames=None, batch_size=batch_size)
    (result,) = L.Trainer(**QUIET).test(task, datamodule=dm, verbose=False)
    return {k: result[f"test/{k}"] for k in ("AJ", "delta_avg", "OA")}


def score(task: TrackingTask, data: list[dict], threshold: float | None = None) -> dict:
    """TAP-Vid metrics of ``task`` on ``data``; ``threshold``: the visibility threshold instead of the task's."""
    with setting(task, "visibility_threshold", threshold):
        return evaluate(task, data, batch_size=2)


def score_protocols(task: TrackingTask, path: Path) -> dict[str, dict]:
    """The TAP-Vid file at ``path`` scored with the ``joint`` and ``single_point`` protocols, each with its time."""
    data = TapVidDataset(path, "rgb_stacking", query_mode="first", resize=None, point_scale="pixel_centers")
    results = {}
    for protocol in ("joint", "single_point"):
        with setting(task, "eval_protocol", protocol):
            start = time.perf_counter()
            results[protocol] = evaluate(task, data, batch_size=1)
            results[protocol]["seconds"] = time.perf_counter() - start
    return results


def command_line(args: argparse.Namespace, scoring_only: tuple[str, ...]) -> str:
    """The flags that rerun this training: ``args`` but for the flags in ``scoring_only`` and those left unset."""
    flags = []
    for key, value in vars(args).items():
        if key in scoring_only or value is False or value in ("", []):
            continue
        values = [] if value is True else [str(v) for v in value] if isinstance(value, list) else [str(value)]
        flags.append(" ".join([f"--{key.replace('_', '-')}", *values]))
    return " ".join(flags)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--train-scenes", type=int, default=256)
    p.add_argument("--train-motion", default="rigid", help="rigid, deform, or mix (half each)")
    p.add_argument("--eval-scenes", type=int, default=16)
    p.add_argument("--size", type=int, default=56, help="frame side (multiple of 14) and model resolution")
    p.add_argument("--frames", type=int, default=8)
    p.add_argument("--tracks", type=int, default=32)
    p.add_argument("--batch-size", type=int, default=2)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--warmup", type=int, default=20)
    p.add_argument("--vggt-size", type=int, default=0, help="side VGGT runs at (0: the frame side)")
    add_backbone_args(p)
    p.add_argument("--objects", type=int, default=4, help="objects per synthetic scene")
    p.add_argument("--background", default="room", help="synthetic scenes' background: room or white")
    p.add_argument("--texture-noise", type=float, default=0.0, help="synthetic scenes' texture_noise (albedo std)")
    p.add_argument("--correspondence-weight", type=float, default=0.0,
                   help="TrackingTask's auxiliary loss on the features (0: CoTracker2's losses alone)")
    p.add_argument("--feature-warmup", type=int, default=0,
                   help="TrackingTask's feature_warmup_steps: the features trained alone first (part of --steps)")
    p.add_argument("--min-lr-ratio", type=float, default=0.05, help="WarmupCosine's final lr / peak lr")
    p.add_argument("--restarts", type=int, nargs="*", default=[], help="WarmupCosine's restarts (optimiser steps)")
    p.add_argument("--feature-norm", action="store_true", help="standardise VGGT's features (TrackingTask's)")
    p.add_argument("--fnet", default="vggt", help="vggt, or pixels: a lossless pixel stand-in (diagnosis only)")
    p.add_argument("--pixel-norm", action="store_true", help="--fnet pixels: standardise its channels per frame")
    p.add_argument("--trainable", default="full", help="the backbone's policy: full, frozen, ...")
    p.add_argument("--window-len", type=int, default=8)
    p.add_argument("--hidden", type=int, default=64)
    p.add_argument("--depth", type=int, default=1, help="space and time blocks")
    p.add_argument("--latent-dim", type=int, default=32)
    p.add_argument("--virtual-tracks", type=int, default=8)
    p.add_argument("--train-iters", type=int, default=4)
    p.add_argument("--eval-iters", type=int, default=6)
    p.add_argument("--vis-weight", type=float, default=1.0)
    p.add_argument("--visibility-threshold", type=float, default=0.9,
                   help="the task's, for AJ / OA and both protocols (0.9: CoTracker2's; recipes/tracking.yaml: 0.25)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--init-features", default="",
                   help="start from features trained by benchmarks/tracking_features.py --save (same backbone flags)")
    p.add_argument("--train-eval", action="store_true", help="also score the first --eval-scenes training scenes")
    p.add_argument("--thresholds", type=float, nargs="*", default=[],
                   help="also score the trained model on the held-out scenes at these visibility thresholds")
    p.add_argument("--tapvid-protocols", action="store_true",
                   help="also score the held-out scenes as a TAP-Vid file, joint and single_point protocols")
    args = p.parse_args()
    torch.set_num_threads(1)
    L.seed_everything(args.seed, verbose=False)

    start = time.perf_counter()
    if args.train_motion == "mix":
        half = args.train_scenes // 2
        a, b = scenes(args, half, 0, "rigid"), scenes(args, args.train_scenes - half, 50000, "deform")
        train = a + b
    else:
        train = scenes(args, args.train_scenes, 0, args.train_motion)
    held_out = {m: scenes(args, args.eval_scenes, HELD_OUT_SEED, m) for m in ("rigid", "deform")}
    print(f"rendered {len(train)} training and {2 * args.eval_scenes} held-out scenes in "
          f"{time.perf_counter() - start:.0f} s")

    task = build(args)
    results = {f"{m} held-out": {"static": static_baseline(d), "step 0": score(task, d)} for m, d in held_out.items()}
    log = LossLog()
    dm = SceneDataModule(train=train, frames=None, batch_size=args.batch_size)
    start = time.perf_counter()
    L.Trainer(max_steps=args.steps, limit_val_batches=0, num_sanity_val_steps=0, callbacks=[log],
              **QUIET).fit(task, datamodule=dm)
    train_s = time.perf_counter() - start
    for m, d in held_out.items():
        results[f"{m} held-out"]["trained"] = score(task, d)
    if args.train_eval:
        seen = train[: args.eval_scenes]
        results["training scenes"] = {"static": static_baseline(seen), "trained": score(task, seen)}
    by_threshold = {thr: {m: score(task, d, thr) for m, d in held_out.items()} for thr in args.thresholds}
    protocols = {}
    if args.tapvid_protocols:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "held_out_tapvid.pkl"
            write_tapvid([s for d in held_out.values() for s in d], path, kind="rgb_stacking",
                         point_scale="pixel_centers")
            protocols = score_protocols(task, path)

    k = max(1, len(log.losses) // 10)
    first, last = sum(log.losses[:k]) / k, sum(log.losses[-k:]) / k
    print(f"{args.steps} steps in {train_s:.0f} s ({train_s / max(1, args.steps):.2f} s/step); training loss "
          f"mean of the first / last {k} steps: {first:.3f} -> {last:.3f}")
    curve = [sum(log.losses[i:i + k]) / len(log.losses[i:i + k]) for i in range(0, len(log.losses), k)]
    print("training loss by tenths: " + " ".join(f"{v:.3f}" for v in curve))
    # A command line that reruns this training (what is only scored differently left out).
    print(command_line(args, scoring_only=("train_eval", "tapvid_protocols", "thresholds")))
    print(f"{'scenes':18}{'metric':11}{'static':>9}{'step 0':>9}{'trained':>9}{'trained-static':>16}"
          f"{'trained/static':>16}")
    for name, r in results.items():
        for key in ("AJ", "delta_avg", "OA"):
            s, t = r["static"][key], r["trained"][key]
            s0 = f"{r['step 0'][key]:9.3f}" if "step 0" in r else f"{'':9}"
            print(f"{name:18}{key:11}{s:9.3f}{s0}{t:9.3f}{t - s:+16.3f}{t / s if s else float('nan'):15.2f}x")
    if by_threshold:
        task_thr = task.visibility_threshold
        print(f"the trained model at other visibility thresholds (the task's: {task_thr})")
        print(f"{'threshold':>10}{'scenes':>18}{'AJ':>8}{'OA':>8}")
        for thr, r in by_threshold.items():
            for m, v in r.items():
                print(f"{thr:10.2f}{m + ' held-out':>18}{v['AJ']:8.3f}{v['OA']:8.3f}")
    if protocols:
        joint, single = protocols["joint"], protocols["single_point"]
        print(f"held-out scenes (rigid + deforming) as one TAP-Vid file, the trained model: "
              f"joint {joint['seconds']:.0f} s, single_point {single['seconds']:.0f} s")
        print(f"{'metric':11}{'joint':>9}{'single_point':>14}{'single-joint':>14}")
        for key in ("AJ", "delta_avg", "OA"):
            print(f"{key:11}{joint[key]:9.3f}{single[key]:14.3f}{single[key] - joint[key]:+14.3f}")


if __name__ == "__main__":
    main()
