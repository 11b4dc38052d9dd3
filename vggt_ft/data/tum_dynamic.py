"""TUM RGB-D dynamic sequences (Freiburg 3 ``sitting_*`` / ``walking_*``) as an evaluation dataset, and the
TUM-format reading shared with :mod:`~vggt_ft.data.bonn`.

Layout of a sequence folder (as released, e.g. ``rgbd_dataset_freiburg3_walking_xyz/``): ``rgb/`` and ``depth/``
PNGs, ``rgb.txt`` and ``depth.txt`` (``timestamp filename`` per line), ``groundtruth.txt``
(``timestamp tx ty tz qx qy qz qw``).

Facts used (TUM RGB-D "File Formats" page, cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats, and TUM's
``associate.py`` as quoted in MonST3R ``datasets_preprocess/prepare_tum.py``):

- text files: lines starting with ``#`` are comments; fields are separated by spaces (``associate.py`` also turns
  commas and tabs into spaces, and so does this reader);
- ground truth: ``tx ty tz`` is the position and ``qx qy qz qw`` (unit quaternion, scalar last) the orientation of
  the colour camera's optical centre in the motion-capture world, i.e. world-from-camera of the OpenCV optical
  frame (TUM's own point-cloud tools use ``X = (u - cx) Z / fx``, ``Y = (v - cy) Z / fy`` with it); inverted here
  to camera-from-world;
- depth: 16-bit PNG, registered 1:1 to the colour image, ``value / 5000`` metres, 0 = no data;
- association (``associate.py``): the candidate pairs are those with ``|a - (b + offset)| < max_difference``
  (strictly; 0.02 s by default), taken greedily in order of increasing difference (ties: smaller ``a``, then
  smaller ``b``), each timestamp used at most once. Reimplemented by :func:`associate`;
- Freiburg 3 intrinsics (same page): ``fx 535.4, fy 539.2, cx 320.1, cy 247.6`` with zero distortion (the fr3
  images are already undistorted). They come from OpenCV/ROS calibration, whose integer coordinates are pixel
  centres (the page's uncalibrated ROS default is ``cx 319.5, cy 239.5``, the 640 x 480 centre in that
  convention): used without a half-pixel shift. Freiburg 1 / 2 sequences have other intrinsics and distorted
  images: they are refused with the fr3 defaults.

Frames follow MonST3R's TUM-dynamics pose evaluation (``datasets_preprocess/prepare_tum.py``, used by CUT3R too):
the rgb frames associated with a ground-truth pose, then every 3rd of them, 90 frames (``start=0, stride=3,
num_frames=90``). Depth comes from the rgb-to-depth association; a selected frame without a depth match has no
valid depth (``missing_depth="invalid"``) or is an error (``"error"``).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from ..cameras import quat_to_mat
from ..images import read_image_file, read_rgb
from .roots import require_root
from .sequences import eval_item, frame_windows, pick_frames
from .transforms import reference_target_hw, views_to_scene

__all__ = [
    "TUM_DYNAMIC_SEQUENCES", "TUM_FR3_INTRINSICS", "TumDynamicScenes", "TumSequence", "associate", "invert_pose",
    "read_tum_depth", "read_tum_list", "read_tum_sequence", "tum_pose_matrix",
]

# The eight Freiburg 3 dynamic-object sequences MonST3R downloads for its TUM-dynamics evaluation
# (data/download_tum_dynamics.sh).
TUM_DYNAMIC_SEQUENCES = tuple(
    f"rgbd_dataset_freiburg3_{kind}_{motion}"
    for kind in ("sitting", "walking") for motion in ("static", "xyz", "halfsphere", "rpy")
)
TUM_FR3_INTRINSICS = (535.4, 539.2, 320.1, 247.6)  # fx, fy, cx, cy in pixels
TUM_DEPTH_SCALE = 5000.0


@dataclass
class TumList:
    """One TUM-format text file: ``timestamps [N]`` float64 seconds, ``fields`` (the rest of each line, as
    strings) and ``lines`` (1-based line numbers, for errors)."""

    path: Path
    timestamps: np.ndarray
    fields: list[list[str]]
    lines: list[int]


def read_tum_list(path: str | os.PathLike, num_fields: int, increasing: bool = False) -> TumList:
    """Read ``rgb.txt`` / ``depth.txt`` (``num_fields=1``) or ``groundtruth.txt`` (``num_fields=7``).

    Timestamps must be distinct (the association pairs timestamps; a repeated one is ambiguous), and strictly
    increasing when ``increasing`` (the file then defines the frame order).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"TUM-format list not found: {path}")
    stamps, rows, numbers = [], [], []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        line = line.replace(",", " ").replace("\t", " ").strip()
        if not line or line.startswith("#"):
            continue
        values = line.split()
        try:
            if len(values) != 1 + num_fields:
                raise ValueError
            stamps.append(float(values[0]))
        except ValueError:
            expected = "timestamp filename" if num_fields == 1 else "timestamp tx ty tz qx qy qz qw"
            raise ValueError(f"{path}:{number}: expected '{expected}' ({1 + num_fields} fields), "
                             f"got {line!r}") from None
        rows.append(values[1:])
        numbers.append(number)
    if not stamps:
        raise ValueError(f"{path}: no entries (only comments or blank lines)")
    timestamps = np.array(stamps, dtype=np.float64)
    order = np.argsort(timestamps, kind="stable")
    same = np.flatnonzero(np.diff(timestamps[order]) == 0)
    if len(same):
        a, b = order[same[0]], order[same[0] + 1]
        raise ValueError(f"{path}: lines {numbers[a]} and {numbers[b]} have the same timestamp {stamps[a]!r}: "
                         "the association by timestamp would be ambiguous")
    if increasing and (np.diff(timestamps) < 0).any():
        i = int(np.flatnonzero(np.diff(timestamps) < 0)[0])
        raise ValueError(f"{path}:{numbers[i + 1]}: timestamp {stamps[i + 1]!r} is earlier than the line before "
                         f"({stamps[i]!r}); expected increasing timestamps")
    return TumList(path, timestamps, rows, numbers)


