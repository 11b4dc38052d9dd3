"""Write track samples as a TAP-Vid file (what :class:`~vggt_ft.tasks.tracking.TapVidDataset` reads), so videos of
any generator are scored through ``vggt-ft test`` exactly as TAP-Vid is."""

from __future__ import annotations

import os
import pickle
from collections.abc import Iterable, Mapping
from pathlib import Path

import torch

from vggt_ft.io import atomic_write

__all__ = ["write_tapvid"]


def write_tapvid(samples: Iterable[Mapping], path: str | os.PathLike, kind: str = "davis",
                 point_scale: str = "cotracker") -> Path:
    """Track samples (``video [T, 3, H, W]`` in [0, 1], ``tracks [T, N, 2]`` pixels, ``visibility`` / ``valid
    [T, N]``, ``name``) as one TAP-Vid pickle, written atomically: ``kind="davis"`` a dict name -> video (names must
    differ), ``"rgb_stacking"`` a list. Each video: ``video`` uint8 ``[T, H, W, 3]``, ``points [N, T, 2]`` in
    [0, 1] such that ``TapVidDataset(point_scale=point_scale)`` reads back the same pixels, ``occluded [N, T]``.
    Tracks not valid in every frame are left out (TAP-Vid has no padding)."""
    if kind not in ("davis", "rgb_stacking"):
        raise ValueError(f"kind must be 'davis' or 'rgb_stacking', got {kind!r}")
    videos = {}
    for i, s in enumerate(samples):
        keep = s["valid"].all(dim=0)
        frames = (s["video"].permute(0, 2, 3, 1) * 255).round().clamp(0, 255).to(torch.uint8).numpy()
        H, W = frames.shape[1:3]
        xy = s["tracks"][:, keep].double()
        if point_scale == "cotracker":
            points = xy / torch.tensor([W - 1, H - 1], dtype=torch.float64)
        elif point_scale == "tapnet":
            points = xy / torch.tensor([W, H], dtype=torch.float64)
        elif point_scale == "pixel_centers":
            points = (xy + 0.5) / torch.tensor([W, H], dtype=torch.float64)
        else:
            raise ValueError(f"point_scale must be 'cotracker', 'tapnet' or 'pixel_centers', got {point_scale!r}")
        name = str(s.get("name", i))
        if kind == "davis" and name in videos:
            raise ValueError(f"two samples are named {name!r}: a DAVIS-style file is a dict by name")
        videos[name] = {"video": frames, "points": points.permute(1, 0, 2).float().numpy(),
                        "occluded": (~s["visibility"][:, keep]).T.numpy().astype(bool)}
    data = videos if kind == "davis" else list(videos.values())
    payload = pickle.dumps(data, protocol=4)
    return atomic_write(path, lambda tmp: Path(tmp).write_bytes(payload))
