"""Ground truth of wide-angle scenes in the frame and scale VGGT predicts, with each pixel's true ray."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor

from vggt_ft.cameras import camera_to_world, frame_rays
from vggt_ft.supervision.normalize import normalize_scene

__all__ = ["normalize_wide_scene"]

_REQUIRED = {"images": "[B, S, 3, H, W]", "extrinsics": "[B, S, 3, 4]", "intrinsics": "[B, S, 3, 3]",
             "distortion": "[B, S, 4]", "camera_model": "[B, S] int64", "ray_depth": "[B, S, H, W]",
             "valid": "[B, S, H, W] bool"}


def normalize_wide_scene(batch: Mapping[str, Tensor]) -> tuple[dict[str, Tensor], Tensor]:
    """Add the true unit rays and normalise as :func:`~vggt_ft.supervision.normalize.normalize_scene` does.

    Args:
        batch: ``images``, ``extrinsics`` (OpenCV camera-from-world), ``intrinsics``, ``distortion`` (k1..k4),
            ``camera_model`` (indices into :data:`vggt_ft.cameras.CAMERA_MODELS`), ``ray_depth`` (range) and
            ``valid``; ``world_points`` is computed from range and rays when absent.

    Returns:
        ``(target, scale)``: the batch with ``rays [B, S, H, W, 3]`` (camera frame), ``valid`` narrowed to pixels
        that have a ray, world points and translations in frame 0's camera at unit mean point distance, and range
        divided by the same per-scene ``scale [B]``.
    """
    missing = [f"{key} {shape}" for key, shape in _REQUIRED.items() if key not in batch]
    if missing:
        raise KeyError(f"a fisheye batch needs {', '.join(missing)}; got keys {sorted(batch)}")
    H, W = batch["images"].shape[-2:]
    rays, has_ray = frame_rays(batch["camera_model"], batch["intrinsics"].float(), batch["distortion"].float(), H, W)
    out = dict(batch)
    out["rays"] = rays
    out["valid"] = batch["valid"].bool() & has_ray & (batch["ray_depth"] > 0)
    if "world_points" not in batch:
        points = camera_to_world(batch["ray_depth"][..., None] * rays, batch["extrinsics"])
        out["world_points"] = torch.where(out["valid"][..., None], points, torch.zeros_like(points))
    # z-depth is not a fisheye quantity (negative past 90 degrees): leave it out of the target.
    out.pop("depth", None)
    out.pop("cam_points", None)
    return normalize_scene(out)
