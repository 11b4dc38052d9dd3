"""Bonn RGB-D Dynamic (Palazzolo et al., ReFusion, IROS 2019) as an evaluation dataset of dynamic video scenes.

Layout: ``<root>/rgbd_bonn_<name>/`` with TUM's layout (``rgb/``, ``depth/``, ``rgb.txt``, ``depth.txt``,
``groundtruth.txt``), read and associated as :mod:`~vggt_ft.data.tum_dynamic` reads TUM (depth ``/ 5000`` metres,
greedy nearest timestamps within 0.02 s).

Facts used (the dataset page, ipb.uni-bonn.de/data/rgbd-dynamic-dataset/, and its
``compute_global_transformation.py``, as quoted in community loaders):

- ``groundtruth.txt`` rows ``timestamp tx ty tz qx qy qz qw`` are the pose ``T_0`` of the motion-capture marker
  on the sensor, not of the camera; the camera's pose in the ground-truth frame is
  ``T_g = T_ROS^-1 T_0 T_ROS T_m`` with ``T_ROS = [[-1, 0, 0, 0], [0, 0, 1, 0], [0, 1, 0, 0], [0, 0, 0, 1]]``
  (its own inverse) and the published marker-to-camera calibration :data:`BONN_T_M`. ``T_g`` maps camera points
  into the ground-truth frame: world-from-camera, inverted here to camera-from-world;
- the published ``T_m`` is not rigid: its 3 x 3 block is 1.0593 times a rotation (singular values 1.05935,
  1.05929, 1.05924), so ``T_g`` would scale every camera point by about 6 %. The loader uses the nearest rotation
  (SVD, :func:`nearest_rotation`) with the published translation instead, keeping extrinsics rigid and depth
  metric;
- intrinsics (dataset page): ``fx 542.822841, fy 542.576870, cx 315.593520, cy 237.756098``; the images are not
  undistorted: OpenCV ``k1 k2 p1 p2 k3 = 0.039903, -0.099343, -0.000730, -0.000144, 0`` (under 4 px at the
  corners). The community uses the images as they are (the default); ``undistort=True`` remaps image and depth
  onto the undistorted pinhole camera with the same ``K``. Integer coordinates at pixel centres (OpenCV
  calibration), no half-pixel shift.

Frames follow the community's Bonn video-depth evaluation (MonST3R ``datasets_preprocess/prepare_bonn.py``, used
by CUT3R ``eval/video_depth``): frames 30 to 139 of each sequence (``rgb[30:140]``, 110 frames), here positions
in ``rgb.txt``; the sequences are MonST3R's ``balloon2, crowd2, crowd3, person_tracking2, synchronous``
(``dust3r/eval_metadata.py``). MonST3R pairs the i-th sorted rgb, depth and ground-truth entries; here they are
paired by timestamp, and a selected frame without a depth or pose match is an error naming it.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Literal

import cv2
import numpy as np

from .tum_dynamic import TUM_DEPTH_SCALE, TumSequence, _TumFormatScenes

__all__ = ["BONN_DISTORTION", "BONN_INTRINSICS", "BONN_SEQUENCES", "BONN_T_M", "BONN_T_ROS", "BonnScenes",
           "bonn_camera_pose", "nearest_rotation"]

BONN_SEQUENCES = tuple(f"rgbd_bonn_{name}" for name in
                       ("balloon2", "crowd2", "crowd3", "person_tracking2", "synchronous"))
BONN_INTRINSICS = (542.822841, 542.576870, 315.593520, 237.756098)  # fx, fy, cx, cy in pixels
BONN_DISTORTION = (0.039903, -0.099343, -0.000730, -0.000144, 0.0)  # OpenCV k1 k2 p1 p2 k3
BONN_T_ROS = np.array([[-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
# The marker-to-camera transform as published (not rigid: see nearest_rotation).
BONN_T_M = np.array([
    [1.0157, 0.1828, -0.2389, 0.0113],
    [0.0009, -0.8431, -0.6413, -0.0098],
    [-0.3009, 0.6147, -0.8085, 0.0111],
    [0.0, 0.0, 0.0, 1.0],
])


def nearest_rotation(matrix: np.ndarray) -> np.ndarray:
    """The rotation nearest ``matrix [3, 3]`` in the Frobenius norm, ``U V^T`` of its SVD ``U S V^T``: exactly
    ``R`` for ``s R`` with ``s > 0``. A matrix with a non-positive determinant is no scaled rotation and is a
    ``ValueError``."""
    matrix = np.asarray(matrix, dtype=np.float64)
    if matrix.shape != (3, 3) or not np.isfinite(matrix).all():
        raise ValueError(f"nearest_rotation needs a finite [3, 3] matrix, got {matrix.tolist()}")
    if not np.linalg.det(matrix) > 0:
        raise ValueError(f"matrix {matrix.tolist()} has determinant {np.linalg.det(matrix):.4g}: not a scaled "
                         "rotation (a reflection or singular)")
    u, _, vt = np.linalg.svd(matrix)
    return u @ vt


def _rigid_marker_to_camera() -> np.ndarray:
    rigid = BONN_T_M.copy()
    rigid[:3, :3] = nearest_rotation(BONN_T_M[:3, :3])
    return rigid


BONN_T_M_RIGID = _rigid_marker_to_camera()


def bonn_camera_pose(marker_pose: np.ndarray) -> np.ndarray:
    """``[4, 4]`` world-from-camera of a ground-truth row's marker pose ``T_0 [4, 4]``:
    ``T_ROS^-1 T_0 T_ROS T_m`` with ``T_m`` made rigid (:data:`BONN_T_M_RIGID`)."""
    return np.linalg.inv(BONN_T_ROS) @ marker_pose @ BONN_T_ROS @ BONN_T_M_RIGID


class BonnScenes(_TumFormatScenes):
    """Bonn RGB-D Dynamic sequences as evaluation scenes (see the module docstring for the decoding).

    Args:
        root: the folder holding the ``rgbd_bonn_*`` sequence folders; from a recipe, ``--data.root``.
        sequences: sequence folder names (default: :data:`BONN_SEQUENCES`).
        start, num_frames, stride: positions ``start + i * stride`` among the rgb frames of ``rgb.txt``
            (``num_frames`` of them, or to the end when ``None``). Default: the community's frames 30-139.
        chunk: split each sequence's frames into items of this many consecutive selected frames.
        out_hw: fixed output ``(H, W)``; by default the reference size rule with ``long_side`` (378 x 518).
        long_side: long output side when ``out_hw`` is not given (a multiple of 14).
        centre_principal_point: the reference's crop around the principal point rather than scale-and-centre-crop.
        intrinsics: ``(fx, fy, cx, cy)`` pixels (default: the dataset's calibration).
        distortion: OpenCV ``k1 k2 p1 p2 k3`` of the images, used with ``undistort``.
        undistort: remap images (bilinear) and depth (nearest) onto the undistorted camera with the same
            intrinsics; off by default, as the community evaluates.
        depth_scale: depth PNG units per metre.
        max_difference: association radius in seconds (rgb to depth, rgb to ground truth).
        missing_depth: a selected frame with no depth within ``max_difference``: ``"error"`` (default: this is a
            depth benchmark) or ``"invalid"``.

    Items and returns as :class:`~vggt_ft.data.tum_dynamic.TumDynamicScenes`; extrinsics are camera-from-world of
    the ground-truth frame.
    """

    dataset = "Bonn"
    window_over_posed = False

    def __init__(
        self,
        root: str | os.PathLike | None = None,
        sequences: Sequence[str] = BONN_SEQUENCES,
        start: int = 30,
        num_frames: int | None = 110,
        stride: int = 1,
        chunk: int | None = None,
        out_hw: Sequence[int] | None = None,
        long_side: int = 518,
        centre_principal_point: bool = True,
        intrinsics: Sequence[float] = BONN_INTRINSICS,
        distortion: Sequence[float] = BONN_DISTORTION,
        undistort: bool = False,
        depth_scale: float = TUM_DEPTH_SCALE,
        max_difference: float = 0.02,
        missing_depth: Literal["invalid", "error"] = "error",
    ) -> None:
        self.distortion = np.asarray(distortion, dtype=np.float64).reshape(-1)
        if self.distortion.shape != (5,) or not np.isfinite(self.distortion).all():
            raise ValueError(f"BonnScenes distortion must be 5 finite numbers k1 k2 p1 p2 k3, got {list(distortion)}")
        self.undistort = bool(undistort)
        self._maps: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        super().__init__(root, sequences, start, num_frames, stride, chunk, out_hw, long_side,
                         centre_principal_point, intrinsics, depth_scale, max_difference, missing_depth)

    def world_from_camera(self, pose: np.ndarray) -> np.ndarray:
        return bonn_camera_pose(pose)

    def load_image_depth(self, seq: TumSequence, i: int) -> tuple[np.ndarray, np.ndarray | None]:
        image, depth = super().load_image_depth(seq, i)
        if not self.undistort:
            return image, depth
        h, w = image.shape[:2]
        if (h, w) not in self._maps:
            self._maps[(h, w)] = cv2.initUndistortRectifyMap(self.K, self.distortion, None, self.K, (w, h),
                                                             cv2.CV_32FC1)
        mx, my = self._maps[(h, w)]
        image = np.clip(cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE), 0.0, 1.0)
        if depth is not None:
            # Nearest neighbour: no depth is interpolated across an edge; outside the source image depth is 0.
            depth = cv2.remap(depth, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        return image, depth
