"""MPI Sintel (training split) as an evaluation dataset of dynamic video scenes with exact depth and cameras.

Layout (the Sintel images and the Sintel depth/camera training data unpacked into one ``root``)::

    <root>/training/final/<seq>/frame_0001.png ...     (or clean/: the pass without blur and atmosphere)
    <root>/training/depth/<seq>/frame_0001.dpt ...
    <root>/training/camdata_left/<seq>/frame_0001.cam ...
    <root>/training/dynamic_label_perfect/<seq>/frame_0001.png ...   (optional, see ``dynamic_masks``)

Decoding (the Sintel depth SDK's ``sdk/python/sintel_io.py``, as its readers ``depth_read`` / ``cam_read`` are
quoted in MonST3R ``dust3r/datasets/sintel.py`` and ``datasets_preprocess/sintel_get_dynamics.py``):

- every binary starts with the float32 tag 202021.25 (the bytes ``PIEH``), little-endian;
- ``.dpt``: the tag, int32 width, int32 height, then ``height * width`` float32 z-depths, row-major; the SDK's
  writer writes exactly these ``12 + 4 W H`` bytes;
- ``.cam``: the tag, then float64 ``M`` (3 x 3, the intrinsic matrix) and ``N`` (3 x 4, the extrinsic matrix) such
  that ``x = M N X`` for homogeneous world points ``X``: ``N`` is world-to-camera, i.e. OpenCV camera-from-world
  ``[R | t]``, used as it is (MonST3R inverts it to get the camera pose); exactly ``4 + 72 + 96 = 172`` bytes.

Pixel convention: the principal point of the released cameras is ``((W - 1) / 2, (H - 1) / 2) = (511.5, 217.5)``
for the 1024 x 436 frames, the image centre when integer coordinates are pixel centres, which is this toolkit's
convention: no half-pixel shift. MonST3R's dynamic-label script projects depth at ``np.arange(W)`` with ``M`` as it
is and compares with the ground-truth flow, the same convention. Focal lengths vary per frame (zoom shots) and
per sequence, so ``M`` is read for every frame.

Depth: sky and far background are stored as huge finite depths (about 1e11). Depths at or beyond ``max_depth``
(70 m by default, the cut of the community's video-depth evaluation, CUT3R ``eval/video_depth/eval_depth.py``
``max_depth=70``) are invalid, as are non-finite and non-positive ones.

Dynamic masks: MonST3R's ``datasets_preprocess/sintel_get_dynamics.py --threshold 0.1 --save_dir
dynamic_label_perfect`` writes ``<seq>/frame_XXXX.png`` (uint8, 255 = the pixel's ground-truth flow disagrees
with the flow of the static scene under the camera motion, i.e. it moves) for every frame but the last of each
sequence (there is no flow out of the last frame). Read with ``dynamic_masks="dynamic_label_perfect"``: pixels
above 127 are dynamic; frames without a mask file have ``dynamic_mask_valid`` False.

The default ``sequences`` are the 14 the community evaluates (MonST3R ``dust3r/eval_metadata.py`` and CUT3R
``eval/video_depth/eval_depth.py``), every frame of each.
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from ..images import read_image_file, read_rgb
from .roots import require_root
from .sequences import eval_item, frame_windows, pick_frames
from .transforms import crop_to_centre_principal_point, reference_target_hw, resize_crop, views_to_scene

__all__ = ["SINTEL_SEQUENCES", "SINTEL_TAG", "SintelScenes", "read_sintel_cam", "read_sintel_depth"]

# The 14 sequences of MonST3R's / CUT3R's Sintel video-depth and pose evaluation.
SINTEL_SEQUENCES = (
    "alley_2", "ambush_4", "ambush_5", "ambush_6", "cave_2", "cave_4", "market_2", "market_5", "market_6",
    "shaman_3", "sleeping_1", "sleeping_2", "temple_2", "temple_3",
)
SINTEL_TAG = 202021.25  # float32 of the bytes b"PIEH"
_FRAME = re.compile(r"frame_(\d+)\.png")


# --------------------------------------------------------------------------------------------------------------
# Binary readers
# --------------------------------------------------------------------------------------------------------------


def _read_tagged(path: Path, what: str) -> bytes:
    if not path.is_file():
        raise FileNotFoundError(f"Sintel {what} file not found: {path}")
    data = path.read_bytes()
    if len(data) < 4:
        raise ValueError(f"{path}: truncated Sintel {what} file: {len(data)} bytes, the tag alone needs 4")
    tag = float(np.frombuffer(data[:4], "<f4")[0])
    if tag != SINTEL_TAG:
        raise ValueError(f"{path}: not a Sintel {what} file: tag {tag!r} ({data[:4]!r}), expected {SINTEL_TAG} "
                         "(b'PIEH', little-endian float32)")
    return data


def read_sintel_depth(path: str | os.PathLike) -> np.ndarray:
    """A Sintel ``.dpt`` file as ``[H, W]`` float32 z-depth in metres (as stored: sky is a huge finite value)."""
    path = Path(path)
    data = _read_tagged(path, "depth")
    if len(data) < 12:
        raise ValueError(f"{path}: truncated Sintel depth file: {len(data)} bytes, the header needs 12")
    width, height = (int(v) for v in np.frombuffer(data[4:12], "<i4"))
    if width <= 0 or height <= 0:
        raise ValueError(f"{path}: Sintel depth header has width={width}, height={height}; expected positive sizes")
    expected = 12 + 4 * width * height
    if len(data) != expected:
        state = "truncated" if len(data) < expected else "trailing bytes in"
        raise ValueError(f"{path}: {state} Sintel depth file: {len(data)} bytes, a {width}x{height} map needs "
                         f"{expected} (12-byte header + float32 depths)")
    return np.frombuffer(data[12:], "<f4").reshape(height, width).copy()


def read_sintel_cam(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """A Sintel ``.cam`` file as ``(M [3, 3], N [3, 4])`` float64: intrinsics in pixels and OpenCV
    camera-from-world (world-to-camera) extrinsics, ``x = M N X``."""
    path = Path(path)
    data = _read_tagged(path, "camera")
    if len(data) != 172:
        state = "truncated" if len(data) < 172 else "trailing bytes in"
        raise ValueError(f"{path}: {state} Sintel camera file: {len(data)} bytes, expected 172 (4-byte tag, "
                         "3x3 float64 M, 3x4 float64 N)")
    values = np.frombuffer(data[4:], "<f8")
    M, N = values[:9].reshape(3, 3).copy(), values[9:].reshape(3, 4).copy()
    if not (np.isfinite(M).all() and np.isfinite(N).all()):
        raise ValueError(f"{path}: non-finite values in the camera matrices M={M.tolist()}, N={N.tolist()}")
    if not np.allclose(M[2], [0.0, 0.0, 1.0]) or M[1, 0] != 0 or M[0, 0] <= 0 or M[1, 1] <= 0:
        raise ValueError(f"{path}: intrinsic matrix M={M.tolist()} is not [[fx, s, cx], [0, fy, cy], [0, 0, 1]] "
                         "with positive focal lengths")
    R = N[:, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0:
        raise ValueError(f"{path}: the rotation of the extrinsic matrix N={N.tolist()} is not a rotation "
                         f"(|R R^T - I| = {np.abs(R @ R.T - np.eye(3)).max():.2e}, det {np.linalg.det(R):.4f})")
    return M, N


# --------------------------------------------------------------------------------------------------------------
# Dataset
# --------------------------------------------------------------------------------------------------------------


class SintelScenes(Dataset):
    """MPI Sintel training sequences as evaluation scenes (deterministic frames, no augmentation).

    Args:
        root: the folder holding ``training/`` (see the module docstring for the layout); from a recipe,
            ``--data.root``.
        sequences: sequence names; ``None``: every sequence of the pass. Default: the community's 14.
        render_pass: ``"final"`` (motion blur, depth of field, atmosphere; the community's choice) or ``"clean"``.
        start, num_frames, stride: the frames of each sequence, positions ``start + i * stride`` (``num_frames``
            of them, or to the end when ``None``); positions count from 0 over the sorted ``frame_XXXX.png``.
        chunk: split each sequence's frames into items of this many consecutive selected frames (``None``: one
            item per sequence).
        out_hw: fixed output ``(H, W)``; by default the reference size rule with ``long_side`` (210 x 518 for the
            1024 x 436 frames).
        long_side: long output side when ``out_hw`` is not given (a multiple of 14).
        centre_principal_point: the reference's crop around the principal point (Sintel's is at the centre, so
            this only scales and crops) rather than scale-and-centre-crop.
        max_depth: depths at or beyond it (metres) are invalid; ``None`` keeps all finite positive depths,
            including the sky's.
        dynamic_masks: folder under ``training/`` with per-frame motion masks (MonST3R's
            ``"dynamic_label_perfect"``); ``None``: no ``dynamic_mask`` keys.

    Items: ``index`` or ``(index, num_frames)`` (that many of the item's frames, evenly spaced). Returns float32
    ``images [S, 3, H, W]`` in [0, 1], ``depth [S, H, W]`` metres (0 invalid), ``valid [S, H, W]`` bool,
    ``world_points`` / ``cam_points [S, H, W, 3]`` (0 where invalid), ``extrinsics [S, 3, 4]`` OpenCV
    camera-from-world, ``intrinsics [S, 3, 3]`` pixels, ``frame_indices [S]`` int64 (positions in the sequence),
    ``name`` (the sequence, ``<seq>_<first position>`` when chunked) and with ``dynamic_masks``
    ``dynamic_mask [S, H, W]`` bool and ``dynamic_mask_valid [S]`` bool.
    """

    takes_frame_count = True  # items may be (index, num_frames): see SceneDataModule
    data_roots = {"root": "root"}  # filled by vggt-ft from --data.root (vggt_ft.data.roots)

    def __init__(
        self,
        root: str | os.PathLike | None = None,
        sequences: Sequence[str] | None = SINTEL_SEQUENCES,
        render_pass: Literal["final", "clean"] = "final",
        start: int = 0,
        num_frames: int | None = None,
        stride: int = 1,
        chunk: int | None = None,
        out_hw: Sequence[int] | None = None,
        long_side: int = 518,
        centre_principal_point: bool = True,
        max_depth: float | None = 70.0,
        dynamic_masks: str | None = None,
    ) -> None:
        if render_pass not in ("final", "clean"):
            raise ValueError(f"SintelScenes render_pass must be 'final' or 'clean', got {render_pass!r}")
        if max_depth is not None and not max_depth > 0:
            raise ValueError(f"SintelScenes max_depth must be positive or None, got {max_depth!r}")
        self.training = require_root(root, "SintelScenes", "root") / "training"
        pass_dir = self.training / render_pass
        if not pass_dir.is_dir():
            raise FileNotFoundError(f"Sintel {render_pass} pass folder not found: {pass_dir} (root must hold "
                                    f"training/{render_pass}/<sequence>/frame_XXXX.png)")
        if sequences is None:
            sequences = sorted(p.name for p in pass_dir.iterdir() if p.is_dir())
        elif isinstance(sequences, str):
            sequences = [sequences]
        if not sequences:
            raise ValueError(f"SintelScenes needs at least one sequence ({pass_dir} has none)")
        self.render_pass, self.out_hw, self.long_side = render_pass, out_hw, int(long_side)
        self.centre_principal_point, self.max_depth = centre_principal_point, max_depth
        self.mask_dir = None if dynamic_masks is None else self.training / dynamic_masks
        self.epoch = 0
        self.sequences: list[tuple[str, list[str]]] = []  # (name, frame stems in order)
        self.items: list[tuple[int, list[int]]] = []  # (sequence index, frame positions)
        for name in sequences:
            folder = pass_dir / name
            if not folder.is_dir():
                raise FileNotFoundError(f"Sintel sequence {name!r} not found: {folder}")
            frames = sorted((int(m.group(1)), m.group(0)[:-4]) for p in folder.iterdir()
                            if (m := _FRAME.fullmatch(p.name)))
            if not frames:
                raise ValueError(f"{folder}: no frame_XXXX.png images")
            stems = [stem for _, stem in frames]
            for stem in stems:  # every frame needs its ground truth; a gap would shift the frame positions
                for sub, ext in (("depth", ".dpt"), ("camdata_left", ".cam")):
                    if not (self.training / sub / name / (stem + ext)).is_file():
                        raise FileNotFoundError(f"Sintel {sub} file missing for {folder / (stem + '.png')}: "
                                                f"{self.training / sub / name / (stem + ext)}")
            if self.mask_dir is not None and not (self.mask_dir / name).is_dir():
                raise FileNotFoundError(f"Sintel dynamic masks folder not found: {self.mask_dir / name} "
                                        "(see MonST3R datasets_preprocess/sintel_get_dynamics.py)")
            index = len(self.sequences)
            self.sequences.append((name, stems))
            for window in frame_windows(len(stems), start, num_frames, stride, chunk, f"Sintel sequence {name}"):
                self.items.append((index, window))
        self.chunked = chunk is not None

    def __len__(self) -> int:
        return len(self.items)

    def set_epoch(self, epoch: int) -> None:
        """Kept for the training loop's protocol: evaluation frames do not change with the epoch."""
        self.epoch = int(epoch)

    def load_view(self, name: str, stem: str) -> dict:
        """One frame at full resolution: ``image [3, H, W]``, ``depth [H, W]``, ``intrinsics``, ``extrinsics`` and
        ``dynamic_mask [H, W]`` (float 0 / 1, or ``None`` without a mask file)."""
        image_path = self.training / self.render_pass / name / f"{stem}.png"
        image = read_rgb(image_path)
        depth_path = self.training / "depth" / name / f"{stem}.dpt"
        depth = read_sintel_depth(depth_path)
        if depth.shape != image.shape[:2]:
            raise ValueError(f"{depth_path}: depth is {depth.shape[1]}x{depth.shape[0]}, the image {image_path} is "
                             f"{image.shape[1]}x{image.shape[0]}")
        bad = ~np.isfinite(depth) | (depth <= 0)
        if self.max_depth is not None:
            bad |= depth >= self.max_depth
        depth[bad] = 0.0
        M, N = read_sintel_cam(self.training / "camdata_left" / name / f"{stem}.cam")
        mask = None
        if self.mask_dir is not None and (self.mask_dir / name / f"{stem}.png").is_file():
            mask_path = self.mask_dir / name / f"{stem}.png"
            raw = read_image_file(mask_path, cv2.IMREAD_GRAYSCALE)
            if raw.shape != image.shape[:2]:
                raise ValueError(f"{mask_path}: mask is {raw.shape[1]}x{raw.shape[0]}, the image is "
                                 f"{image.shape[1]}x{image.shape[0]}")
            mask = torch.from_numpy((raw > 127).astype(np.float32))
        return {"image": torch.from_numpy(image).permute(2, 0, 1), "depth": torch.from_numpy(depth),
                "intrinsics": torch.from_numpy(M), "extrinsics": torch.from_numpy(N), "dynamic_mask": mask}

    def __getitem__(self, item) -> dict:
        index, num_frames = eval_item(item)
        if not 0 <= index < len(self):
            raise IndexError(f"item {index} out of range for {len(self)} Sintel items")
        seq, positions = self.items[index]
        positions = pick_frames(positions, num_frames)
        name, stems = self.sequences[seq]
        views = [self.load_view(name, stems[p]) for p in positions]
        out_hw = self.out_hw or reference_target_hw(*views[0]["image"].shape[1:], long_side=self.long_side)
        scene = views_to_scene(views, out_hw, self.centre_principal_point)
        if self.mask_dir is not None:
            scene["dynamic_mask"], scene["dynamic_mask_valid"] = resample_masks(views, out_hw,
                                                                                self.centre_principal_point)
        scene["frame_indices"] = torch.tensor(positions, dtype=torch.int64)
        scene["name"] = f"{name}_{positions[0]:04d}" if self.chunked else name
        return scene


def resample_masks(views: Sequence[dict], out_hw: Sequence[int], centre_principal_point: bool = True,
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(dynamic_mask [S, H', W'] bool, dynamic_mask_valid [S] bool)`` of views whose ``dynamic_mask`` is an
    ``[H, W]`` 0 / 1 map or ``None``, resampled exactly as :func:`views_to_scene` resamples their depth (the same
    transform of the same image and intrinsics: nearest neighbour, same crop)."""
    transform = crop_to_centre_principal_point if centre_principal_point else resize_crop
    masks, valid = [], []
    for view in views:
        mask = view.get("dynamic_mask")
        present = mask is not None
        if not present:
            mask = torch.zeros(view["image"].shape[1:], dtype=torch.float32)
        _, _, resampled, _ = transform(view["image"].float(), view["intrinsics"].double(), out_hw, depth=mask)
        masks.append(resampled > 0.5)
        valid.append(present)
    return torch.stack(masks), torch.tensor(valid, dtype=torch.bool)
