"""``vggt-ft predict dynamic`` outputs: :class:`DynamicPredictionWriter` (arrays, a coloured point cloud per frame
and a side-by-side MP4 per scene) and :func:`video_frames` (the MP4's pictures).

Video codec (checked with opencv-python-headless 5.1 and its bundled FFmpeg): ``mp4v`` (MPEG-4 Part 2) opens
and its files read back with ``cv2.VideoCapture`` frame for frame; H.264 (``avc1`` / ``H264``) does not open (that
build has only the ``h264_v4l2m2m`` hardware encoder). The MP4 goes out through :func:`vggt_ft.io.write_mp4`,
which fails with a ``RuntimeError`` naming ``mp4v`` when a build cannot open it (no fallback: another codec in an
``.mp4`` would not play in more places). ``mp4v`` silently drops the last row / column of an odd-sized frame, so
frames are padded (black, bottom / right) to even sizes here.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from lightning.pytorch.callbacks import BasePredictionWriter

from vggt_ft.io import atomic_write, save_npz_atomic, write_mp4
from vggt_ft.scene_outputs import (ScenePredictionWriter, as_numpy, check_max_points, check_percentile,
                                   colorize_scene, confident_mask, drop_channel, images_to_uint8, subsample)

__all__ = ["DynamicPredictionWriter", "video_frames"]

# Arrays of predict_step that go into <name>.npz, with dynamic_mask added (images do not: the PLY colours and the
# MP4 stand for them).
NPZ_KEYS = ("extrinsics", "intrinsics", "depth", "depth_conf", "world_points", "world_points_conf", "dynamic_prob")
# The dynamic panel: the input in grey, tinted towards this colour by OVERLAY_ALPHA x probability.
OVERLAY_RGB = np.array([255.0, 0.0, 0.0])
OVERLAY_ALPHA = 0.75


def dynamic_overlay(images: np.ndarray, dynamic_prob: np.ndarray) -> np.ndarray:
    """``[..., H, W, 3]`` uint8 RGB: the input in grey, blended towards red by ``0.75 x dynamic_prob`` (NaN: 0)."""
    grey = images.astype(np.float64) @ np.array([0.299, 0.587, 0.114])
    alpha = OVERLAY_ALPHA * np.clip(np.nan_to_num(dynamic_prob.astype(np.float64), nan=0.0), 0.0, 1.0)
    out = (1 - alpha[..., None]) * grey[..., None] + alpha[..., None] * OVERLAY_RGB
    return (np.clip(out, 0, 255) + 0.5).astype(np.uint8)


def video_frames(images: np.ndarray, depth: np.ndarray, dynamic_prob: np.ndarray) -> np.ndarray:
    """The MP4's frames, ``[S, H', W', 3]`` uint8 RGB: ``input | depth | dynamic`` side by side.

    Args:
        images: ``[S, H, W, 3]`` uint8 RGB.
        depth: ``[S, H, W]``; shown with the turbo colour map (near blue, far red) over one range for the whole
            video (:func:`~vggt_ft.scene_outputs.colorize_scene`: 2nd-98th percentile of the finite positive
            depths), clipped outside;
            non-finite or non-positive depth black.
        dynamic_prob: ``[S, H, W]`` in [0, 1]; shown by :func:`dynamic_overlay`.

    ``H' = H`` and ``W' = 3 W`` rounded up to even numbers (black padding at the bottom / right).
    """
    S, H, W = depth.shape
    colored = colorize_scene(depth, np.isfinite(depth) & (depth > 0))
    frames = np.concatenate([images, colored, dynamic_overlay(images, dynamic_prob)], axis=2)
    return np.pad(frames, ((0, 0), (0, H % 2), (0, (3 * W) % 2), (0, 0)))


def save_dynamic_ply_atomic(path: str | Path, points: np.ndarray, colors: np.ndarray,
                            dynamic: np.ndarray) -> Path:
    """A binary little-endian PLY (``plyfile``): one ``vertex`` element with float32 ``x, y, z``, uint8 ``red,
    green, blue`` and uint8 ``dynamic`` (1: moving). Viewers that do not know ``dynamic`` ignore it
    (CloudCompare shows it as a scalar field)."""
    from plyfile import PlyData, PlyElement

    vertex = np.empty(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"),
                                          ("green", "u1"), ("blue", "u1"), ("dynamic", "u1")])
    for i, axis in enumerate("xyz"):
        vertex[axis] = points[:, i]
    for i, channel in enumerate(("red", "green", "blue")):
        vertex[channel] = colors[:, i]
    vertex["dynamic"] = dynamic
    ply = PlyData([PlyElement.describe(vertex, "vertex")], text=False, byte_order="<")
    return atomic_write(path, lambda tmp: ply.write(tmp))


class DynamicPredictionWriter(ScenePredictionWriter, BasePredictionWriter):
    """Writes each scene that :meth:`DynamicTask.predict_step <vggt_ft.tasks.dynamic.task.DynamicTask.predict_step>`
    predicts, every file atomically, under ``output_dir`` (``None``: ``<run folder>/predictions``):

    - ``<name>.npz``: ``extrinsics [S, 3, 4]`` (OpenCV camera-from-world, frame 0's camera coordinates),
      ``intrinsics [S, 3, 3]`` pixels, ``depth [S, H, W]``, ``depth_conf``, ``world_points [S, H, W, 3]`` (frame
      ``t``'s pixels at time ``t``, frame 0's coordinates), ``world_points_conf``, ``dynamic_prob [S, H, W]``,
      all float32, ``dynamic_mask [S, H, W]`` bool (``dynamic_prob > mask_threshold``) and ``colors [S, H, W,
      3]`` uint8 (the input pixels).
    - ``<name>/points_<t:04d>.ply`` (``ply``), one per frame: frame ``t``'s ``world_points`` (the scene at time
      ``t``, frame 0's camera coordinates, OpenCV axes), binary little-endian, coloured with the input pixels, and
      a per-vertex uint8 ``dynamic`` property (1 where ``dynamic_mask``; colours stay the true ones). Kept:
      finite points whose ``world_points_conf`` is above the scene's ``conf_percentile`` percentile (one
      threshold over all frames' finite points, so a frame the model is unsure of keeps fewer; 0 keeps all),
      then at most ``max_ply_points`` per frame, drawn uniformly (fixed seed).
    - ``<name>.mp4`` (``video``): ``fps`` frames per second, each ``input | depth | dynamic`` side by side (see
      :func:`video_frames`: depth in turbo over the whole video's 2nd-98th percentile range; the input in grey
      tinted red by the dynamic probability), ``mp4v`` via OpenCV, padded to even sizes.

    Args:
        output_dir: output folder; ``None`` for ``<trainer.default_root_dir>/predictions``.
        ply: write the per-frame point clouds.
        video: write the MP4.
        fps: its frame rate (> 0).
        conf_percentile: confidence percentile in [0, 100) below which points are dropped.
        max_ply_points: cap on the points per frame (``None``: no cap).
        mask_threshold: ``dynamic_mask = dynamic_prob > mask_threshold``, in [0, 1].

    Scene names become file names through :func:`~vggt_ft.scene_outputs.safe_name` (one to one, no separator or
    dot); two scenes of one run that would write the same files are an :class:`~vggt_ft.errors.OutputError`
    naming both (:class:`~vggt_ft.scene_outputs.ScenePredictionWriter`). ``written`` lists the files written, in
    order.
    """

    def __init__(self, output_dir: str | None = None, ply: bool = True, video: bool = True, fps: float = 10.0,
                 conf_percentile: float = 20.0, max_ply_points: int | None = 500_000,
                 mask_threshold: float = 0.5) -> None:
        super().__init__(write_interval="batch")
        if not fps > 0:
            raise ValueError(f"fps must be > 0, got {fps}")
        if not 0 <= mask_threshold <= 1:
            raise ValueError(f"mask_threshold must be in [0, 1], got {mask_threshold}")
        self.output_dir = output_dir
        self.ply, self.video = bool(ply), bool(video)
        self.fps, self.mask_threshold = float(fps), float(mask_threshold)
        self.conf_percentile = check_percentile(conf_percentile)
        self.max_ply_points = check_max_points(max_ply_points)
        self.written: list[Path] = []

    def write_scene(self, folder: str | Path, name: str, scene: dict) -> list[Path]:
        """Write one scene (``predict_step``'s arrays without the batch dim) as ``folder/name.*``; returns the
        paths."""
        folder = Path(folder)
        arrays = {k: as_numpy(scene[k]) for k in NPZ_KEYS}
        for key in ("depth", "depth_conf"):  # a head's trailing channel, if it was not squeezed
            arrays[key] = drop_channel(arrays[key])
        prob = arrays["dynamic_prob"]
        arrays["dynamic_mask"] = np.nan_to_num(prob, nan=0.0) > self.mask_threshold
        images = images_to_uint8(scene["images"])
        arrays["colors"] = images  # the point colours, for `vggt-ft view`
        written = [save_npz_atomic(folder / f"{name}.npz", arrays)]
        if self.ply:
            for t, (points, colors, dynamic) in enumerate(self._clouds(arrays, images)):
                written.append(save_dynamic_ply_atomic(folder / name / f"points_{t:04d}.ply", points, colors,
                                                       dynamic))
        if self.video:
            frames = video_frames(images, arrays["depth"], prob)
            written.append(write_mp4(folder / f"{name}.mp4", frames, self.fps))
        return written

    def _clouds(self, arrays: dict, images: np.ndarray):
        """Per frame: points ``[N, 3]`` float32, colours ``[N, 3]`` uint8, ``dynamic [N]`` uint8."""
        points, conf = arrays["world_points"], arrays["world_points_conf"]
        keep = confident_mask(conf, np.isfinite(points).all(-1), self.conf_percentile)
        for t in range(len(points)):
            index = subsample(np.flatnonzero(keep[t]), self.max_ply_points, seed=t)
            yield (points[t].reshape(-1, 3)[index], images[t].reshape(-1, 3)[index],
                   arrays["dynamic_mask"][t].reshape(-1)[index].astype(np.uint8))
