"""What comes in and goes out of ``vggt-ft predict`` for tracking: videos with query grids in, tracks drawn on the
frames (MP4 via OpenCV) and ``.npz`` files out.

- :class:`VideoQueries`: a video file or a folder of frames, with a grid of query points on one frame.
- :class:`TrackWriter`: a Lightning prediction writer; per video ``<name>.npz`` and ``<name>.mp4``.
- :func:`draw_tracks`, :func:`compare_tracks`: the drawing (videos go out through :func:`vggt_ft.io.write_mp4`).

Pixels follow the toolkit's convention (``(x, y)``, pixel centres at integers); frames are RGB.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from lightning.pytorch.callbacks import BasePredictionWriter
from torch.utils.data import Dataset

from vggt_ft.errors import InputError, first_line
from vggt_ft.images import read_image_file
from vggt_ft.io import predictions_dir, save_npz_atomic, write_mp4
from vggt_ft.loggers import to_uint8
from vggt_ft.scene_outputs import OutputNames, scene_names

__all__ = ["MAX_QUERIES", "TrackWriter", "VideoQueries", "check_queries_in_frame", "compare_tracks", "draw_tracks",
           "grid_queries", "read_queries", "read_video", "track_colors", "write_mp4"]

_IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
_GT, _PRED = (40, 220, 40), (235, 40, 40)  # RGB
# Visible above this where no threshold is given (even odds); TrackingTask passes its own, what its metrics count.
OVERLAY_VISIBILITY_THRESHOLD = 0.5
# Queries per video, by default: a 100 x 100 grid. The tracker's memory grows with them (its correlation volumes are
# per query and frame), and a file of a million rows would ask for tens of GB.
MAX_QUERIES = 10_000


# ----------------------------------------------------------------------------------------------------- drawing


def track_colors(num_tracks: int) -> np.ndarray:
    """``[N, 3]`` uint8 RGB: one hue per track, spread around the colour wheel."""
    hue = (np.arange(num_tracks) * 180 // max(num_tracks, 1)).astype(np.uint8)
    hsv = np.stack([hue, np.full_like(hue, 230), np.full_like(hue, 255)], axis=-1)[None]
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0]


def _as_uint8_frames(frames: np.ndarray | torch.Tensor) -> np.ndarray:
    """``[T, 3, H, W]`` / ``[T, H, W, 3]`` float in [0, 1] or uint8 -> ``[T, H, W, 3]`` uint8 RGB."""
    if isinstance(frames, torch.Tensor):
        frames = frames.detach().float().cpu().numpy()
    frames = np.asarray(frames)
    if frames.dtype == np.uint8:
        return frames if frames.shape[-1] == 3 else frames.transpose(0, 2, 3, 1)
    return np.stack([to_uint8(f) for f in frames])


def _pt(xy: np.ndarray, scale: float) -> tuple[int, int]:
    # Pixel centre (x, y) -> the centre of the scaled pixel block, rounded for OpenCV.
    return int(round((xy[0] + 0.5) * scale - 0.5)), int(round((xy[1] + 0.5) * scale - 0.5))


def _canvas(frame: np.ndarray, scale: float) -> np.ndarray:
    """A new ``[H * scale, W * scale, 3]`` uint8 image of ``frame`` to draw on: never the caller's array."""
    if scale != 1.0:
        return cv2.resize(frame, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)  # a new array
    return frame.copy()


def _visible(visibility, threshold: float) -> np.ndarray:
    """``[T, N]`` bool: as given, or probabilities above ``threshold``."""
    visibility = np.asarray(visibility)
    return visibility if visibility.dtype == bool else visibility > threshold


