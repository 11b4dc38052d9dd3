"""Ground-truth normalisation: the canonical frame and scale VGGT is trained to predict.

VGGT predicts cameras and points in frame 0's camera coordinates at a fixed scale, so the ground truth is
brought there before the loss: every world quantity is re-expressed in frame 0's camera frame and every length
is divided by one scale per scene.

The scale follows the reference training code (``train_utils/normalization.py``) and the paper ("the average
Euclidean distance of all 3D points in the point map to the origin"): the **mean** distance to frame 0's
camera centre of the valid points of **all frames** of the scene. (The task issue words it as "the mean
distance of first-frame points"; the reference uses every frame, and so does this module.)
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor

from vggt_ft.cameras import closed_form_inverse_se3, world_to_camera

__all__ = ["normalize_scene"]

# The reference clamps the scale to this range so one degenerate scene cannot blow up the batch.
_SCALE_RANGE = (1e-6, 1e6)
# Keys holding lengths in camera coordinates: divided by the scale only.
_CAMERA_LENGTH_KEYS = ("depth", "ray_depth", "cam_points")
# Keys holding world points other than ``world_points``: moved into frame 0's camera frame, then scaled.
_EXTRA_WORLD_KEYS = ("track_points_world",)


def _require(batch: Mapping, key: str, ndim: int, trailing: tuple[int, ...], expected: str) -> Tensor:
    if key not in batch:
        raise KeyError(f"normalize_scene needs batch[{key!r}] ({expected})")
    x = batch[key]
    if x.ndim != ndim or tuple(x.shape[x.ndim - len(trailing):]) != trailing:
        raise ValueError(f"batch[{key!r}] must have shape {expected}, got {list(x.shape)}")
    return x


def normalize_scene(batch: Mapping[str, Tensor]) -> tuple[dict[str, Tensor], Tensor]:
    """Express a batch of scenes in frame 0's camera frame, at unit mean point distance.

    Args:
        batch: needs ``extrinsics [B, S, 3, 4]`` OpenCV camera-from-world, ``world_points [B, S, H, W, 3]``
            and ``valid`` bool ``[B, S, H, W]``; also rescales ``depth [B, S, H, W]`` (and ``ray_depth``,
            ``cam_points [B, S, H, W, 3]``, ``track_points_world [B, N, 3]`` or ``[B, S, N, 3]`` when present).
            Pixels (images, intrinsics, tracks) are untouched.

    Returns:
        ``(normalized, scale)``: a new dict (the input is not modified) whose ``extrinsics`` are
        ``E_i E_0^{-1} / scale`` (translation divided; frame 0 becomes ``[I | 0]``), whose world points are
        ``(R_0 p + t_0) / scale`` and whose depths are ``depth / scale``; and ``scale [B]``, the mean distance
        of the valid points of all frames to frame 0's camera centre, in the input's length unit.

    Raises:
        ValueError: a scene has no valid point (its scale is undefined).
    """
    extrinsics = _require(batch, "extrinsics", 4, (3, 4), "[B, S, 3, 4]")
    world_points = _require(batch, "world_points", 5, (3,), "[B, S, H, W, 3]")
    valid = _require(batch, "valid", 4, (), "[B, S, H, W]").bool()
    if valid.shape != world_points.shape[:-1] or valid.shape[:2] != extrinsics.shape[:2]:
        raise ValueError(
            f"batch['valid'] {list(valid.shape)} must match world_points {list(world_points.shape[:-1])} and "
            f"extrinsics' [B, S] {list(extrinsics.shape[:2])}"
        )
    count = valid.sum(dim=(1, 2, 3))
    if bool((count == 0).any()):
        empty = torch.nonzero(count == 0).flatten().tolist()
        raise ValueError(f"normalize_scene: scene(s) {empty} of the batch have no valid point; the scale is undefined")

    first = extrinsics[:, 0]  # [B, 3, 4] camera-from-world of frame 0
    # E_i E_0^{-1} maps frame-0 camera coordinates to camera i: the new camera-from-world.
    first_inv = closed_form_inverse_se3(first)[:, None]
    rotation = extrinsics[..., :3, :3] @ first_inv[..., :3, :3]
    translation = extrinsics[..., :3, :3] @ first_inv[..., :3, 3:] + extrinsics[..., :3, 3:]
    points = world_to_camera(world_points, first)  # frame 0's camera coordinates

    # torch.where, not a product, so non-finite points at invalid pixels cannot poison the sum.
    dist = torch.where(valid, points.norm(dim=-1), torch.zeros((), dtype=points.dtype, device=points.device))
    scale = (dist.sum(dim=(1, 2, 3)) / count).clamp(*_SCALE_RANGE)

    out = dict(batch)
    out["extrinsics"] = torch.cat([rotation, translation / scale.view(-1, 1, 1, 1)], dim=-1)
    out["world_points"] = points / scale.view(-1, 1, 1, 1, 1)
    for key in _CAMERA_LENGTH_KEYS:
        if key in batch and batch[key] is not None:
            value = batch[key]
            out[key] = value / scale.view(-1, *([1] * (value.ndim - 1)))
    for key in _EXTRA_WORLD_KEYS:
        if key in batch and batch[key] is not None:
            value = batch[key]
            # [B, N, 3] (one cloud) or [B, S, N, 3] (per frame): either way frame 0 of scene b moves it.
            cam = world_to_camera(value, first.reshape(first.shape[0], *([1] * (value.ndim - 2)), 3, 4))
            out[key] = cam / scale.view(-1, *([1] * (value.ndim - 1)))
    return out, scale
