"""Point-tracking datasets: Kubric MOVi-F (training, CoTracker2's pipeline), TAP-Vid (evaluation), synthetic.

Every dataset returns the same sample, a dict:

- ``video``: float32 ``[T, 3, H, W]`` RGB in [0, 1];
- ``tracks``: float32 ``[T, N, 2]`` pixels ``(x, y)`` in the returned video's pixel grid;
- ``visibility``: bool ``[T, N]``, True = visible (Kubric's and TAP-Vid's files store *occlusion*: flipped here);
- ``valid``: bool ``[T, N]``, ground truth exists (False on padded tracks);
- ``queries``: float32 ``[N, 3]`` ``(t, x, y)``: frame index and pixels, at a visible frame of the track;
- ``name``: str (the sequence / video name);
- ``query_mode``: str, the TAP-Vid query mode the queries follow, what :class:`TrackingTask` checks against its
  own ``query_mode`` in evaluation: :class:`TapVidDataset` its ``query_mode``; :class:`SyntheticTracks` and
  :class:`KubricMovifDataset` ``"first"`` (queries at a visible frame, scored on the frames after it; Kubric
  queries a quarter of its tracks at a random visible frame rather than the first).

:class:`KubricMovifDataset` and :class:`SyntheticTracks` have a fixed ``T`` and ``N`` per config, so the default
collate stacks them. :class:`TapVidDataset` keeps whole videos (``T`` and ``N`` vary per video): batch size 1.

Randomness comes from a per-item ``numpy.random.Generator`` seeded with ``(seed, epoch, index)``: an item is the
same in any worker and process, and :meth:`KubricMovifDataset.set_epoch` draws new augmentations per epoch.
Pickled files are read with :mod:`vggt_ft.data.safe_pickle` (no code execution).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from vggt_ft.images import decode_image, read_image_file
from vggt_ft.data.roots import require_root
from vggt_ft.data.safe_pickle import safe_load_npy_pickle, safe_load_pickle
from vggt_ft.data.synthetic import SceneConfig, SyntheticScenes, render_scene

__all__ = ["AugmentConfig", "KubricMovifDataset", "SyntheticTracks", "TapVidDataset", "queries_first",
           "queries_strided"]


# --------------------------------------------------------------------------------------------------------------
# Images
# --------------------------------------------------------------------------------------------------------------


def _imread_rgb(path: Path) -> np.ndarray:
    """``[H, W, 3]`` uint8 RGB of an image file (OpenCV reads BGR)."""
    return cv2.cvtColor(read_image_file(path, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def _imdecode_rgb(data: bytes, where: str) -> np.ndarray:
    """``[H, W, 3]`` uint8 RGB of encoded (JPEG/PNG) bytes."""
    return cv2.cvtColor(decode_image(bytes(data), where, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def _resize(img: np.ndarray, width: int, height: int) -> np.ndarray:
    # Area averaging when shrinking avoids aliasing; bilinear when enlarging.
    shrink = width < img.shape[1] or height < img.shape[0]
    return cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def _to_video_tensor(frames: Sequence[np.ndarray] | np.ndarray) -> torch.Tensor:
    """``[T, 3, H, W]`` float32 in [0, 1] of ``[T, H, W, 3]`` uint8 (or float 0..255) frames."""
    arr = np.ascontiguousarray(np.stack(list(frames)) if not isinstance(frames, np.ndarray) else frames)
    return torch.from_numpy(arr).permute(0, 3, 1, 2).float().div_(255.0).clamp_(0.0, 1.0).contiguous()


# --------------------------------------------------------------------------------------------------------------
# CoTracker2's photometric and spatial augmentations (numpy Generator driven)
# --------------------------------------------------------------------------------------------------------------

_JITTER = 0.2  # brightness / contrast / saturation factors in [1 - 0.2, 1 + 0.2]
_HUE = 0.25 / 3.14  # hue shift, fraction of the hue circle, in [-_HUE, _HUE]


def _gray(img: np.ndarray) -> np.ndarray:
    return img @ np.array([0.299, 0.587, 0.114], dtype=np.float32)


def _color_jitter(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """ColorJitter(0.2, 0.2, 0.2, 0.25/3.14) of a uint8 RGB frame: the four adjustments in a random order."""
    factors = rng.uniform(1 - _JITTER, 1 + _JITTER, size=3)
    hue = rng.uniform(-_HUE, _HUE)
    out = img.astype(np.float32)
    for op in rng.permutation(4):
        if op == 0:  # brightness: blend with black
            out = out * factors[0]
        elif op == 1:  # contrast: blend with the mean grey level
            out = factors[1] * out + (1 - factors[1]) * _gray(out).mean()
        elif op == 2:  # saturation: blend with the grey image
            out = factors[2] * out + (1 - factors[2]) * _gray(out)[..., None]
        else:  # hue: rotate OpenCV's 8-bit hue channel (0..180)
            hsv = cv2.cvtColor(np.clip(out, 0, 255).round().astype(np.uint8), cv2.COLOR_RGB2HSV)
            hsv[..., 0] = ((hsv[..., 0].astype(np.int32) + int(round(hue * 180))) % 180).astype(np.uint8)
            out = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB).astype(np.float32)
        out = np.clip(out, 0, 255)
    return out.round().astype(np.uint8)


def _blur(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """GaussianBlur(kernel 11, sigma ~ U[0.1, 2.0])."""
    sigma = rng.uniform(0.1, 2.0)
    return cv2.GaussianBlur(img, (11, 11), sigmaX=sigma, sigmaY=sigma)


def _random_box(rng: np.random.Generator, H: int, W: int, bounds: tuple[int, int]) -> tuple[int, int, int, int]:
    """A box ``x0, x1, y0, y1`` (half-open) centred uniformly, sides in ``bounds``, clipped to the frame."""
    xc, yc = rng.integers(0, W), rng.integers(0, H)
    dx, dy = rng.integers(bounds[0], bounds[1]), rng.integers(bounds[0], bounds[1])
    x0, x1 = (int(np.clip(round(v), 0, W - 1)) for v in (xc - dx / 2, xc + dx / 2))
    y0, y1 = (int(np.clip(round(v), 0, H - 1)) for v in (yc - dy / 2, yc + dy / 2))
    return x0, x1, y0, y1


def _occlude_inside(tracks: np.ndarray, visible: np.ndarray, t: int, box: tuple[int, int, int, int]) -> None:
    x0, x1, y0, y1 = box
    x, y = tracks[t, :, 0], tracks[t, :, 1]
    visible[t, (x >= x0) & (x < x1) & (y >= y0) & (y < y1)] = False


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    """CoTracker2's augmentation parameters (the Kubric values of ``cotracker2v1_release``).

    Photometric: per frame after the first, with ``eraser_prob`` 1..``eraser_max`` boxes are filled with their mean
    colour and with ``replace_prob`` 1..``replace_max`` boxes get a patch of a colour-jittered frame (tracks
    inside become occluded); then with ``color_prob`` every frame is colour-jittered and with ``blur_prob``
    blurred (per-frame parameters). Spatial: zero padding of ``pad_bounds`` px per side, a per-frame scale
    (``resize_lim`` then a smoothed random walk of ``resize_delta``), a crop around the mean of the frame-0 visible
    points drifting up to ``max_crop_offset`` px per frame, and horizontal / vertical flips with ``flip_prob``.
    """

    eraser_prob: float = 0.5
    eraser_bounds: tuple[int, int] = (2, 100)
    eraser_max: int = 10
    replace_prob: float = 0.5
    replace_bounds: tuple[int, int] = (2, 100)
    replace_max: int = 10
    color_prob: float = 0.25
    blur_prob: float = 0.25
    pad_bounds: tuple[int, int] = (0, 25)
    resize_lim: tuple[float, float] = (0.75, 1.25)
    resize_delta: float = 0.05
    max_crop_offset: int = 15
    flip_prob: float = 0.5


def _photometric(frames: list[np.ndarray], tracks: np.ndarray, visible: np.ndarray, cfg: AugmentConfig,
                 rng: np.random.Generator) -> list[np.ndarray]:
    """Eraser and replace occlusions (updating ``visible`` in place), colour jitter, blur."""
    S = len(frames)
    H, W = frames[0].shape[:2]
    frames = [f.astype(np.float32) for f in frames]
    for t in range(1, S):
        if rng.random() < cfg.eraser_prob:
            for _ in range(rng.integers(1, cfg.eraser_max + 1)):
                box = _random_box(rng, H, W, cfg.eraser_bounds)
                x0, x1, y0, y1 = box
                if x1 > x0 and y1 > y0:
                    frames[t][y0:y1, x0:x1] = frames[t][y0:y1, x0:x1].reshape(-1, 3).mean(axis=0)
                _occlude_inside(tracks, visible, t, box)
    base = [np.clip(f, 0, 255).astype(np.uint8) for f in frames]  # patch sources come from the erased frames
    frames = [f.copy() for f in base]

    # Patch sources: frames jittered twice, made only for the frames a patch is taken from (jitter is costly).
    alt: dict[int, np.ndarray] = {}
    for t in range(1, S):
        if rng.random() < cfg.replace_prob:
            for _ in range(rng.integers(1, cfg.replace_max + 1)):
                box = _random_box(rng, H, W, cfg.replace_bounds)
                x0, x1, y0, y1 = box
                w, h = x1 - x0, y1 - y0
                sy, sx = rng.integers(0, H - h), rng.integers(0, W - w)
                k = int(rng.integers(0, S))
                if k not in alt:
                    alt[k] = _color_jitter(_color_jitter(base[k], rng), rng)
                src = alt[k]
                frames[t][y0:y1, x0:x1] = src[sy:sy + h, sx:sx + w]
                _occlude_inside(tracks, visible, t, box)

    if rng.random() < cfg.color_prob:
        frames = [_color_jitter(f, rng) for f in frames]
    if rng.random() < cfg.blur_prob:
        frames = [_blur(f, rng) for f in frames]
    return frames


def _spatial(frames: list[np.ndarray], tracks: np.ndarray, visible: np.ndarray, crop_hw: tuple[int, int],
             cfg: AugmentConfig, rng: np.random.Generator) -> list[np.ndarray]:
    """Pad, per-frame scale jitter, drifting crop to ``crop_hw`` and flips; ``tracks [S, N, 2]`` updated in place."""
    S = len(frames)
    ch, cw = crop_hw
    pads = rng.integers(cfg.pad_bounds[0], cfg.pad_bounds[1], size=4)  # x0, x1, y0, y1
    frames = [np.pad(f, ((pads[2], pads[3]), (pads[0], pads[1]), (0, 0))) for f in frames]
    tracks[..., 0] += pads[0]
    tracks[..., 1] += pads[2]
    H, W = frames[0].shape[:2]

    scale_x = scale_y = rng.uniform(*cfg.resize_lim)
    delta_x = delta_y = 0.0
    for t in range(S):
        if t == 1:
            delta_x, delta_y = rng.uniform(-cfg.resize_delta, cfg.resize_delta, size=2)
        elif t > 1:
            dx, dy = rng.uniform(-cfg.resize_delta, cfg.resize_delta, size=2)
            delta_x, delta_y = 0.8 * delta_x + 0.2 * dx, 0.8 * delta_y + 0.2 * dy
        scale_x, scale_y = scale_x + delta_x, scale_y + delta_y
        mean = 0.5 * (scale_x + scale_y)  # keep the aspect distortion small
        scale_x = float(np.clip(0.5 * scale_x + 0.5 * mean, 0.2, 2.0))
        scale_y = float(np.clip(0.5 * scale_y + 0.5 * mean, 0.2, 2.0))
        # At least slightly larger than the crop so the crop position still varies.
        w_new, h_new = max(int(W * scale_x), cw + 10), max(int(H * scale_y), ch + 10)
        scale_x, scale_y = w_new / W, h_new / H
        frames[t] = cv2.resize(frames[t], (w_new, h_new), interpolation=cv2.INTER_LINEAR)
        # cv2.resize maps pixel centres: x' + 0.5 = (x + 0.5) * w_new / W.
        tracks[t, :, 0] = (tracks[t, :, 0] + 0.5) * scale_x - 0.5
        tracks[t, :, 1] = (tracks[t, :, 1] + 0.5) * scale_y - 0.5

    seen = visible[0]
    if seen.any():
        mid_x, mid_y = tracks[0, seen, 0].mean(), tracks[0, seen, 1].mean()
    else:
        mid_y, mid_x = frames[0].shape[0] / 2, frames[0].shape[1] / 2
    x0, y0 = int(mid_x - cw // 2), int(mid_y - ch // 2)
    off_x = off_y = 0
    m = cfg.max_crop_offset
    for t in range(S):
        if m <= 0:
            pass  # a fixed crop
        elif t == 1:
            off_x, off_y = (int(v) for v in rng.integers(-m, m, size=2))
        elif t > 1:
            off_x = int(off_x * 0.8 + rng.integers(-m, m + 1) * 0.2)
            off_y = int(off_y * 0.8 + rng.integers(-m, m + 1) * 0.2)
        h_t, w_t = frames[t].shape[:2]
        x0 = min(max(0, x0 + off_x), w_t - cw - 1)
        y0 = min(max(0, y0 + off_y), h_t - ch - 1)
        frames[t] = frames[t][y0:y0 + ch, x0:x0 + cw]
        tracks[t, :, 0] -= x0
        tracks[t, :, 1] -= y0

    # Flips mirror pixel centres: column c -> cw - 1 - c.
    if rng.random() < cfg.flip_prob:
        frames = [f[:, ::-1] for f in frames]
        tracks[..., 0] = cw - 1 - tracks[..., 0]
    if rng.random() < cfg.flip_prob:
        frames = [f[::-1] for f in frames]
        tracks[..., 1] = ch - 1 - tracks[..., 1]
    return [np.ascontiguousarray(f) for f in frames]


def _random_crop(frames: list[np.ndarray], tracks: np.ndarray, crop_hw: tuple[int, int],
                 rng: np.random.Generator) -> list[np.ndarray]:
    """A random ``crop_hw`` window (zero-padded bottom/right where the frames are smaller)."""
    ch, cw = crop_hw
    H, W = frames[0].shape[:2]
    y0 = int(rng.integers(0, H - ch + 1)) if H > ch else 0
    x0 = int(rng.integers(0, W - cw + 1)) if W > cw else 0
    out = []
    for f in frames:
        f = f[y0:y0 + ch, x0:x0 + cw]
        if f.shape[:2] != (ch, cw):
            f = np.pad(f, ((0, ch - f.shape[0]), (0, cw - f.shape[1]), (0, 0)))
        out.append(f)
    tracks[..., 0] -= x0
    tracks[..., 1] -= y0
    return out


# --------------------------------------------------------------------------------------------------------------
# Shared sample assembly
# --------------------------------------------------------------------------------------------------------------


def _first_visible(visible: np.ndarray) -> np.ndarray:
    """``[N]`` first visible frame of ``visible [T, N]`` (0 where never visible)."""
    return np.argmax(visible, axis=0)


def _gather_queries(tracks: np.ndarray, frames_idx: np.ndarray) -> np.ndarray:
    """``[N, 3]`` ``(t, x, y)`` of ``tracks [T, N, 2]`` at frames ``frames_idx [N]``."""
    xy = tracks[frames_idx, np.arange(tracks.shape[1])]
    return np.concatenate([frames_idx[:, None].astype(np.float32), xy], axis=1).astype(np.float32)


def _pad_tracks(n: int, tracks: np.ndarray, visible: np.ndarray, queries: np.ndarray):
    """Pad to ``n`` tracks with zero tracks, invisible, invalid, queries ``(0, 0, 0)``; returns ``valid`` too.

    The padded queries are placeholders: :class:`~vggt_ft.tasks.tracking.TrackingTask` leaves tracks that are
    never ``valid`` out of the tracker (a query at frame 0 would take part in every window's attention)."""
    T, k = visible.shape
    valid = np.zeros((T, n), dtype=bool)
    valid[:, :k] = True
    if k < n:
        tracks = np.concatenate([tracks, np.zeros((T, n - k, 2), dtype=tracks.dtype)], axis=1)
        visible = np.concatenate([visible, np.zeros((T, n - k), dtype=bool)], axis=1)
        queries = np.concatenate([queries, np.zeros((n - k, 3), dtype=queries.dtype)], axis=0)
    return tracks, visible, valid, queries


def _sample(video: torch.Tensor, tracks: np.ndarray, visible: np.ndarray, valid: np.ndarray, queries: np.ndarray,
            name: str, query_mode: str = "first") -> dict[str, Any]:
    return {
        "video": video,
        "tracks": torch.from_numpy(np.ascontiguousarray(tracks, dtype=np.float32)),
        "visibility": torch.from_numpy(np.ascontiguousarray(visible, dtype=bool)),
        "valid": torch.from_numpy(np.ascontiguousarray(valid, dtype=bool)),
        "queries": torch.from_numpy(np.ascontiguousarray(queries, dtype=np.float32)),
        "name": name,
        "query_mode": query_mode,
    }


def _sample_of_seen_points(video: torch.Tensor, tracks: np.ndarray, visible: np.ndarray, name: str) -> dict[str, Any]:
    """The sample of a generator's ``N`` points, all kept in place: ``tracks [T, N, 2]``, ``visible [T, N]``; a point
    never visible is an invalid row (zero tracks and query), every other one queried at its first visible frame."""
    keep = visible.any(axis=0)
    queries = _gather_queries(tracks, _first_visible(visible))
    valid = np.broadcast_to(keep[None], visible.shape).copy()
    return _sample(video, np.where(valid[..., None], tracks, 0.0), visible & valid, valid,
                   np.where(keep[:, None], queries, 0.0), name)


# --------------------------------------------------------------------------------------------------------------
# Kubric MOVi-F
# --------------------------------------------------------------------------------------------------------------

_SPLITS = ("all", "train", "val")


class KubricMovifDataset(Dataset):
    """Kubric MOVi-F point tracks in CoTracker's layout, sampled and augmented as CoTracker2 trains.

    Layout: ``root/<seq>/frames/*.png`` (sorted by name; 512x512 in the release) and ``root/<seq>/<seq>.npy``,
    a pickled dict with ``coords`` float ``[N, T, 2]`` pixels ``(x, y)`` on the frames and ``visibility`` bool
    ``[N, T]`` where **True means occluded**.

    Per item (``rng`` seeded with ``(seed, epoch, index)``):

    1. a random window of ``seq_len`` consecutive frames (any start, the last one included);
    2. ``augment``: CoTracker2's photometric then spatial augmentations (:class:`AugmentConfig`); otherwise a
       random ``crop_size`` crop;
    3. points outside the crop become invisible; candidates are the tracks visible at frame 0 or (unless
       ``sample_vis_first_frame``) at frame ``seq_len // 2``; ``traj_per_sample`` of them in a random order;
    4. queries (CoTracker2 builds them in its training step): the first quarter of the drawn tracks
       (``len(drawn) // 4``, ``traj_per_sample // 4`` when there are enough) at a random visible frame, the
       others at their first visible frame.

    Deviations from ``cotracker2v1_release``, all deliberate: candidates are a union (v2 concatenates the two
    index lists, so a track can be drawn twice); with too few candidates the sample is padded with
    ``valid=False`` tracks (v2 returns an all-zero sample flagged failed); coordinates follow the toolkit's
    pixel-centre convention under resizing (``x' = (x + 0.5) s - 0.5``) and flips (``x' = W - 1 - x``), where v2
    uses ``x s`` with ``s = (W' - 1) / (W - 1)`` and ``W - x``; the window may start at the last possible frame
    (v2 never draws it); without frame-0 visible points the crop centres on the frame; patch sources of the
    replace augmentation are jittered only when used; frames are [0, 1], not [0, 255].

    Args:
        root: folder of sequence folders; from a recipe, ``--data.root``.
        seq_len: ``T`` frames per sample.
        traj_per_sample: ``N`` tracks per sample.
        crop_size: ``(H, W)`` of the returned frames.
        split: ``"all"``, or ``"train"`` / ``"val"``: the sorted sequences without / with the last ``val_size``.
        val_size: sequences held out for ``"val"``.
        augment: CoTracker2's augmentations (default: on except for ``"val"``).
        sample_vis_first_frame: only tracks visible at frame 0.
        seed: base seed.
        augment_config: augmentation parameters.
    """

    data_roots = {"root": "root"}  # filled by vggt-ft from --data.root (vggt_ft.data.roots)

    def __init__(self, root: str | os.PathLike | None = None, seq_len: int = 24, traj_per_sample: int = 768,
                 crop_size: Sequence[int] = (384, 512), split: str = "all", val_size: int = 0,
                 augment: bool | None = None, sample_vis_first_frame: bool = False, seed: int = 0,
                 augment_config: AugmentConfig | None = None) -> None:
        self.root = require_root(root, "KubricMovifDataset", "root")
        if not self.root.is_dir():
            raise FileNotFoundError(f"Kubric MOVi-F root folder not found: {self.root}")
        if split not in _SPLITS:
            raise ValueError(f"split must be one of {_SPLITS}, got {split!r}")
        if seq_len < 1 or traj_per_sample < 1:
            raise ValueError(f"seq_len and traj_per_sample must be >= 1, got {seq_len}, {traj_per_sample}")
        names = sorted(p.name for p in self.root.iterdir() if p.is_dir())
        if not names:
            raise FileNotFoundError(f"{self.root}: no sequence folders (expected <seq>/frames/*.png and "
                                    "<seq>/<seq>.npy)")
        if not 0 <= val_size <= len(names):
            raise ValueError(f"val_size must be in [0, {len(names)}] for {self.root}, got {val_size}")
        cut = len(names) - val_size
        self.seq_names = {"all": names, "train": names[:cut], "val": names[cut:]}[split]
        self.seq_len = int(seq_len)
        self.traj_per_sample = int(traj_per_sample)
        self.crop_size = (int(crop_size[0]), int(crop_size[1]))
        self.augment = (split != "val") if augment is None else bool(augment)
        self.sample_vis_first_frame = bool(sample_vis_first_frame)
        self.seed = int(seed)
        self.epoch = 0
        self.augment_config = augment_config if augment_config is not None else AugmentConfig()

    def set_epoch(self, epoch: int) -> None:
        """Draw the items of another epoch (different windows, crops and augmentations)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.seq_names)

    def _load(self, seq: str) -> tuple[list[Path], np.ndarray, np.ndarray]:
        folder = self.root / seq
        frames_dir, npy = folder / "frames", folder / f"{seq}.npy"
        if not frames_dir.is_dir():
            raise FileNotFoundError(f"{frames_dir}: frames folder not found")
        frame_paths = sorted(frames_dir.glob("*.png"))
        if not frame_paths:
            raise FileNotFoundError(f"{frames_dir}: no .png frames")
        annot = safe_load_npy_pickle(npy)
        if not isinstance(annot, dict):
            raise ValueError(f"{npy}: expected a pickled dict with 'coords' and 'visibility', got an array")
        for key in ("coords", "visibility"):
            if key not in annot:
                raise ValueError(f"{npy}: missing field '{key}' (found {sorted(annot)})")
        coords = np.asarray(annot["coords"], dtype=np.float32)
        occluded = np.asarray(annot["visibility"]).astype(bool)
        if coords.ndim != 3 or coords.shape[2] != 2:
            raise ValueError(f"{npy}: field 'coords' must be [N, T, 2], got shape {coords.shape}")
        if occluded.shape != coords.shape[:2]:
            raise ValueError(f"{npy}: field 'visibility' must be [N, T] = {coords.shape[:2]} like 'coords', got "
                             f"shape {occluded.shape}")
        if coords.shape[1] != len(frame_paths):
            raise ValueError(f"{npy}: field 'coords' has T={coords.shape[1]} frames but {frames_dir} holds "
                             f"{len(frame_paths)} .png frames")
        return frame_paths, coords, occluded

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} sequences")
        seq = self.seq_names[index]
        rng = np.random.default_rng([self.seed, self.epoch, index])
        frame_paths, coords, occluded = self._load(seq)
        T_all, S = len(frame_paths), self.seq_len
        if S > T_all:
            raise ValueError(f"{self.root / seq}: {T_all} frames, fewer than seq_len={S}")
        start = int(rng.integers(0, T_all - S + 1))
        frames = [_imread_rgb(p) for p in frame_paths[start:start + S]]
        tracks = np.ascontiguousarray(coords[:, start:start + S].transpose(1, 0, 2))  # [S, N, 2]
        visible = np.ascontiguousarray(~occluded[:, start:start + S].T)  # file stores occlusion

        if self.augment:
            frames = _photometric(frames, tracks, visible, self.augment_config, rng)
            frames = _spatial(frames, tracks, visible, self.crop_size, self.augment_config, rng)
        else:
            frames = _random_crop(frames, tracks, self.crop_size, rng)
        ch, cw = self.crop_size
        x, y = tracks[..., 0], tracks[..., 1]
        visible &= (x >= 0) & (x <= cw - 1) & (y >= 0) & (y <= ch - 1)

        cand = visible[0] if self.sample_vis_first_frame else (visible[0] | visible[S // 2])
        cand = np.flatnonzero(cand)
        chosen = rng.permutation(cand)[: self.traj_per_sample]
        tracks, visible = tracks[:, chosen], visible[:, chosen]
        q_frames = _first_visible(visible)
        # A quarter of the tracks are queried at a random visible frame, so that the model sees points that
        # are visible before their query and must not be tracked yet.
        # A quarter of the tracks actually drawn (not of traj_per_sample: a sample padded for want of tracks
        # still gets a quarter of its real tracks queried at random visible frames).
        for j in range(len(chosen) // 4):
            q_frames[j] = rng.choice(np.flatnonzero(visible[:, j]))
        queries = _gather_queries(tracks, q_frames)
        tracks, visible, valid, queries = _pad_tracks(self.traj_per_sample, tracks, visible, queries)
        return _sample(_to_video_tensor(frames), tracks, visible, valid, queries, seq)


# --------------------------------------------------------------------------------------------------------------
# TAP-Vid
# --------------------------------------------------------------------------------------------------------------


def queries_first(occluded: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """TAP-Vid "first" queries: tracks never visible are dropped, each other track is queried at its first
    visible frame.

    Args:
        occluded: ``[N, T]`` bool; points: ``[N, T, 2]`` pixels ``(x, y)``.

    Returns:
        queries ``[M, 3]`` ``(t, x, y)``, points ``[M, T, 2]``, occluded ``[M, T]``.
    """
    keep = (~occluded).any(axis=1)
    occluded, points = occluded[keep], points[keep]
    t = np.argmax(~occluded, axis=1)
    xy = points[np.arange(len(t)), t]
    return np.concatenate([t[:, None], xy], axis=1).astype(np.float32), points, occluded


def queries_strided(occluded: np.ndarray, points: np.ndarray, stride: int = 5
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """TAP-Vid "strided" queries: at frames ``0, stride, 2 stride, ...`` every track visible there becomes a query
    (a track can be queried several times; ordered by frame, then track).

    Returns queries ``[M, 3]`` ``(t, x, y)``, points ``[M, T, 2]``, occluded ``[M, T]``.
    """
    qs, ps, os_ = [], [], []
    for t in range(0, occluded.shape[1], stride):
        sel = ~occluded[:, t]
        xy = points[sel, t]
        qs.append(np.concatenate([np.full((len(xy), 1), t, dtype=np.float32), xy], axis=1))
        ps.append(points[sel])
        os_.append(occluded[sel])
    return (np.concatenate(qs).astype(np.float32), np.concatenate(ps), np.concatenate(os_))


_KINDS = ("davis", "rgb_stacking", "kinetics")
# Where each kind lies below the folder the TAP-Vid downloads unpack into (CoTracker's evaluation reads the same).
TAPVID_FILES = {"davis": "tapvid_davis/tapvid_davis.pkl", "rgb_stacking": "tapvid_rgb_stacking/tapvid_rgb_stacking.pkl",
                "kinetics": "tapvid_kinetics"}
_POINT_SCALES = ("cotracker", "tapnet", "pixel_centers")


class TapVidDataset(Dataset):
    """TAP-Vid evaluation videos (DAVIS, RGB-Stacking, Kinetics), whole videos with TAP-Vid's queries.

    Files: DAVIS ``tapvid_davis.pkl`` (dict name -> video), RGB-Stacking ``tapvid_rgb_stacking.pkl`` (list of
    videos, named by index), Kinetics a folder of shard pickles ``*.pkl`` (each a list of videos, or a dict whose
    values are videos; sorted by file name). A video is a dict with ``video`` uint8 ``[T, H, W, 3]`` RGB or a list
    of ``T`` JPEG byte strings, ``points`` ``[N, T, 2]`` ``(x, y)`` in [0, 1] and ``occluded`` bool ``[N, T]``.

    Frames are resized to ``resize`` ``(H, W)`` (None keeps them; OpenCV area/bilinear resampling, TAP-Vid's own
    reader uses mediapy's). Normalised points become pixels by ``point_scale``: ``"cotracker"`` ``x (W - 1)``
    (CoTracker's evaluation), ``"tapnet"`` ``x W`` (tapnet's reader) or ``"pixel_centers"`` ``x W - 0.5`` (the
    toolkit's pixel-centre convention, [0, 1] spanning the image's outer edges).

    ``query_mode``: ``"first"`` (tracks never visible are dropped) or ``"strided"`` (every 5th frame, see
    :func:`queries_strided`). ``T`` and ``N`` vary per video: use batch size 1. ``valid`` is all True.

    ``path``: the file (folder for Kinetics); or ``root``: the folder holding the unpacked downloads, ``kind``
    picking :data:`TAPVID_FILES` in it (from a recipe, ``--data.val_root``, or ``--data.root``).
    """

    data_roots = {"root": "root"}  # filled by vggt-ft (vggt_ft.data.roots) unless path names the file
    own_folders = ("path",)

    def __init__(self, path: str | os.PathLike | None = None, kind: str = "davis", query_mode: str = "first",
                 resize: Sequence[int] | None = (256, 256), point_scale: str = "cotracker",
                 query_stride: int = 5, root: str | os.PathLike | None = None) -> None:
        if kind not in _KINDS:
            raise ValueError(f"kind must be one of {_KINDS}, got {kind!r}")
        if path is not None and root is not None:
            raise ValueError(f"TapVidDataset: give path (the {kind} file) or root (the folder of the TAP-Vid "
                             f"downloads), not both (root is {root})")
        if path is None:
            path = require_root(root, "TapVidDataset", "root") / TAPVID_FILES[kind]
        if query_mode not in ("first", "strided"):
            raise ValueError(f"query_mode must be 'first' or 'strided', got {query_mode!r}")
        if point_scale not in _POINT_SCALES:
            raise ValueError(f"point_scale must be one of {_POINT_SCALES}, got {point_scale!r}")
        self.path = Path(path)
        self.kind, self.query_mode, self.point_scale = kind, query_mode, point_scale
        self.resize = None if resize is None else (int(resize[0]), int(resize[1]))
        self.query_stride = int(query_stride)
        # (source file, name, video dict) per video
        self.videos: list[tuple[Path, str, Any]] = []
        if kind == "kinetics":
            if not self.path.is_dir():
                raise FileNotFoundError(f"TAP-Vid Kinetics folder not found: {self.path}")
            shards = sorted(self.path.glob("*.pkl"))
            if not shards:
                raise FileNotFoundError(f"{self.path}: no .pkl shards")
            for shard in shards:
                data = safe_load_pickle(shard)
                items = list(data.values()) if isinstance(data, dict) else data
                if not isinstance(items, list):
                    raise ValueError(f"{shard}: expected a list of video dicts, got {type(data).__name__}")
                self.videos += [(shard, f"{shard.stem}_{i}", v) for i, v in enumerate(items)]
        else:
            if not self.path.is_file():
                raise FileNotFoundError(f"TAP-Vid {kind} pickle not found: {self.path}")
            data = safe_load_pickle(self.path)
            if kind == "davis":
                if not isinstance(data, dict):
                    raise ValueError(f"{self.path}: expected a dict name -> video (DAVIS), got {type(data).__name__}")
                self.videos = [(self.path, str(k), v) for k, v in data.items()]
            else:
                if not isinstance(data, list):
                    raise ValueError(f"{self.path}: expected a list of videos (RGB-Stacking), got "
                                     f"{type(data).__name__}")
                self.videos = [(self.path, str(i), v) for i, v in enumerate(data)]

    def __len__(self) -> int:
        return len(self.videos)

    def _frames(self, source: Path, name: str, video: Any) -> np.ndarray:
        where = f"{source} [{name}] field 'video'"
        if isinstance(video, (list, tuple)) and video and isinstance(video[0], (bytes, bytearray)):
            frames = np.stack([_imdecode_rgb(bytes(b), f"{where}[{i}]") for i, b in enumerate(video)])
        else:
            frames = np.asarray(video)
        if frames.ndim != 4 or frames.shape[-1] != 3:
            raise ValueError(f"{where}: expected uint8 [T, H, W, 3] or a list of JPEG bytes, got shape "
                             f"{frames.shape}")
        if self.resize is not None and frames.shape[1:3] != self.resize:
            h, w = self.resize
            frames = np.stack([_resize(f, w, h) for f in frames])
        return frames

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} videos")
        source, name, entry = self.videos[index]
        if not isinstance(entry, dict):
            raise ValueError(f"{source} [{name}]: expected a video dict, got {type(entry).__name__}")
        for key in ("video", "points", "occluded"):
            if key not in entry:
                raise ValueError(f"{source} [{name}]: missing field '{key}' (found {sorted(entry)})")
        frames = self._frames(source, name, entry["video"])
        points = np.asarray(entry["points"], dtype=np.float64)
        occluded = np.asarray(entry["occluded"]).astype(bool)
        T, H, W = frames.shape[:3]
        if points.ndim != 3 or points.shape[1:] != (T, 2):
            raise ValueError(f"{source} [{name}] field 'points': expected [N, T={T}, 2], got shape {points.shape}")
        if occluded.shape != points.shape[:2]:
            raise ValueError(f"{source} [{name}] field 'occluded': expected [N, T] = {points.shape[:2]}, got shape "
                             f"{occluded.shape}")
        size = np.array([W, H], dtype=np.float64)
        if self.point_scale == "cotracker":
            points = points * (size - 1)
        elif self.point_scale == "tapnet":
            points = points * size
        else:
            points = points * size - 0.5
        if self.query_mode == "first":
            queries, points, occluded = queries_first(occluded, points)
        else:
            queries, points, occluded = queries_strided(occluded, points, self.query_stride)
        tracks = points.transpose(1, 0, 2)
        visible = ~occluded.T
        return _sample(_to_video_tensor(frames), tracks, visible, np.ones_like(visible), queries, name,
                       self.query_mode)


# --------------------------------------------------------------------------------------------------------------
# Synthetic
# --------------------------------------------------------------------------------------------------------------


class SyntheticTracks(Dataset):
    """Dynamic procedural scenes (:class:`vggt_ft.data.synthetic.SyntheticScenes`) as tracking samples.

    Each scene renders ``oversample * num_tracks`` surface points; the tracks visible in at least one frame are
    taken in a seeded random order and the first ``num_tracks`` kept. A scene with fewer visible tracks is padded
    with ``valid=False`` tracks (zeros, invisible, query ``(0, 0, 0)``). ``valid`` is also False where a point is
    behind the camera (its projection is meaningless there). Queries are at each track's first visible frame.

    Args:
        num_scenes: dataset length; scene ``i`` uses seed ``seed + i``.
        num_frames, height, width: ``T`` and the frame size (multiples of 14).
        num_tracks: ``N``.
        motion: ``"static"``, ``"rigid"`` or ``"deform"``; or a list of them, taken in turn (scene ``i`` moves
            as ``motion[i % len(motion)]``): ``[rigid, deform]`` trains on both kinds.
        camera_motion: :class:`SceneConfig`'s share of the camera's path (0: a still camera, so the room's points
            stand still and only objects move); or a list, taken in turn after the motions (scene ``i`` has
            ``camera_motion[(i // len(motion)) % len(camera_motion)]``): ``[1.0, 0.0]`` gives each motion with a
            moving and a still camera.
        oversample: rendered tracks per kept track.
        keep_in_memory: keep each sample once rendered (scenes are deterministic: the same sample either way).
            Rendering costs ~0.25 s per 112-pixel, 8-frame scene, more than a tiny model's training step; kept,
            each epoch after the first reads memory (~1.3 MB per such scene, per dataloader worker).
        **scene_kwargs: other :class:`SceneConfig` fields (``num_objects``, ``camera``, ``background``, ...).
    """

    def __init__(self, num_scenes: int, num_frames: int = 8, height: int = 112, width: int = 112,
                 num_tracks: int = 64, seed: int = 0, motion: str | list[str] = "rigid", oversample: int = 4,
                 keep_in_memory: bool = False, camera_motion: float | list[float] = 1.0,
                 **scene_kwargs: Any) -> None:
        if num_tracks < 1 or oversample < 1:
            raise ValueError(f"num_tracks and oversample must be >= 1, got {num_tracks}, {oversample}")
        motions = [motion] if isinstance(motion, str) else list(motion)
        if not motions:
            raise ValueError("motion: expected a motion or a non-empty list of motions, got []")
        cfg = SceneConfig(num_frames=num_frames, height=height, width=width, motion=motions[0],
                          num_tracks=num_tracks * oversample, **scene_kwargs)
        travels = [float(camera_motion)] if isinstance(camera_motion, (int, float)) else \
            [float(c) for c in camera_motion]
        if not travels:
            raise ValueError("camera_motion: expected a number or a non-empty list of numbers, got []")
        for other in motions[1:]:
            dataclasses.replace(cfg, motion=other)  # validates it (SceneConfig checks its fields)
        for travel in travels:
            dataclasses.replace(cfg, camera_motion=travel)
        self.scenes = SyntheticScenes(num_scenes, cfg, seed=seed)
        self.motions, self.camera_motions = motions, travels
        self.num_tracks = int(num_tracks)
        self._kept: dict[int, dict[str, Any]] | None = {} if keep_in_memory else None

    def __len__(self) -> int:
        return len(self.scenes)

    def __getitem__(self, index: int) -> dict[str, Any]:
        if self._kept is None:
            return self._render(index)
        index = index + len(self) if index < 0 else index
        if index not in self._kept:
            self._kept[index] = self._render(index)
        return dict(self._kept[index])  # a new dict: a caller's edits to it do not reach the kept one

    def _render(self, index: int) -> dict[str, Any]:
        cfg = self.scenes.config(index)
        if len(self.motions) > 1:
            cfg = dataclasses.replace(cfg, motion=self.motions[index % len(self.motions)])
        travel = self.camera_motions[(index // len(self.motions)) % len(self.camera_motions)]
        if travel != cfg.camera_motion:
            cfg = dataclasses.replace(cfg, camera_motion=travel)
        scene = render_scene(cfg)
        visible = scene["track_visibility"].numpy()
        tracks = scene["tracks"].numpy()
        # Camera-frame depth of every track point: valid where in front of the camera.
        ext = scene["extrinsics"].double()
        pts = scene["track_points_world"].double()
        z = (torch.einsum("sij,snj->sni", ext[:, :, :3], pts) + ext[:, None, :, 3])[..., 2].numpy()
        rng = np.random.default_rng([cfg.seed, 1])  # the scene's own seed: same choice in any worker
        cand = rng.permutation(np.flatnonzero(visible.any(axis=0)))[: self.num_tracks]
        tracks, visible, front = tracks[:, cand], visible[:, cand], z[:, cand] > 1e-9
        queries = _gather_queries(tracks, _first_visible(visible))
        tracks, visible, valid, queries = _pad_tracks(self.num_tracks, tracks, visible, queries)
        valid[:, : len(cand)] &= front
        tracks = np.where(valid[..., None], tracks, 0.0)
        return _sample(scene["images"].contiguous(), tracks, visible, valid, queries, f"synthetic_{cfg.seed}")

