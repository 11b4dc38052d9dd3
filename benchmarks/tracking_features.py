"""How much do VGGT's tracking features say about the image? A probe of an untrained (or briefly trained) backbone.

    OMP_NUM_THREADS=1 python benchmarks/tracking_features.py [--steps 900] [--patch-size 7] [--patch-embed conv]

Diagnosis for issue 13 (the tracking recipe from random init does not beat "points do not move"). On synthetic
scenes it prints, for :class:`~vggt_ft.tasks.tracking.VGGTTrackingFeatures` (the features CoTracker2 correlates,
``[T, C, H/4, W/4]``, standardised per frame as ``feature_norm`` does):

1. **Position vs content.** The share of the features' spatial variance (per frame and channel, the mean over the
   frame removed) that is the same in every scene at the same pixel: a function of position alone, which no
   correlation can use to follow a point. Also that position part's energy on the border (an eighth of each side)
   against the interior.
2. **Matching.** TAP-Vid delta_avg (``first`` mode, every point called visible) of nearest-neighbour matching: each
   query's feature (bilinear at the query) against every cell of every later frame, the best cell's centre as the
   prediction; beside "points do not move" on the same held-out scenes (seeds 100000.., rigid and deforming).
3. With ``--steps``: the same after training the backbone's features directly for correspondence (cross-entropy
   of the cosine similarities over each frame's cells, temperature ``--tau``, the cell holding the exact track as
   the target) on ``--train-scenes`` scenes: how fast a loss on the features themselves teaches them.
   ``--save FILE`` writes the trained features' state dict (backbone and 1x1 adapter) for
   ``benchmarks/tracking_learning.py --init-features FILE``: the tracker trained on such features.
"""

from __future__ import annotations

import argparse
import time

import torch
import torch.nn.functional as F

from tracking_learning import add_backbone_args, backbone_config  # benchmarks/ is this script's sys.path[0]
from vggt_ft.backbone import VGGTBackbone
from vggt_ft.tasks.tracking import SyntheticTracks
from vggt_ft.tasks.tracking.features import VGGTTrackingFeatures
from vggt_ft.tasks.tracking.metrics import TapVidMetrics

STRIDE = 4


def build(args) -> VGGTTrackingFeatures:
    torch.manual_seed(args.seed)
    backbone = VGGTBackbone(backbone_config(args), heads=["track_features"], trainable="full", verbose=False)
    return VGGTTrackingFeatures(backbone, latent_dim=args.latent_dim, stride=STRIDE, normalize=True)


def scenes(n: int, motion: str, seed: int, args) -> list[dict]:
    data = SyntheticTracks(n, num_frames=args.frames, height=args.size, width=args.size, num_tracks=args.tracks,
                           motion=motion, texture_noise=args.texture_noise, seed=seed)
    return [data[i] for i in range(n)]


def unit_features(features: VGGTTrackingFeatures, video: torch.Tensor) -> torch.Tensor:
    """``video [T, 3, H, W]`` -> ``[T, C, H/4, W/4]``, unit vectors per cell."""
    return F.normalize(features(video[None])[0], dim=1)


