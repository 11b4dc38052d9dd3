"""Co3Dv2 sequences as geometry fine-tuning scenes, read as the reference VGGT trainer reads them.

Layout (the reference's ``training/data/datasets/co3d.py``):

- annotations ``<annotation_dir>/<category>_<split>.jgz``: gzip-compressed JSON mapping each sequence name to its
  frames, each a dict with ``filepath`` (relative to ``co3d_dir``, containing an ``images`` folder), ``extri``
  (``[3, 4]`` OpenCV camera-from-world) and ``intri`` (``[3, 3]`` pixels, used as they are);
- images ``<co3d_dir>/<filepath>``;
- depth ``<filepath with images -> depths>.geometric.png``: a 16-bit PNG whose bits are float16 depths;
- depth masks ``<filepath with images -> depth_masks, .jpg -> .png>``: grayscale, depth kept where > 128.

As in the reference, masked-out depth is 0 and depths above the 98th percentile of the (masked) map are dropped.
"""

from __future__ import annotations

import gzip
import json
import os
from collections.abc import Sequence
from pathlib import Path, PurePosixPath

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from ..images import read_image_file, read_rgb
from .roots import require_root
from .transforms import reference_target_hw, sample_frames, scene_item, views_to_scene

__all__ = ["Co3dScenes", "depth_paths", "read_annotations", "read_co3d_depth"]


