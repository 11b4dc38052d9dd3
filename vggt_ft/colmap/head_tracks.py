"""Tracks for bundle adjustment from VGGT's own track head (``vggt-ft infer --colmap DIR --ba --tracks head``).

VGGT's tracker takes its queries in frame 0. To query other frames, the track head's feature maps (computed once,
from the one aggregator pass that also gave the cameras and depth) are put in an order that starts with the query
frame, tracked, and put back: the tracker itself only correlates feature maps, so nothing but the order changes.
The aggregator is not run again per query frame (VGGT's tokens do depend on which frame is first; these are the
ones the cameras came from).

Query frames are spread evenly over the scene (VGGT's ``demo_colmap.py`` queries 8 frames, up to 4096 points);
queries are corners (``cv2.goodFeaturesToTrack``) of the model's input image where the depth confidence is at
least the frame's median. An observation is kept where the head calls it visible (``vis > vis_threshold``, 0.2 as
in ``demo_colmap.py``), it lies on the photo, and the export's keep mask (confidence, masks) allows it; the point
starts at the query's depth, unprojected with the query frame's camera.

Not the default: the maintainers say the released VGGT-1B's track head tracks worse than their original one
(facebookresearch/vggt#83), and ``demo_colmap.py`` uses VGGSfM's tracker instead. It is for a track head fine-tuned
on the user's data (the tracking recipe, or a fine-tune whose scenes defeat matching on the photos).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from typing import TYPE_CHECKING

from vggt_ft.errors import InputError
from vggt_ft.scene_outputs import images_to_uint8

from .tracks import Tracks, _sample_nearest

if TYPE_CHECKING:
    from .scene import PredictedScene

__all__ = ["HeadTracks", "predict_head_tracks", "require_head_tracks", "tracks_from_head"]

ARRAY_KEYS = ("track_query_frame", "track_xy", "track_vis")


@dataclass
class HeadTracks:
    """``query_frame [P]`` int (each track's query frame), ``xy [P, S, 2]`` input pixels (x, y; at the query frame
    the query itself), ``vis [P, S]`` in (0, 1) (the head's visibility)."""

    query_frame: np.ndarray
    xy: np.ndarray
    vis: np.ndarray

    def as_arrays(self) -> dict[str, np.ndarray]:
        """The ``.npz`` arrays of ``vggt-ft infer`` (:data:`ARRAY_KEYS`)."""
        return {"track_query_frame": self.query_frame.astype(np.int64), "track_xy": self.xy.astype(np.float32),
                "track_vis": self.vis.astype(np.float32)}

    @classmethod
    def from_arrays(cls, arrays: dict, num_frames: int, source) -> "HeadTracks | None":
        """The tracks an ``.npz`` holds (``None`` where it holds none), checked: all three arrays or none, shapes
        ``[P]``, ``[P, S, 2]``, ``[P, S]``, query frames in ``[0, S)``, finite positions."""
        present = [k for k in ARRAY_KEYS if k in arrays]
        if not present:
            return None
        if len(present) != len(ARRAY_KEYS):
            missing = [k for k in ARRAY_KEYS if k not in arrays]
            raise InputError(f"{source}: has {present} but not {missing}: the track head's tracks need all of "
                             f"{list(ARRAY_KEYS)}")
        frame, xy, vis = (np.asarray(arrays[k]) for k in ARRAY_KEYS)
        if frame.ndim != 1:
            raise InputError(f"{source}: 'track_query_frame' has shape {list(frame.shape)}, expected [P] (P tracks)")
        P = len(frame)
        for key, value, shape in (("track_xy", xy, (P, num_frames, 2)), ("track_vis", vis, (P, num_frames))):
            if value.shape != shape:
                raise InputError(f"{source}: {key!r} has shape {list(value.shape)}, expected {list(shape)} "
                                 f"({P} tracks, {num_frames} frames)")
        if not np.issubdtype(frame.dtype, np.integer) or (P and (frame.min() < 0 or frame.max() >= num_frames)):
            raise InputError(f"{source}: 'track_query_frame' must hold frame indices in [0, {num_frames})")
        if not np.isfinite(xy).all():
            raise InputError(f"{source}: 'track_xy' holds non-finite positions")
        return cls(frame.astype(np.int64), xy.astype(np.float64), vis.astype(np.float64))


def _query_frames(num_frames: int, count: int) -> list[int]:
    return sorted({int(round(f)) for f in np.linspace(0, num_frames - 1, min(count, num_frames))})


def _corners(image: np.ndarray, allowed: np.ndarray, count: int) -> np.ndarray:
    """``[N, 2]`` corners (x, y) of ``image [H, W, 3]`` uint8 where ``allowed [H, W]``; at most ``count``."""
    H, W = allowed.shape
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    min_distance = max(2, int(0.5 * np.sqrt(H * W / count)))
    found = cv2.goodFeaturesToTrack(grey, count, 0.01, min_distance, mask=allowed.astype(np.uint8))
    return np.zeros((0, 2)) if found is None else found.reshape(-1, 2).astype(np.float64)


@torch.no_grad()
def predict_head_tracks(model, images: torch.Tensor, aggregated_tokens: dict[int, torch.Tensor],
                        depth_conf: np.ndarray, query_frames: int = 8, queries_per_frame: int = 512,
                        chunk: int = 512) -> HeadTracks:
    """VGGT's track head over a scene from several query frames (module doc).

    ``images [S, 3, H, W]`` in [0, 1] (the model's input), ``aggregated_tokens``: the aggregator's layers of the
    same pass (``model(images, extra_layers=model.required_layers())["aggregated_tokens"]``), ``depth_conf
    [S, H, W]``. Queries go to the tracker ``chunk`` at a time.
    """
    head = getattr(model, "track_head", None)
    if head is None or getattr(head, "tracker", None) is None:
        raise InputError("--tracks head needs weights with VGGT's track head and its tracker (track_head.tracker.*)")
    S, _, H, W = images.shape
    device = images.device
    layers = {k: v.float() for k, v in aggregated_tokens.items()}
    fmaps = head.feature_extractor(layers, (H, W), model.aggregator.patch_start_idx)  # [1, S, C, h, w]
    pictures = images_to_uint8(images.cpu())  # as the predictions' npz keeps them
    frames, xys, viss = [], [], []
    for a in _query_frames(S, query_frames):
        conf = depth_conf[a]
        allowed = np.isfinite(conf) & (conf >= np.median(conf[np.isfinite(conf)]))
        queries = _corners(pictures[a], allowed, queries_per_frame)
        if not len(queries):
            continue
        order = [a] + [s for s in range(S) if s != a]
        back = np.argsort(order)
        reordered = fmaps[:, order]
        for start in range(0, len(queries), chunk):
            q = torch.as_tensor(queries[start:start + chunk], dtype=torch.float32, device=device)[None]
            track_list, vis, _ = head.tracker(q, reordered, head.iters)
            xys.append(track_list[-1][0].permute(1, 0, 2).cpu().numpy()[:, back])  # [N, S, 2] in scene order
            viss.append(vis[0].permute(1, 0).cpu().numpy()[:, back])
            frames.append(np.full(len(q[0]), a, np.int64))
    if not frames:
        return HeadTracks(np.zeros(0, np.int64), np.zeros((0, S, 2)), np.zeros((0, S)))
    return HeadTracks(np.concatenate(frames), np.concatenate(xys).astype(np.float64),
                      np.concatenate(viss).astype(np.float64))


def require_head_tracks(scene: "PredictedScene") -> HeadTracks:
    """``scene.head_tracks``, or an :class:`~vggt_ft.errors.InputError` naming the predictions that hold none."""
    if scene.head_tracks is None:
        raise InputError(f"{scene.source}: holds no tracks of VGGT's track head (track_xy, track_vis, "
                         "track_query_frame): run `vggt-ft infer --colmap DIR --ba --tracks head`, or use --tracks "
                         "photos")
    return scene.head_tracks


def tracks_from_head(scene: "PredictedScene", keep: np.ndarray, vis_threshold: float = 0.2) -> Tracks:
    """The export's :class:`~vggt_ft.colmap.tracks.Tracks` from ``scene.head_tracks`` (module doc): ``keep
    [S, H, W]`` bool (input pixels) where an observation may be; tracks with fewer than two observations left
    out. Positions go to the photos' pixels through each frame's pixel map."""
    head = require_head_tracks(scene)
    S, H, W = scene.depth.shape
    inside = (head.xy[..., 0] >= 0) & (head.xy[..., 0] <= W - 1) & (head.xy[..., 1] >= 0) & (head.xy[..., 1] <= H - 1)
    seen = (head.vis > vis_threshold) & inside
    P = len(head.query_frame)
    seen[np.arange(P), head.query_frame] = inside[np.arange(P), head.query_frame]  # the query is its own observation
    for s in range(S):
        rows = np.flatnonzero(seen[:, s])
        seen[rows, s] = _sample_nearest(keep[s], head.xy[rows, s])
    # Every position in its photo's pixels, once: [P, S, 2].
    photo_xy = np.stack([scene.to_photo_pixels(s, head.xy[:, s]) for s in range(S)], axis=1)
    xyz, rgb, frames, xys = [], [], [], []
    for a in np.unique(head.query_frame):
        rows = np.flatnonzero((head.query_frame == a) & seen[:, a])
        z = _sample_nearest(scene.depth[a], head.xy[rows, a]).astype(np.float64)
        good = np.isfinite(z) & (z > 0) & (seen[rows].sum(1) >= 2)
        rows, z = rows[good], z[good]
        if not len(rows):
            continue
        points = scene.world_points(int(a), photo_xy[rows, a], z)
        colours = _sample_nearest(scene.photo(int(a)), photo_xy[rows, a])
        for n, row in enumerate(rows):
            observed = np.array([a] + [s for s in np.flatnonzero(seen[row]) if s != a], dtype=np.int64)
            xyz.append(points[n])
            rgb.append(colours[n])
            frames.append(observed)
            xys.append(photo_xy[row, observed])
    return Tracks(np.array(xyz, dtype=np.float64).reshape(-1, 3), np.array(rgb, dtype=np.uint8).reshape(-1, 3),
                  frames, xys)