def draw_tracks(frames: np.ndarray | torch.Tensor, tracks: np.ndarray, visibility: np.ndarray | None = None,
                trail: int = 8, scale: float = 1.0, radius: int = 3,
                visibility_threshold: float = OVERLAY_VISIBILITY_THRESHOLD) -> np.ndarray:
    """Tracks drawn on every frame: the last ``trail`` positions as a line, the current one as a dot
    (filled where visible, a ring where occluded).

    Args:
        frames: ``[T, 3, H, W]`` float in [0, 1] or ``[T, H, W, 3]`` uint8 RGB.
        tracks: ``[T, N, 2]`` pixels; visibility: ``[T, N]`` bool or probabilities, visible where
            ``> visibility_threshold`` (pass the task's, as :class:`TrackWriter` does: what its metrics count).
        scale: upscale factor of the output (small frames are hard to read).

    Returns:
        ``[T, H * scale, W * scale, 3]`` uint8 RGB.
    """
    frames = _as_uint8_frames(frames)
    tracks = np.asarray(tracks, dtype=np.float64)
    T, N = tracks.shape[:2]
    if frames.shape[0] != T:
        raise ValueError(f"tracks: expected [T={frames.shape[0]}, N, 2] for {frames.shape[0]} frames, got "
                         f"{tracks.shape}")
    vis = np.ones((T, N), bool) if visibility is None else _visible(visibility, visibility_threshold)
    colors = [tuple(int(c) for c in rgb) for rgb in track_colors(N)]
    out = []
    for t in range(T):
        img = _canvas(frames[t], scale)
        for n in range(N):
            if not np.isfinite(tracks[t, n]).all():
                continue
            for s in range(max(0, t - trail), t):
                if vis[s, n] and vis[s + 1, n]:
                    cv2.line(img, _pt(tracks[s, n], scale), _pt(tracks[s + 1, n], scale), colors[n], 1, cv2.LINE_AA)
            cv2.circle(img, _pt(tracks[t, n], scale), radius, colors[n], -1 if vis[t, n] else 1, cv2.LINE_AA)
        out.append(img)
    return np.stack(out)


def compare_tracks(frames: np.ndarray | torch.Tensor, pred: np.ndarray, gt: np.ndarray, gt_visible: np.ndarray,
                   pred_visible: np.ndarray | None = None, num_frames: int = 4, scale: float = 1.0,
                   visibility_threshold: float = OVERLAY_VISIBILITY_THRESHOLD) -> np.ndarray:
    """Predicted (red) vs ground-truth (green) positions on ``num_frames`` evenly spaced frames, side by side.

    A grey line joins each visible ground-truth point to its prediction; predictions judged occluded are rings.
    ``frames`` as :func:`draw_tracks`, ``pred`` / ``gt`` ``[T, N, 2]`` pixels, ``gt_visible`` ``[T, N]`` bool,
    ``pred_visible`` as :func:`draw_tracks`'s ``visibility``. Returns ``[H * scale, k * W * scale, 3]`` uint8 RGB.
    """
    frames = _as_uint8_frames(frames)
    T = frames.shape[0]
    pv = np.ones(gt_visible.shape, bool) if pred_visible is None else _visible(pred_visible, visibility_threshold)
    tiles = []
    for t in np.unique(np.linspace(0, T - 1, min(num_frames, T)).round().astype(int)):
        img = _canvas(frames[t], scale)
        for n in np.flatnonzero(np.asarray(gt_visible[t]) > 0.5):
            g, p = _pt(gt[t, n], scale), _pt(pred[t, n], scale)
            cv2.line(img, g, p, (160, 160, 160), 1, cv2.LINE_AA)
            cv2.circle(img, g, 3, _GT, -1, cv2.LINE_AA)
            cv2.circle(img, p, 2, _PRED, -1 if pv[t, n] else 1, cv2.LINE_AA)
        tiles.append(img)
    return np.concatenate(tiles, axis=1)


# ------------------------------------------------------------------------------------------------------ inputs