def associate(first: Sequence[float], second: Sequence[float], max_difference: float = 0.02,
              offset: float = 0.0) -> list[tuple[int, int]]:
    """TUM ``associate.py``'s rule on two timestamp lists: candidate pairs ``(i, j)`` with
    ``|first[i] - (second[j] + offset)| < max_difference``, accepted greedily by increasing difference (ties by
    ``first[i]``, then ``second[j]``) while neither is taken. Returns the pairs ``(i, j)`` sorted by ``i``."""
    a = np.asarray(first, dtype=np.float64).reshape(-1)
    b_raw = np.asarray(second, dtype=np.float64).reshape(-1)
    b = b_raw + offset
    if not max_difference > 0:
        raise ValueError(f"max_difference must be positive, got {max_difference!r}")
    order = np.argsort(b, kind="stable")
    sorted_b = b[order]
    # Candidates of each a lie in a contiguous run of the sorted b; the window is widened by a little and the
    # exact test below decides, so the result is the same as testing every pair.
    pad = max_difference * (1 + 1e-9) + 1e-12
    lo = np.searchsorted(sorted_b, a - pad, side="left")
    hi = np.searchsorted(sorted_b, a + pad, side="right")
    rows = np.repeat(np.arange(len(a)), hi - lo)
    cols = order[np.concatenate([np.arange(s, e) for s, e in zip(lo, hi)]) if len(a) else np.zeros(0, int)]
    cols = cols.astype(np.int64)
    diff = np.abs(a[rows] - b[cols])
    keep = diff < max_difference
    rows, cols, diff = rows[keep], cols[keep], diff[keep]
    # associate.py sorts (diff, a, b) tuples: the same keys, in that priority.
    ranked = np.lexsort((b_raw[cols], a[rows], diff))
    used_a, used_b, pairs = set(), set(), []
    for k in ranked:
        i, j = int(rows[k]), int(cols[k])
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    return sorted(pairs)


def tum_pose_matrix(values: Sequence[float], where: str = "pose") -> np.ndarray:
    """``[4, 4]`` float64 matrix of a TUM pose ``tx ty tz qx qy qz qw``; the quaternion must be unit (to 1e-2:
    the files print four decimals), it is then normalised."""
    values = np.asarray(values, dtype=np.float64)
    if values.shape != (7,) or not np.isfinite(values).all():
        raise ValueError(f"{where}: expected 7 finite numbers tx ty tz qx qy qz qw, got {values.tolist()}")
    norm = float(np.linalg.norm(values[3:]))
    if abs(norm - 1.0) > 1e-2:
        raise ValueError(f"{where}: quaternion qx qy qz qw = {values[3:].tolist()} has norm {norm:.4f}, expected 1")
    pose = np.eye(4)
    pose[:3, :3] = quat_to_mat(torch.from_numpy(values[3:] / norm)).numpy()
    pose[:3, 3] = values[:3]
    return pose