def read_annotations(path: str | os.PathLike) -> dict[str, list[dict]]:
    """Read one ``<category>_<split>.jgz`` file: sequence name -> list of frame dicts."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Co3D annotation file not found: {path}")
    try:
        with gzip.open(path, "rt") as file:
            annotations = json.load(file)
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: not a gzip-compressed JSON annotation file ({error})") from None
    if not isinstance(annotations, dict):
        raise ValueError(f"{path}: expected a JSON object of sequence name -> frames, got {type(annotations).__name__}")
    return annotations


def depth_paths(filepath: str) -> tuple[str, str]:
    """``(depth, mask)`` paths of a frame's ``filepath``, relative like it.

    The reference substitutes ``/images`` in the whole joined path; here only the frame's ``images`` folder
    component is swapped, so a ``co3d_dir`` that itself contains ``/images`` is left alone.
    """
    parts = list(PurePosixPath(filepath).parts)
    if "images" not in parts:
        raise ValueError(f"Co3D frame filepath {filepath!r} has no 'images' folder")
    at = len(parts) - 1 - parts[::-1].index("images")
    name = parts[-1]
    depth = PurePosixPath(*parts[:at], "depths", *parts[at + 1 : -1], name + ".geometric.png")
    mask_name = name[:-4] + ".png" if name.endswith(".jpg") else name
    mask = PurePosixPath(*parts[:at], "depth_masks", *parts[at + 1 : -1], mask_name)
    return str(depth), str(mask)


def read_co3d_depth(depth_path: Path, mask_path: Path, max_percentile: float | None = 98.0) -> np.ndarray:
    """Depth ``[H, W]`` float32 of one frame: float16 PNG bits, masked, top percentile dropped (0 = unknown)."""
    if not Path(depth_path).is_file():
        raise FileNotFoundError(f"Co3D depth map missing: {depth_path}")
    raw = read_image_file(depth_path, cv2.IMREAD_UNCHANGED)
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise ValueError(f"{depth_path}: expected a single-channel 16-bit PNG, got {raw.dtype} {list(raw.shape)}")
    depth = raw.view(np.float16).astype(np.float32)
    if not Path(mask_path).is_file():
        raise FileNotFoundError(f"Co3D depth mask missing: {mask_path}")
    mask = read_image_file(mask_path, cv2.IMREAD_GRAYSCALE)
    if mask.shape != depth.shape:
        raise ValueError(f"{mask_path}: mask is {list(mask.shape)}, depth map {depth_path} is {list(depth.shape)}")
    depth[~np.isfinite(depth) | (mask <= 128)] = 0.0
    if max_percentile is not None and max_percentile > 0:
        # As the reference: the percentile of the whole masked map, zeros included.
        threshold = np.nanpercentile(depth, max_percentile)
        if threshold > 0:
            depth[depth > threshold] = 0.0
    return depth


class Co3dScenes(Dataset):
    """Co3Dv2 sequences as a dataset of multi-frame scenes, each item a dict like ``render_scene``'s.

    Args:
        co3d_dir: dataset root (frames' ``filepath`` are relative to it); from a recipe, ``--data.root``.
        annotation_dir: folder of ``<category>_<split>.jgz`` files; from a recipe, ``--data.annotation_root``.
        split: ``"train"``, ``"test"``, ... (the file name suffix).
        categories: categories to read; each one's annotation file must exist. ``None``: every
            ``*_<split>.jgz`` in ``annotation_dir``.
        num_frames: frames per item when the item is a plain index.
        out_hw: fixed output ``(H, W)``; by default :func:`reference_target_hw` of the first sampled frame.
        long_side: long output side when ``out_hw`` is not given.
        seed: base seed; an item's frames depend on ``(seed, epoch, index, num_frames)``.
        min_frames: sequences with fewer frames are skipped (the reference uses 24).
        load_depth: read depth maps and masks (else depth is 0 / invalid everywhere).
        depth_max_percentile: drop depths above this percentile of each masked map (``None`` keeps all).
        centre_principal_point: process like the reference (principal point moved to the centre).

    Items: ``index`` or ``(index, num_frames)``. Returns float32 ``images [S, 3, H, W]``, ``depth [S, H, W]``,
    ``world_points`` / ``cam_points [S, H, W, 3]``, ``valid [S, H, W]`` bool, ``extrinsics [S, 3, 4]``,
    ``intrinsics [S, 3, 3]``.
    """

    takes_frame_count = True  # items may be (index, num_frames): see SceneDataModule
    data_roots = {"co3d_dir": "root", "annotation_dir": "annotation_root"}  # filled by vggt-ft (vggt_ft.data.roots)

    def __init__(
        self,
        co3d_dir: str | os.PathLike | None = None,
        annotation_dir: str | os.PathLike | None = None,
        split: str = "train",
        categories: Sequence[str] | None = None,
        num_frames: int = 8,
        out_hw: Sequence[int] | None = None,
        long_side: int = 518,
        seed: int = 0,
        min_frames: int = 24,
        load_depth: bool = True,
        depth_max_percentile: float | None = 98.0,
        centre_principal_point: bool = True,
    ) -> None:
        self.co3d_dir = require_root(co3d_dir, "Co3dScenes", "co3d_dir")
        self.annotation_dir = require_root(annotation_dir, "Co3dScenes", "annotation_dir", "annotation_root")
        if not self.annotation_dir.is_dir():
            raise FileNotFoundError(f"Co3D annotation folder not found: {self.annotation_dir}")
        if categories is None:
            files = sorted(self.annotation_dir.glob(f"*_{split}.jgz"))
            if not files:
                raise FileNotFoundError(f"{self.annotation_dir}: no Co3D annotation files *_{split}.jgz")
        else:
            files = [self.annotation_dir / f"{category}_{split}.jgz" for category in categories]
        self.num_frames, self.out_hw, self.long_side = int(num_frames), out_hw, int(long_side)
        self.seed, self.epoch = int(seed), 0
        self.load_depth, self.depth_max_percentile = load_depth, depth_max_percentile
        self.centre_principal_point = centre_principal_point
        self.sequences: list[tuple[str, list[dict]]] = []
        for path in files:
            for name, frames in read_annotations(path).items():
                if len(frames) >= min_frames:
                    self.sequences.append((name, frames))
        if not self.sequences:
            raise ValueError(f"no Co3D sequence with at least {min_frames} frames in {[str(f) for f in files]}")

    def __len__(self) -> int:
        return len(self.sequences)

    def set_epoch(self, epoch: int) -> None:
        """Draw different frames for the same item in a new epoch."""
        self.epoch = int(epoch)

    def load_view(self, frame: dict, sequence: str = "?") -> dict:
        """One frame at its own resolution: ``image [3, H, W]``, ``intrinsics``, ``extrinsics``, ``depth``."""
        try:
            filepath = frame["filepath"]
            extrinsics = np.asarray(frame["extri"], dtype=np.float64)
            intrinsics = np.asarray(frame["intri"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"Co3D sequence {sequence}: frame needs filepath, extri, intri ({error!r})") from None
        if extrinsics.shape != (3, 4) or intrinsics.shape != (3, 3):
            raise ValueError(
                f"Co3D sequence {sequence}, frame {filepath}: expected extri [3, 4] and intri [3, 3], "
                f"got {list(extrinsics.shape)} and {list(intrinsics.shape)}"
            )
        image = read_rgb(self.co3d_dir / filepath)
        view = {
            "image": torch.from_numpy(image).permute(2, 0, 1),
            "intrinsics": torch.from_numpy(intrinsics),
            "extrinsics": torch.from_numpy(extrinsics),
        }
        if self.load_depth:
            depth_rel, mask_rel = depth_paths(filepath)
            depth = read_co3d_depth(self.co3d_dir / depth_rel, self.co3d_dir / mask_rel, self.depth_max_percentile)
            if depth.shape != image.shape[:2]:
                raise ValueError(
                    f"{self.co3d_dir / depth_rel}: depth is {list(depth.shape)}, image is {list(image.shape[:2])}"
                )
            view["depth"] = torch.from_numpy(depth)
        return view

    def __getitem__(self, item) -> dict[str, torch.Tensor]:
        index, num_frames = scene_item(item, self.num_frames)
        if not 0 <= index < len(self):
            raise IndexError(f"sequence index {index} out of range for {len(self)} Co3D sequences")
        name, frames = self.sequences[index]
        rng = np.random.default_rng([self.seed, self.epoch, index, num_frames])
        views = [self.load_view(frames[i], name) for i in sample_frames(len(frames), num_frames, rng)]
        out_hw = self.out_hw
        if out_hw is None:
            out_hw = reference_target_hw(*views[0]["image"].shape[1:], long_side=self.long_side)
        return views_to_scene(views, out_hw, self.centre_principal_point)