def read_video(path: str | os.PathLike, max_frames: int | None = None) -> np.ndarray:
    """``[T, H, W, 3]`` uint8 RGB frames of a video file (OpenCV) or a folder of images (sorted by name)."""
    path = Path(path)
    frames = []
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in _IMAGE_EXTS)
        if not files:
            raise FileNotFoundError(f"{path}: no image files ({', '.join(_IMAGE_EXTS)})")
        for f in files[:max_frames]:
            frames.append(cv2.cvtColor(read_image_file(f, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB))
    elif path.is_file():
        cap = cv2.VideoCapture(str(path))
        while max_frames is None or len(frames) < max_frames:
            ok, img = cap.read()
            if not ok:
                break
            frames.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
        cap.release()
        if not frames:
            raise ValueError(f"{path}: OpenCV read no frame from this video")
    else:
        raise FileNotFoundError(f"video not found: {path} (expected a video file or a folder of frames)")
    if len({f.shape for f in frames}) > 1:
        raise ValueError(f"{path}: frames differ in size")
    return np.stack(frames)


def grid_queries(grid_size: int, image_hw: tuple[int, int], frame: int = 0) -> torch.Tensor:
    """``[grid_size**2, 3]`` queries ``(t, x, y)``: the centres of a ``grid_size x grid_size`` grid of cells."""
    H, W = image_hw
    centres = lambda n: (torch.arange(grid_size, dtype=torch.float32) + 0.5) * n / grid_size - 0.5  # noqa: E731
    ys, xs = torch.meshgrid(centres(H), centres(W), indexing="ij")
    t = torch.full_like(xs, float(frame))
    return torch.stack([t, xs, ys], dim=-1).reshape(-1, 3)


def read_queries(path: str | os.PathLike, max_queries: int = MAX_QUERIES) -> np.ndarray:
    """``[N, 3]`` float64 query rows ``(t, x, y)`` from a file: ``t`` a frame index (0 = the first frame read),
    ``x, y`` pixels of the original video (pixel centres at integers).

    ``.npy``: a numeric ``[N, 3]`` array (never unpickled). ``.txt`` / ``.csv`` (or any other suffix): UTF-8 text,
    one ``t x y`` row per line, separated by spaces, tabs or commas; blank lines and lines starting with ``#`` are
    skipped, and a first line ``t,x,y`` (a CSV header) is allowed. More than ``max_queries`` rows is an
    :class:`~vggt_ft.errors.InputError`, raised without reading the rest.
    """
    return _read_queries(path, max_queries)[0]


def _read_queries(path: str | os.PathLike, max_queries: int) -> tuple[np.ndarray, list[int] | None]:
    """:func:`read_queries`' rows and, for a text file, each row's line number (for messages)."""
    path = Path(path)
    limit = _check_max_queries(max_queries)
    lines = None
    if not path.is_file():
        raise FileNotFoundError(f"queries file not found: {path} (expected .npy [N, 3] or text rows 't x y')")
    if path.suffix.lower() == ".npy":
        try:
            # Memory-mapped: the shape is checked against the limit before the rows are read.
            rows = np.load(path, mmap_mode="r", allow_pickle=False)
        except (ValueError, OSError, EOFError) as err:
            raise InputError(f"{path}: not a numeric .npy array of queries [N, 3] (t, x, y): {first_line(err)}") \
                from None
        if rows.dtype.kind not in "biuf":
            raise InputError(f"{path}: expected a numeric .npy array of queries [N, 3] (t, x, y), got dtype "
                             f"{rows.dtype}")
        if rows.ndim != 2 or rows.shape[1] != 3 or len(rows) == 0:
            raise InputError(f"{path}: expected queries [N >= 1, 3] as (t, x, y), got shape {rows.shape}")
        if len(rows) > limit:
            raise InputError(f"{path}: {len(rows)} queries, more than max_queries = {limit} per video")
    else:
        parsed, lines = [], []
        with open(path, "rb") as f:
            for number, raw in enumerate(f, start=1):
                try:
                    line = raw.decode("utf-8")
                except UnicodeDecodeError:
                    raise InputError(f"{path}:{number}: not UTF-8 text (expected 't x y' rows, or a .npy [N, 3])") \
                        from None
                fields = line.replace(",", " ").split()
                if not fields or fields[0].startswith("#") or (not parsed and fields == ["t", "x", "y"]):
                    continue
                try:
                    values = [float(v) for v in fields]
                except ValueError:
                    values = []
                if len(values) != 3:
                    raise InputError(f"{path}:{number}: expected a row 't x y' (frame index, x and y pixels), got "
                                     f"{line.strip()[:80]!r}")
                if len(parsed) == limit:
                    raise InputError(f"{path}:{number}: more than max_queries = {limit} queries per video")
                parsed.append(values)
                lines.append(number)
        rows = np.asarray(parsed, dtype=np.float64).reshape(-1, 3)
    rows = np.asarray(rows, dtype=np.float64)
    if rows.ndim != 2 or rows.shape[1] != 3 or len(rows) == 0:
        raise InputError(f"{path}: expected queries [N >= 1, 3] as (t, x, y), got shape {rows.shape}")
    if not np.isfinite(rows).all() or (rows[:, 0] != np.round(rows[:, 0])).any():
        raise InputError(f"{path}: query rows must be finite and t a whole frame index")
    return rows, lines


def _check_max_queries(value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise InputError(f"max_queries must be an integer >= 1, got {value!r}")
    return int(value)


def check_queries_in_frame(rows: np.ndarray, image_hw: tuple[int, int], path, video,
                           lines: Sequence[int] | None = None) -> None:
    """An :class:`~vggt_ft.errors.InputError` for the first query row outside a ``video`` frame of ``image_hw``
    pixels, naming the queries file ``path``, the row (its line ``lines[i]`` in a text file, else its index) and
    the valid range: pixel centres at integers, so ``x`` in ``[-0.5, W - 0.5]`` and ``y`` in ``[-0.5, H - 0.5]``."""
    H, W = image_hw
    x, y = rows[:, 1], rows[:, 2]
    bad = np.flatnonzero((x < -0.5) | (x > W - 0.5) | (y < -0.5) | (y > H - 0.5))
    if bad.size:
        i = int(bad[0])
        where = f"{path}:{lines[i]}: query" if lines is not None else f"{path}: query row {i}"
        t, qx, qy = rows[i]
        raise InputError(f"{where} (t={int(t)}, x={qx:g}, y={qy:g}) is outside {video}'s {W} x {H} frames: x must "
                         f"be in [-0.5, {W - 0.5:g}] and y in [-0.5, {H - 0.5:g}] (pixels, centres at integers)")


class VideoQueries(Dataset):
    """Videos to track, with a grid of query points or the queries of a file: ``{"video": [T, 3, H, W] in
    [0, 1], "queries": [N, 3] (t, x, y) pixels of these frames, "video_size": [2] (H, W) of the file's frames,
    "name"}`` (the tracking sample's keys, without ground truth).

    Args:
        paths: a video file (anything OpenCV reads: .mp4, .avi, ...) or a folder of frames, or a list of them.
        grid_size: queries per side of a grid on frame ``query_frame`` (used without ``queries``).
        queries: a file of ``t x y`` rows (:func:`read_queries`), pixels of the original video, used for every
            path; the task's predictions come back in those pixels too (:class:`TrackWriter`).
        resize: ``(H, W)`` to resize the frames to (``None``: as read); the tracker's model resolution is
            applied inside the task, so this only bounds memory.
        max_frames: read at most this many frames.
        max_queries: the most queries per video (a file's rows or ``grid_size ** 2``), default
            :data:`MAX_QUERIES`: the tracker's memory grows with them (raise it if yours allows).

    ``name`` is the path relative to the folder holding all ``paths``, a file's without its suffix
    (:func:`~vggt_ft.scene_outputs.scene_names`); paths that would still write the same files (one video given
    twice) are an :class:`~vggt_ft.errors.OutputError` naming both. Query rows outside the frames (pixel centres at
    integers: ``x`` in ``[-0.5, W - 0.5]``, ``y`` in ``[-0.5, H - 0.5]``) or past the last frame are an
    :class:`~vggt_ft.errors.InputError` when the video is read, before its outputs are written.
    """

    def __init__(self, paths: str | Sequence[str], grid_size: int = 10, resize: Sequence[int] | None = None,
                 max_frames: int | None = None, query_frame: int = 0, queries: str | None = None,
                 max_queries: int = MAX_QUERIES) -> None:
        self.paths = [Path(paths)] if isinstance(paths, (str, os.PathLike)) else [Path(p) for p in paths]
        if not self.paths:
            raise InputError("paths: expected at least one video file or frames folder")
        if grid_size < 1:
            raise InputError(f"grid_size must be >= 1, got {grid_size}")
        self.max_queries = _check_max_queries(max_queries)
        if queries is None and grid_size ** 2 > self.max_queries:
            raise InputError(f"grid_size {grid_size} makes {grid_size ** 2} queries per video, more than max_queries "
                             f"= {self.max_queries}")
        self.grid_size, self.max_frames, self.query_frame = int(grid_size), max_frames, int(query_frame)
        self.resize = None if resize is None else (int(resize[0]), int(resize[1]))
        self.queries_path = None if queries is None else Path(queries)
        self.query_rows, self.query_lines = (None, None) if queries is None else _read_queries(queries,
                                                                                               self.max_queries)
        self.names = scene_names(self.paths)
        OutputNames().claim(self.names)  # refused now, not after the first videos are written

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, index: int) -> dict[str, Any]:
        path = self.paths[index]
        frames = read_video(path, self.max_frames)
        size = frames.shape[1:3]  # (H, W) of the file's frames: the queries file's and the outputs' pixels
        if not 0 <= self.query_frame < len(frames):
            raise ValueError(f"query_frame {self.query_frame} is outside {path}'s {len(frames)} frames")
        if self.resize is not None and frames.shape[1:3] != self.resize:
            h, w = self.resize
            shrink = h < frames.shape[1] or w < frames.shape[2]
            frames = np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
                               for f in frames])
        video = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float() / 255.0
        if self.query_rows is None:
            queries = grid_queries(self.grid_size, frames.shape[1:3], self.query_frame)
        else:
            bad = np.flatnonzero((self.query_rows[:, 0] < 0) | (self.query_rows[:, 0] >= len(frames)))
            if bad.size:
                raise InputError(f"{self.queries_path}: query {bad[0]} is on frame {int(self.query_rows[bad[0], 0])}, "
                                 f"outside {path}'s {len(frames)} frames")
            check_queries_in_frame(self.query_rows, size, self.queries_path, path, self.query_lines)
            scale = np.array([frames.shape[2] / size[1], frames.shape[1] / size[0]])
            # Pixel centres at integers: a resize by s maps x to (x + 0.5) s - 0.5.
            xy = (self.query_rows[:, 1:] + 0.5) * scale - 0.5
            queries = torch.from_numpy(np.concatenate([self.query_rows[:, :1], xy], axis=1)).float()
        return {"video": video, "queries": queries, "video_size": torch.tensor(size), "name": self.names[index]}