def invert_pose(pose: np.ndarray) -> np.ndarray:
    """``[3, 4]`` inverse of a rigid ``[R | t]`` (``[3, 4]`` or ``[4, 4]``): ``[R^T | -R^T t]``."""
    R, t = pose[:3, :3], pose[:3, 3]
    return np.concatenate([R.T, (-R.T @ t)[:, None]], axis=1)


def read_tum_depth(path: str | os.PathLike, scale: float = TUM_DEPTH_SCALE) -> np.ndarray:
    """A TUM-format depth PNG as ``[H, W]`` float32 metres (``value / scale``, 0 = no data)."""
    raw = read_image_file(path, cv2.IMREAD_UNCHANGED)
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise ValueError(f"{path}: expected a single-channel 16-bit depth PNG (value / {scale:g} = metres), got "
                         f"{raw.dtype} {list(raw.shape)}")
    return raw.astype(np.float32) / np.float32(scale)


@dataclass
class TumSequence:
    """A TUM-format sequence folder, associated: per rgb frame (``rgb.txt`` order) its file, the matched depth
    file (or ``None``) and the matched ground-truth row ``tx ty tz qx qy qz qw`` (or ``None``)."""

    folder: Path
    rgb: TumList
    rgb_files: list[Path]
    depth_files: list[Path | None] = field(default_factory=list)
    poses: list[np.ndarray | None] = field(default_factory=list)
    pose_lines: list[int | None] = field(default_factory=list)

    @property
    def name(self) -> str:
        return self.folder.name

    def where(self, i: int) -> str:
        return f"{self.rgb.path}:{self.rgb.lines[i]} ({self.rgb_files[i].name}, t={self.rgb.timestamps[i]:.6f})"


