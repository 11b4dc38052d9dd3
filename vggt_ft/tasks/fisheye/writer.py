"""``vggt-ft predict fisheye`` outputs: :class:`FisheyePredictionWriter` (arrays, a coloured point cloud and
rectified pinhole views per scene) and :func:`rectification_maps` (the fisheye -> pinhole resampling grid).

OpenCV check (4.x ``cv2.fisheye``): ``initUndistortRectifyMap`` uses the same Kannala-Brandt polynomial as
:class:`~vggt_ft.cameras.KannalaBrandt` (``theta_d = theta (1 + k1 theta^2 + ... + k4 theta^8)``, ``pixel = f
theta_d / r * (a, b) + c``), takes ``cx, cy`` as given and ignores the matrix's skew; its maps and ``cv2.remap`` put
integer coordinates at pixel centres, as the toolkit does, so the predicted intrinsics go in unchanged (no 0.5
shift; COLMAP's would need one). The maps agree with ``KannalaBrandt.project`` to float32 precision (the tests
check it). What OpenCV does not do is stop at the lens's :meth:`~vggt_ft.cameras.KannalaBrandt.max_angle`: past it
the polynomial folds back and would sample the wrong pixels, so those pixels are masked here (black).
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import torch
from lightning.pytorch.callbacks import BasePredictionWriter

from vggt_ft.cameras import KannalaBrandt
from vggt_ft.io import save_npz_atomic, save_ply_atomic, write_png
from vggt_ft.scene_outputs import (ScenePredictionWriter, as_numpy, check_max_points, check_percentile,
                                   confident_mask, images_to_uint8, subsample)

__all__ = ["FisheyePredictionWriter", "rectification_maps"]

# Arrays of predict_step that go into <name>.npz (images and rays do not: the PNGs and the lens stand for them).
NPZ_KEYS = ("extrinsics", "intrinsics", "distortion", "ray_depth", "ray_depth_conf", "world_points",
            "world_points_conf", "ray_valid")
_PLY_SOURCES = ("range", "point_map")


def rectification_maps(lens: np.ndarray, height: int, width: int,
                       fov_deg: float = 100.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Where each pixel of a pinhole view samples a Kannala-Brandt image (``cv2.fisheye.initUndistortRectifyMap``).

    The pinhole looks along the lens's optical axis, has ``fov_deg`` horizontal field of view (edge to edge of
    ``width`` pixels), square pixels and its principal point at the image centre ``((W - 1) / 2, (H - 1) / 2)``.

    Args:
        lens: ``[8]`` (fx, fy, cx, cy, k1..k4), pixels in the toolkit's convention.
        height, width: both images' size in pixels.
        fov_deg: horizontal field of view of the pinhole, degrees in (0, 180).

    Returns:
        ``map_x, map_y [H, W]`` float32 fisheye pixels for ``cv2.remap``, ``valid [H, W]`` bool (the pinhole
        pixel's ray is within the lens's ``max_angle``; invalid pixels map to -1) and the pinhole's ``K [3, 3]``.
    """
    if not 0 < fov_deg < 180:
        raise ValueError(f"rectified_fov_deg must be in (0, 180), got {fov_deg}")
    lens = np.asarray(lens, dtype=np.float64)
    f = 0.5 * width / math.tan(math.radians(fov_deg) / 2)
    K_rect = np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
    fx, fy, cx, cy = lens[:4]
    bad = np.full((height, width), -1.0, np.float32)
    if not (np.isfinite(lens).all() and fx > 0 and fy > 0):  # a degenerate prediction: an all-black view
        return bad, bad.copy(), np.zeros((height, width), bool), K_rect
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    map_x, map_y = cv2.fisheye.initUndistortRectifyMap(K, lens[4:8].reshape(4, 1), np.eye(3), K_rect,
                                                       (width, height), cv2.CV_32FC1)
    # The pinhole ray's angle from the axis: atan of its normalised radius (always < 90 degrees).
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    theta = np.arctan(np.hypot((xs - K_rect[0, 2]) / f, (ys - K_rect[1, 2]) / f))
    max_angle = float(KannalaBrandt(torch.from_numpy(lens)).max_angle())
    valid = (theta <= max_angle) & np.isfinite(map_x) & np.isfinite(map_y)
    return np.where(valid, map_x, bad), np.where(valid, map_y, bad), valid, K_rect