# ----------------------------------------------------------------------------------------------------- outputs


class TrackWriter(BasePredictionWriter):
    """Writes each predicted video as ``<out_dir>/<name>.npz`` (``tracks [T, N, 2]`` pixels (x, y),
    ``visibility [T, N]`` probabilities, ``queries [N, 3]`` (t, x, y), plus ``gt_tracks`` / ``gt_visibility`` when
    the batch has ground truth; with a ``video_size`` ``[2]`` (H, W) in the batch, as :class:`VideoQueries`
    gives, tracks and queries are in pixels of that original video and ``video_size`` is saved)
    and ``<out_dir>/<name>.mp4`` (the tracks drawn on the frames). ``<name>`` is the video's name as
    :func:`~vggt_ft.scene_outputs.safe_name` writes it; two videos of one run that would write the same files are
    an :class:`~vggt_ft.errors.OutputError` naming both (:class:`~vggt_ft.scene_outputs.OutputNames`), before
    either's batch is written.

    Args:
        out_dir: output folder.
        fps: frame rate of the MP4.
        write_video: also write the MP4.
        scale: upscale factor of the MP4 frames (``None``: at least 256 pixels high).
        trail: frames of track history drawn.
        visibility_threshold: the MP4 draws a point as visible (a dot, not a ring) where its probability is above
            this; ``None``: the task's ``visibility_threshold`` (what its metrics count as visible), else
            :data:`OVERLAY_VISIBILITY_THRESHOLD`.
    """

    def __init__(self, out_dir: str | None = None, fps: float = 10.0, write_video: bool = True,
                 scale: float | None = None, trail: int = 8, visibility_threshold: float | None = None) -> None:
        super().__init__(write_interval="batch")
        self.out_dir = out_dir  # None: <run folder>/predictions
        self.fps, self.write_video, self.scale, self.trail = float(fps), bool(write_video), scale, int(trail)
        self.visibility_threshold = visibility_threshold
        self.written: list[Path] = []
        self.output_names = OutputNames()

    def on_predict_start(self, trainer, pl_module) -> None:
        self.output_names = OutputNames()  # a new run may write its videos again

    def write_on_batch_end(self, trainer, pl_module, prediction: dict, batch_indices, batch: dict, batch_idx: int,
                           dataloader_idx: int = 0) -> None:
        # Every rank writes the videos of its own batches (the predict loader splits them across ranks).
        names = batch.get("name") or [f"video_{batch_idx:05d}_{b}" for b in range(len(prediction["tracks"]))]
        names = [names] if isinstance(names, str) else list(names)
        folder = predictions_dir(self.out_dir, trainer)
        for b, file in enumerate(self.output_names.claim(names, folder)):
            arrays = {"tracks": prediction["tracks"][b], "visibility": prediction["visibility"][b],
                      "queries": batch["queries"][b]}
            frame_tracks = arrays["tracks"]  # pixels of the frames the tracker saw: the overlay's
            if "video_size" in batch:
                # Back to the pixels of the user's video (VideoQueries may have resized its frames).
                H0, W0 = (int(v) for v in batch["video_size"][b])
                h, w = batch["video"].shape[-2:]
                scale = torch.tensor([W0 / w, H0 / h], device=arrays["tracks"].device)
                to_video = lambda xy: (xy.float() + 0.5) * scale.to(xy.device) - 0.5  # noqa: E731
                queries = arrays["queries"]
                arrays.update(tracks=to_video(arrays["tracks"]),
                              queries=torch.cat([queries[:, :1].float(), to_video(queries[:, 1:])], dim=1),
                              video_size=batch["video_size"][b])
            if "tracks" in batch:
                arrays.update(gt_tracks=batch["tracks"][b], gt_visibility=batch["visibility"][b])
            arrays = {k: v.detach().float().cpu().numpy() if v.dtype != torch.bool else v.cpu().numpy()
                      for k, v in arrays.items()}
            self.written.append(save_npz_atomic(folder / f"{file}.npz", arrays))
            if self.write_video:
                H = batch["video"].shape[-2]
                scale = self.scale if self.scale is not None else max(1.0, float(np.ceil(256 / H)))
                threshold = self.visibility_threshold
                if threshold is None:
                    threshold = float(getattr(pl_module, "visibility_threshold", OVERLAY_VISIBILITY_THRESHOLD))
                frames = draw_tracks(batch["video"][b], frame_tracks.detach().float().cpu().numpy(),
                                     arrays["visibility"], trail=self.trail, scale=scale,
                                     visibility_threshold=threshold)
                self.written.append(write_mp4(folder / f"{file}.mp4", frames, self.fps))