def read_tum_sequence(folder: str | os.PathLike, max_difference: float = 0.02) -> TumSequence:
    """Read and associate ``rgb.txt``, ``depth.txt`` and ``groundtruth.txt`` of a sequence folder."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"TUM-format sequence folder not found: {folder}")
    rgb = read_tum_list(folder / "rgb.txt", 1, increasing=True)
    depth = read_tum_list(folder / "depth.txt", 1)
    truth = read_tum_list(folder / "groundtruth.txt", 7)
    seq = TumSequence(folder, rgb, [folder / row[0] for row in rgb.fields])
    n = len(rgb.timestamps)
    seq.depth_files, seq.poses, seq.pose_lines = [None] * n, [None] * n, [None] * n
    for i, j in associate(rgb.timestamps, depth.timestamps, max_difference):
        seq.depth_files[i] = folder / depth.fields[j][0]
    for i, j in associate(rgb.timestamps, truth.timestamps, max_difference):
        where = f"{truth.path}:{truth.lines[j]}"
        try:
            values = [float(v) for v in truth.fields[j]]
        except ValueError:
            raise ValueError(f"{where}: expected numbers tx ty tz qx qy qz qw, got {truth.fields[j]}") from None
        seq.poses[i] = tum_pose_matrix(values, where)
        seq.pose_lines[i] = truth.lines[j]
    return seq


class _TumFormatScenes(Dataset):
    """Shared by :class:`TumDynamicScenes` and :class:`~vggt_ft.data.bonn.BonnScenes`: association, frame
    windows, loading. Subclasses set ``dataset`` (for messages), ``window_over_posed`` and may override
    :meth:`world_from_camera` and :meth:`load_image_depth`."""

    takes_frame_count = True  # items may be (index, num_frames): see SceneDataModule
    data_roots = {"root": "root"}  # filled by vggt-ft from --data.root (vggt_ft.data.roots)
    dataset = "TUM"
    window_over_posed = True  # the window counts rgb frames with a pose (else every rgb frame)

    def __init__(self, root, sequences, start, num_frames, stride, chunk, out_hw, long_side,
                 centre_principal_point, intrinsics, depth_scale, max_difference, missing_depth) -> None:
        if missing_depth not in ("invalid", "error"):
            raise ValueError(f"{type(self).__name__} missing_depth must be 'invalid' or 'error', got {missing_depth!r}")
        if len(intrinsics) != 4 or not all(np.isfinite(intrinsics)) or min(intrinsics[0], intrinsics[1]) <= 0:
            raise ValueError(f"{type(self).__name__} intrinsics must be (fx, fy, cx, cy) with positive focal "
                             f"lengths, got {tuple(intrinsics)}")
        if not depth_scale > 0:
            raise ValueError(f"{type(self).__name__} depth_scale must be positive, got {depth_scale!r}")
        self.root = require_root(root, type(self).__name__, "root")
        if not self.root.is_dir():
            raise FileNotFoundError(f"{self.dataset} root folder not found: {self.root}")
        if isinstance(sequences, str):
            sequences = [sequences]
        if not sequences:
            raise ValueError(f"{type(self).__name__} needs at least one sequence")
        fx, fy, cx, cy = (float(v) for v in intrinsics)
        self.K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        self.out_hw, self.long_side = out_hw, int(long_side)
        self.centre_principal_point, self.depth_scale = centre_principal_point, float(depth_scale)
        self.epoch, self.chunked = 0, chunk is not None
        self.sequences: list[TumSequence] = []
        self.items: list[tuple[int, list[int]]] = []  # (sequence index, rgb frame indices)
        for name in sequences:
            seq = read_tum_sequence(self.root / name, max_difference)
            frames = list(range(len(seq.rgb_files)))
            if self.window_over_posed:
                frames = [i for i in frames if seq.poses[i] is not None]
                if not frames:
                    raise ValueError(f"{seq.folder}: no rgb frame has a ground-truth pose within "
                                     f"{max_difference} s (groundtruth.txt against rgb.txt)")
            where = f"{self.dataset} sequence {seq.name} ({'posed ' if self.window_over_posed else ''}rgb frames)"
            index = len(self.sequences)
            for window in frame_windows(len(frames), start, num_frames, stride, chunk, where):
                window = [frames[p] for p in window]
                for i in window:  # every selected frame is checked now, not at the first epoch's end
                    self._check_frame(seq, i, max_difference, missing_depth)
                self.items.append((index, window))
            self.sequences.append(seq)

    def _check_frame(self, seq: TumSequence, i: int, max_difference: float, missing_depth: str) -> None:
        if seq.poses[i] is None:
            raise ValueError(f"{seq.where(i)}: no ground-truth pose within {max_difference} s in "
                             f"{seq.folder / 'groundtruth.txt'}")
        if not seq.rgb_files[i].is_file():
            raise FileNotFoundError(f"{seq.where(i)}: image file not found: {seq.rgb_files[i]}")
        depth = seq.depth_files[i]
        if depth is None and missing_depth == "error":
            raise ValueError(f"{seq.where(i)}: no depth image within {max_difference} s in "
                             f"{seq.folder / 'depth.txt'} (missing_depth='invalid' keeps the frame without depth)")
        if depth is not None and not depth.is_file():
            raise FileNotFoundError(f"{seq.where(i)}: depth file not found: {depth}")

    def __len__(self) -> int:
        return len(self.items)

    def set_epoch(self, epoch: int) -> None:
        """Kept for the training loop's protocol: evaluation frames do not change with the epoch."""
        self.epoch = int(epoch)

    def world_from_camera(self, pose: np.ndarray) -> np.ndarray:
        """``[4, 4]`` world-from-camera of a ground-truth row's matrix (TUM: the row is the camera's pose)."""
        return pose

    def load_image_depth(self, seq: TumSequence, i: int) -> tuple[np.ndarray, np.ndarray | None]:
        """``(image [H, W, 3] float32, depth [H, W] float32 metres or None)`` of rgb frame ``i``."""
        image = read_rgb(seq.rgb_files[i])
        depth = None
        if seq.depth_files[i] is not None:
            depth = read_tum_depth(seq.depth_files[i], self.depth_scale)
            if depth.shape != image.shape[:2]:
                raise ValueError(f"{seq.depth_files[i]}: depth is {depth.shape[1]}x{depth.shape[0]}, the image "
                                 f"{seq.rgb_files[i]} is {image.shape[1]}x{image.shape[0]} (expected registered "
                                 "depth of the image's size)")
        return image, depth

    def load_view(self, seq: TumSequence, i: int) -> dict:
        """One frame at full resolution: ``image [3, H, W]``, ``intrinsics``, ``extrinsics`` (camera-from-world)
        and ``depth [H, W]`` (absent without a depth match)."""
        image, depth = self.load_image_depth(seq, i)
        view = {"image": torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1),
                "intrinsics": torch.from_numpy(self.K.copy()),
                "extrinsics": torch.from_numpy(invert_pose(self.world_from_camera(seq.poses[i])))}
        if depth is not None:
            view["depth"] = torch.from_numpy(depth)
        return view

    def __getitem__(self, item) -> dict:
        index, num_frames = eval_item(item)
        if not 0 <= index < len(self):
            raise IndexError(f"item {index} out of range for {len(self)} {self.dataset} items")
        seq_index, frames = self.items[index]
        frames = pick_frames(frames, num_frames)
        seq = self.sequences[seq_index]
        views = [self.load_view(seq, i) for i in frames]
        out_hw = self.out_hw or reference_target_hw(*views[0]["image"].shape[1:], long_side=self.long_side)
        scene = views_to_scene(views, out_hw, self.centre_principal_point)
        scene["frame_indices"] = torch.tensor(frames, dtype=torch.int64)
        scene["name"] = f"{seq.name}_{frames[0]:05d}" if self.chunked else seq.name
        return scene


