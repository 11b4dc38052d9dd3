"""2D observations of 3D points across a scene's photos, for bundle adjustment, matched on the photos (``--tracks
photos``, the default; :mod:`~vggt_ft.colmap.head_tracks` takes VGGT's track head's instead): each frame's
corners are lifted with its predicted depth, reprojected with the predicted cameras into the ``max_views`` other
frames that see most of them, and the reprojection is refined on the photos by pyramidal Lucas-Kanade
(``cv2.calcOpticalFlowPyrLK``, started at the reprojection). An observation is kept where

- the reprojection is in front of the camera and inside the photo,
- it passes a depth test (the other frame's predicted depth (z, or range on a fisheye frame) there within
  ``depth_tolerance`` of the point's, after the pair's median depth ratio is divided out: the point is not
  hidden there, whatever the two depth maps' scales),
- Lucas-Kanade converges, back again lands within ``max_backward_px`` of the corner (forward-backward check),
- and the refined position is within ``max_shift_px`` of the reprojection (a match, not another corner).

Corners are taken only where the predicted depth is smooth (``max_depth_ratio`` over a 5 x 5 input-pixel
neighbourhood): a window across a depth edge holds two motions, and Lucas-Kanade's match lands between them.

So the observations carry what the photos say, where the reprojection carries only what the predicted cameras
say: the residual bundle adjustment minimises is the cameras' error. Pixels are the photos', toolkit convention
(integer coordinates at pixel centres).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .scene import PredictedScene

__all__ = ["Tracks", "match_tracks"]


@dataclass
class Tracks:
    """``xyz [P, 3]`` initial world points (from the anchor frame's depth), ``rgb [P, 3]`` uint8, and per point
    ``frames [L]`` and ``xy [L, 2]`` (photo pixels, toolkit convention); the anchor frame first."""

    xyz: np.ndarray
    rgb: np.ndarray
    frames: list[np.ndarray]
    xy: list[np.ndarray]

    @property
    def num_observations(self) -> int:
        return int(sum(len(f) for f in self.frames))


def _grey(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


def _sample_nearest(values: np.ndarray, xy: np.ndarray) -> np.ndarray:
    H, W = values.shape[:2]
    x = np.clip(np.rint(xy[:, 0]).astype(int), 0, W - 1)
    y = np.clip(np.rint(xy[:, 1]).astype(int), 0, H - 1)
    return values[y, x]


def _pair_depth_ratio(seen: np.ndarray, z: np.ndarray, min_points: int = 16) -> float:
    """The median of another frame's depth over the projected points' (each within 1.5x of 1: the points that
    frame sees, not those it sees something in front of), or 1 with fewer than ``min_points`` such points."""
    ratio = seen / z
    ratio = ratio[np.isfinite(ratio) & (ratio > 1 / 1.5) & (ratio < 1.5)]
    return float(np.median(ratio)) if len(ratio) >= min_points else 1.0


def match_tracks(scene: PredictedScene, keep: np.ndarray, corners_per_frame: int | None = None,
                 max_views: int = 8, depth_tolerance: float = 0.1, max_backward_px: float = 1.0,
                 max_shift_px: float | None = None, window: int = 15, max_depth_ratio: float = 1.03) -> Tracks:
    """Tracks of corners of every frame in the others (module doc). ``keep [S, H, W]`` bool (input pixels):
    where a corner may be (confident, unmasked, on the photo). Each frame's corners are matched in the
    ``max_views`` frames that see most of them (by the predicted cameras and the depth test), so observations grow
    with the number of photos, not its square; ``corners_per_frame`` defaults to ``min(512, 8192 / S)`` (at least
    64), so the adjustment's size stays bounded. ``max_shift_px`` defaults to 5 % of the larger photo side."""
    S = scene.num_frames
    if corners_per_frame is None:
        corners_per_frame = max(64, min(512, 8192 // S))
    # Depth edges out: the largest over the smallest depth of each 5 x 5 neighbourhood.
    box = np.ones((5, 5), np.uint8)
    smooth = np.stack([cv2.dilate(d, box) <= max_depth_ratio * cv2.erode(d, box)
                       for d in np.nan_to_num(scene.depth, nan=0.0, posinf=0.0)])
    keep = keep & smooth
    photos = [scene.photo(s) for s in range(S)]
    greys = [_grey(p) for p in photos]
    xyz, rgb, frames, xys = [], [], [], []
    for i in range(S):
        h, w = greys[i].shape
        shift_limit = max_shift_px if max_shift_px is not None else 0.05 * max(h, w)
        # Corners where a point may be: the keep mask brought to the photo's pixels.
        m = scene.maps[i]
        grid_x = np.clip(np.rint(np.arange(w) * m.scale_x + m.offset_x).astype(int), 0, keep.shape[2] - 1)
        grid_y = np.clip(np.rint(np.arange(h) * m.scale_y + m.offset_y).astype(int), 0, keep.shape[1] - 1)
        allowed = keep[i][grid_y][:, grid_x].astype(np.uint8)
        if not allowed.any():
            continue
        min_distance = max(3, int(0.5 * np.sqrt(h * w / corners_per_frame)))
        found = cv2.goodFeaturesToTrack(greys[i], corners_per_frame, 0.01, min_distance, mask=allowed)
        if found is None:
            continue
        corners = found.reshape(-1, 2).astype(np.float64)
        z = _sample_nearest(scene.depth[i], scene.to_input_pixels(i, corners)).astype(np.float64)
        good = np.isfinite(z) & (z > 0)
        corners, z = corners[good], z[good]
        points = scene.world_points(i, corners, z)
        observed = [[(i, c)] for c in corners]
        candidates = {}
        for j in range(S):
            if j == i:
                continue
            proj, zj, ok = scene.project(j, points)
            hj, wj = greys[j].shape
            margin = window // 2
            ok &= np.isfinite(proj).all(1)
            ok &= (proj[:, 0] >= margin) & (proj[:, 0] < wj - margin) & (proj[:, 1] >= margin) & (proj[:, 1] < hj - margin)
            # Depth test: the other frame sees this point, not something in front of it. Up to the pair's depth
            # ratio: a feed-forward model's depth maps are each a little out of scale with the others, and that
            # offset would fail every point of a frame, hidden or not.
            at = scene.to_input_pixels(j, np.nan_to_num(proj))
            seen = _sample_nearest(scene.depth[j], at).astype(np.float64)
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = _pair_depth_ratio(seen[ok], zj[ok])
                ok &= np.abs(seen - ratio * zj) <= depth_tolerance * ratio * zj
            ok &= _sample_nearest(keep[j], at)
            if ok.any():
                candidates[j] = (proj, ok)
        views = sorted(candidates, key=lambda j: -int(candidates[j][1].sum()))[:max_views]
        for j in sorted(views):
            proj, ok = candidates[j]
            hj, wj = greys[j].shape
            index = np.flatnonzero(ok)
            if not len(index):
                continue
            start = corners[index].astype(np.float32).reshape(-1, 1, 2)
            guess = proj[index].astype(np.float32).reshape(-1, 1, 2)
            criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
            forward, status, _ = cv2.calcOpticalFlowPyrLK(greys[i], greys[j], start, guess.copy(), winSize=(window, window),
                                                          maxLevel=3, criteria=criteria, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
            back, status_back, _ = cv2.calcOpticalFlowPyrLK(greys[j], greys[i], forward, start.copy(),
                                                            winSize=(window, window), maxLevel=3, criteria=criteria,
                                                            flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
            forward, back = forward.reshape(-1, 2).astype(np.float64), back.reshape(-1, 2).astype(np.float64)
            fine = (status.ravel() == 1) & (status_back.ravel() == 1)
            fine &= np.linalg.norm(back - corners[index], axis=1) <= max_backward_px
            fine &= np.linalg.norm(forward - proj[index], axis=1) <= shift_limit
            fine &= (forward[:, 0] >= 0) & (forward[:, 0] <= wj - 1) & (forward[:, 1] >= 0) & (forward[:, 1] <= hj - 1)
            for k in np.flatnonzero(fine):
                observed[index[k]].append((j, forward[k]))
        colours = _sample_nearest(photos[i], corners)
        for n, track in enumerate(observed):
            if len(track) < 2:
                continue
            xyz.append(points[n])
            rgb.append(colours[n])
            frames.append(np.array([f for f, _ in track], dtype=np.int64))
            xys.append(np.stack([xy for _, xy in track]))
    return Tracks(np.array(xyz, dtype=np.float64).reshape(-1, 3), np.array(rgb, dtype=np.uint8).reshape(-1, 3),
                  frames, xys)