class FisheyePredictionWriter(ScenePredictionWriter, BasePredictionWriter):
    """Writes each scene that :meth:`FisheyeTask.predict_step <vggt_ft.tasks.fisheye.task.FisheyeTask.predict_step>`
    predicts, every file atomically, under ``output_dir`` (``None``: ``<run folder>/predictions``):

    - ``<name>.npz``: ``extrinsics [S, 3, 4]`` (OpenCV camera-from-world, frame 0's camera coordinates),
      ``intrinsics [S, 3, 3]`` pixels (the predicted focal, principal point ``(W / 2, H / 2)``), ``distortion
      [S, 4]`` (Kannala-Brandt k1..k4), ``ray_depth [S, H, W]`` (range along the unit ray), ``ray_depth_conf``,
      ``world_points [S, H, W, 3]`` (the point head, frame 0's coordinates), ``world_points_conf``, ``ray_valid
      [S, H, W]`` bool (the pixel is inside the lens's image circle), all float32 but the mask, and ``colors
      [S, H, W, 3]`` uint8 (the input pixels); with ``rectify`` also ``rectified_intrinsics [S, 3, 3]``, the
      pinhole of the PNGs below.
    - ``<name>.ply`` (``ply``): a binary little-endian coloured point cloud in frame 0's camera coordinates
      (OpenCV axes: x right, y down, z forward). ``ply_source="range"`` (default) places each pixel at ``range *
      ray`` in its own camera and moves it to frame 0 with the predicted extrinsics: it uses the predicted lens,
      so it agrees with the rectified views and the calibration (VGGT's paper also finds depth + cameras more
      accurate than its point head); ``"point_map"`` takes ``world_points`` instead. Kept: pixels with a valid ray,
      finite values and confidence (``ray_depth_conf``, resp. ``world_points_conf``) above the scene's
      ``conf_percentile`` percentile (over those pixels, all frames together; 0 keeps all), then at most
      ``max_ply_points`` of them, drawn uniformly (fixed seed). Colours are the input pixels'.
    - ``<name>/rectified_<s:04d>.png`` (``rectify``): frame ``s`` resampled (bilinear) into a pinhole of
      ``rectified_fov_deg`` horizontal field of view, same size, looking along the optical axis, with the frame's
      predicted lens (see :func:`rectification_maps`): straight lines come out straight when the calibration is
      right. Pixels whose ray lies past the lens's valid range are black.

    Args:
        output_dir: output folder; ``None`` for ``<trainer.default_root_dir>/predictions``.
        ply: write the point cloud.
        rectify: write the rectified views.
        rectified_fov_deg: their horizontal field of view, degrees in (0, 180).
        conf_percentile: confidence percentile in [0, 100) below which points are dropped.
        max_ply_points: cap on the points per scene (``None``: no cap).
        ply_source: ``"range"`` or ``"point_map"``, see above.

    Scene names become file names through :func:`~vggt_ft.scene_outputs.safe_name` (one to one, no separator or
    dot); two scenes of one run that would write the same files are an :class:`~vggt_ft.errors.OutputError`
    naming both (:class:`~vggt_ft.scene_outputs.ScenePredictionWriter`). ``written`` lists the files written, in
    order.
    """

    def __init__(self, output_dir: str | None = None, ply: bool = True, rectify: bool = True,
                 rectified_fov_deg: float = 100.0, conf_percentile: float = 20.0,
                 max_ply_points: int | None = 2_000_000, ply_source: str = "range") -> None:
        super().__init__(write_interval="batch")
        if not 0 < rectified_fov_deg < 180:
            raise ValueError(f"rectified_fov_deg must be in (0, 180), got {rectified_fov_deg}")
        if ply_source not in _PLY_SOURCES:
            raise ValueError(f"ply_source must be one of {_PLY_SOURCES}, got {ply_source!r}")
        self.output_dir = output_dir
        self.ply, self.rectify = bool(ply), bool(rectify)
        self.rectified_fov_deg, self.conf_percentile = float(rectified_fov_deg), check_percentile(conf_percentile)
        self.max_ply_points = check_max_points(max_ply_points)
        self.ply_source = ply_source
        self.written: list[Path] = []

    def write_scene(self, folder: str | Path, name: str, scene: dict) -> list[Path]:
        """Write one scene (``predict_step``'s arrays without the batch dim) as ``folder/name.*``; returns the
        paths."""
        folder = Path(folder)
        arrays = {k: as_numpy(scene[k]) for k in NPZ_KEYS}
        S, H, W = arrays["ray_depth"].shape
        images = images_to_uint8(scene["images"])
        arrays["colors"] = images  # the point colours, for `vggt-ft view`
        lenses = np.concatenate([arrays["intrinsics"][:, [0, 1, 0, 1], [0, 1, 2, 2]], arrays["distortion"]], -1)
        written = []
        views = []
        if self.rectify:
            rectified_K = []
            for s in range(S):
                map_x, map_y, valid, K_rect = rectification_maps(lenses[s], H, W, self.rectified_fov_deg)
                view = cv2.remap(images[s], map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                 borderValue=0)
                view[~valid] = 0
                views.append(view)
                rectified_K.append(K_rect)
            arrays["rectified_intrinsics"] = np.stack(rectified_K).astype(np.float32)
        written.append(save_npz_atomic(folder / f"{name}.npz", arrays))
        if self.ply:
            points, colors = self._cloud(arrays, as_numpy(scene["rays"]), images)
            written.append(save_ply_atomic(folder / f"{name}.ply", points, colors))
        for s, view in enumerate(views):
            written.append(write_png(folder / name / f"rectified_{s:04d}.png", view))
        return written

    def _cloud(self, arrays: dict, rays: np.ndarray, images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points ``[N, 3]`` float32 in frame 0's camera coordinates and their colours ``[N, 3]`` uint8."""
        if self.ply_source == "range":
            ray_depth = arrays["ray_depth"].astype(np.float64)
            camera = ray_depth[..., None] * rays.astype(np.float64)  # [S, H, W, 3]
            E = arrays["extrinsics"].astype(np.float64)
            R, t = E[:, :, :3], E[:, :, 3]
            # Camera-from-world [R | t] inverted: world = R^T (camera - t).
            points = np.einsum("sji,shwj->shwi", R, camera - t[:, None, None, :])
            conf = arrays["ray_depth_conf"]
            keep = ray_depth > 0
        else:
            points = arrays["world_points"].astype(np.float64)
            conf = arrays["world_points_conf"]
            keep = np.ones(conf.shape, bool)
        keep = confident_mask(conf, keep & arrays["ray_valid"] & np.isfinite(points).all(-1), self.conf_percentile)
        index = subsample(np.flatnonzero(keep), self.max_ply_points)
        return points.reshape(-1, 3)[index].astype(np.float32), images.reshape(-1, 3)[index]