class TumDynamicScenes(_TumFormatScenes):
    """TUM RGB-D sequences (by default the eight Freiburg 3 dynamic ones) as evaluation scenes.

    Args:
        root: the folder holding the sequence folders; from a recipe, ``--data.root``.
        sequences: sequence folder names (default: :data:`TUM_DYNAMIC_SEQUENCES`).
        start, num_frames, stride: positions ``start + i * stride`` among the rgb frames that have a ground-truth
            pose (``num_frames`` of them, or to the end when ``None``). Default: MonST3R's 90 frames at stride 3.
        chunk: split each sequence's frames into items of this many consecutive selected frames.
        out_hw: fixed output ``(H, W)``; by default the reference size rule with ``long_side`` (378 x 518).
        long_side: long output side when ``out_hw`` is not given (a multiple of 14).
        centre_principal_point: the reference's crop around the principal point rather than scale-and-centre-crop.
        intrinsics: ``(fx, fy, cx, cy)`` pixels, integer coordinates at pixel centres (default: Freiburg 3).
        depth_scale: depth PNG units per metre.
        max_difference: association radius in seconds (rgb to depth, rgb to ground truth).
        missing_depth: a selected frame with no depth within ``max_difference``: ``"invalid"`` (its depth is all
            invalid) or ``"error"``.

    Items: ``index`` or ``(index, num_frames)`` (that many of the item's frames, evenly spaced). Returns float32
    ``images [S, 3, H, W]``, ``depth [S, H, W]`` metres (0 invalid), ``valid [S, H, W]`` bool, ``world_points`` /
    ``cam_points [S, H, W, 3]`` (0 where invalid), ``extrinsics [S, 3, 4]`` OpenCV camera-from-world (the
    motion-capture world), ``intrinsics [S, 3, 3]``, ``frame_indices [S]`` int64 (0-based lines of ``rgb.txt``,
    comments skipped) and ``name`` (the sequence folder, ``<folder>_<first frame>`` when chunked).
    """

    dataset = "TUM"
    window_over_posed = True

    def __init__(
        self,
        root: str | os.PathLike | None = None,
        sequences: Sequence[str] = TUM_DYNAMIC_SEQUENCES,
        start: int = 0,
        num_frames: int | None = 90,
        stride: int = 3,
        chunk: int | None = None,
        out_hw: Sequence[int] | None = None,
        long_side: int = 518,
        centre_principal_point: bool = True,
        intrinsics: Sequence[float] = TUM_FR3_INTRINSICS,
        depth_scale: float = TUM_DEPTH_SCALE,
        max_difference: float = 0.02,
        missing_depth: Literal["invalid", "error"] = "invalid",
    ) -> None:
        names = [sequences] if isinstance(sequences, str) else list(sequences)
        if tuple(float(v) for v in intrinsics) == TUM_FR3_INTRINSICS:
            for name in names:
                if "freiburg1" in name or "freiburg2" in name:
                    raise ValueError(f"TUM sequence {name!r} is not a Freiburg 3 recording, but intrinsics are "
                                     f"the Freiburg 3 ones {TUM_FR3_INTRINSICS}; fr1 / fr2 images also carry lens "
                                     "distortion: set intrinsics (and undistort the images) for that camera")
        super().__init__(root, names, start, num_frames, stride, chunk, out_hw, long_side, centre_principal_point,
                         intrinsics, depth_scale, max_difference, missing_depth)