def query_features(fmaps: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
    """Bilinear features at ``queries [N, 3]`` (t, x, y pixels) -> ``[N, C]``.

    Cell ``i`` averages pixels ``4i .. 4i+3``: its centre is pixel ``4i + 1.5`` (pixel centres at integers).
    """
    h, w = fmaps.shape[-2:]
    u = (queries[:, 1] - (STRIDE - 1) / 2) / STRIDE  # cell coordinates, centres at integers
    v = (queries[:, 2] - (STRIDE - 1) / 2) / STRIDE
    grid = torch.stack([(u + 0.5) / w * 2 - 1, (v + 0.5) / h * 2 - 1], dim=-1)
    sampled = F.grid_sample(fmaps[queries[:, 0].long()], grid[:, None, None], align_corners=False,
                            padding_mode="border")
    return F.normalize(sampled[:, :, 0, 0], dim=1)


def similarities(fmaps: torch.Tensor, fq: torch.Tensor) -> torch.Tensor:
    """Cosine similarity of each query with every cell of every frame: ``[T, N, h * w]``."""
    return torch.einsum("nc,tchw->tnhw", fq, fmaps).flatten(2)


def position_share(features: VGGTTrackingFeatures, samples: list[dict]) -> tuple[float, float]:
    """(share of spatial variance common to all scenes, its border / interior energy ratio)."""
    with torch.no_grad():
        x = torch.stack([features.vggt.forward_features(s["video"][None], layers=(), dense=True)["dense"][0]
                         for s in samples])  # [N, T, C, h, w]: the DPT's own output, before the adapter
    x = x - x.mean((-2, -1), keepdim=True)
    position = x.mean(0)
    # The mean of N scenes keeps 1/N of the content variance: remove that expected share.
    n = len(samples)
    total, common = float(x.var()), float(position.var())
    share = (common - total / n) / (total * (1 - 1 / n))
    energy = position.pow(2).mean((0, 1))
    b = max(1, energy.shape[0] // 8)
    border_mask = torch.ones_like(energy, dtype=torch.bool)
    border_mask[b:-b, b:-b] = False
    return share, float(energy[border_mask].mean() / energy[~border_mask].mean())


def matching(features: VGGTTrackingFeatures, samples: list[dict]) -> tuple[float, float]:
    """(nearest-neighbour delta_avg, "points do not move" delta_avg) on ``samples``."""
    ours, static = TapVidMetrics("first"), TapVidMetrics("first")
    features.eval()
    with torch.no_grad():
        for s in samples:
            fmaps = unit_features(features, s["video"])
            T, _, h, w = fmaps.shape
            best = similarities(fmaps, query_features(fmaps, s["queries"])).argmax(-1)  # [T, N]
            pred = torch.stack([(best % w) * STRIDE + (STRIDE - 1) / 2, (best // w) * STRIDE + (STRIDE - 1) / 2], -1)
            keep = s["valid"].any(0)
            q, gt, vis = s["queries"][keep][None], s["tracks"][:, keep][None], (s["visibility"] & s["valid"])[:, keep]
            ones = torch.ones(1, T, int(keep.sum()))
            size = tuple(s["video"].shape[-2:])
            ours.update(q, gt, vis[None], pred[:, keep].float()[None], ones, image_size=size)
            static.update(q, gt, vis[None], q[:, None, :, 1:].expand(1, T, -1, -1), ones, image_size=size)
    features.train()
    return float(ours.compute()["delta_avg"]), float(static.compute()["delta_avg"])


def train_correspondence(features: VGGTTrackingFeatures, train: list[dict], args) -> list[float]:
    opt = torch.optim.AdamW(features.parameters(), lr=args.lr, weight_decay=1e-5)
    gen = torch.Generator().manual_seed(args.seed)
    losses = []
    for _ in range(args.steps):
        s = train[int(torch.randint(len(train), (1,), generator=gen))]
        fmaps = unit_features(features, s["video"])
        h, w = fmaps.shape[-2:]
        logits = similarities(fmaps, query_features(fmaps, s["queries"])) / args.tau
        cell = ((s["tracks"] - (STRIDE - 1) / 2) / STRIDE).round().long()
        target = cell[..., 1].clamp(0, h - 1) * w + cell[..., 0].clamp(0, w - 1)
        mask = s["visibility"] & s["valid"]
        loss = F.cross_entropy(logits[mask], target[mask])
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(features.parameters(), 10.0)
        opt.step()
        losses.append(loss.item())
    return losses


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_backbone_args(p)
    p.add_argument("--size", type=int, default=112)
    p.add_argument("--frames", type=int, default=8)
    p.add_argument("--tracks", type=int, default=64)
    p.add_argument("--texture-noise", type=float, default=0.2)
    p.add_argument("--latent-dim", type=int, default=32)
    p.add_argument("--variance-scenes", type=int, default=6)
    p.add_argument("--eval-scenes", type=int, default=16)
    p.add_argument("--train-scenes", type=int, default=64)
    p.add_argument("--steps", type=int, default=0, help="correspondence training steps (0: untrained only)")
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--tau", type=float, default=0.05)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--save", default="", help="write the trained features' state dict here (torch.save)")
    args = p.parse_args()

    features = build(args)
    held_out = {m: scenes(args.eval_scenes, m, 100000, args) for m in ("rigid", "deform")}
    share, border = position_share(features, held_out["rigid"][:args.variance_scenes])
    print(f"untrained: {100 * share:.0f} % of the features' spatial variance is the same in every scene "
          f"(position, not image); its energy on the border is {border:.1f}x the interior's")

    def report(when: str) -> None:
        for motion, samples in held_out.items():
            nn_delta, static_delta = matching(features, samples)
            print(f"{when:>10} {motion:>6} held-out: nearest-neighbour delta_avg {nn_delta:.3f}, "
                  f"points do not move {static_delta:.3f} ({nn_delta - static_delta:+.3f})")

    report("untrained")
    if args.steps:
        half = args.train_scenes // 2
        train = scenes(half, "rigid", 0, args) + scenes(args.train_scenes - half, "deform", 50000, args)
        start = time.perf_counter()
        losses = train_correspondence(features, train, args)
        tenth = max(1, len(losses) // 10)
        print(f"{args.steps} correspondence steps in {time.perf_counter() - start:.0f} s; loss by tenths: "
              + " ".join(f"{sum(losses[i:i + tenth]) / len(losses[i:i + tenth]):.2f}"
                         for i in range(0, len(losses), tenth)))
        report(f"{args.steps} steps")
    if args.save:
        torch.save({"backbone": features.vggt.state_dict(), "proj": features.proj.state_dict(),
                    "args": vars(args)}, args.save)
        print(f"wrote {args.save}")


if __name__ == "__main__":
    main()
