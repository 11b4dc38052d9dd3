"""Validation of model inputs: every problem is a ``ValueError`` that says what was expected."""

from __future__ import annotations

import torch
from torch import Tensor

PATCH_SIZE = 14


def check_images(images: Tensor, patch_size: int = PATCH_SIZE) -> Tensor:
    """``[S, 3, H, W]`` or ``[B, S, 3, H, W]`` floats in [0, 1] with H, W multiples of ``patch_size``.

    Returns the 5-d tensor.
    """
    if not isinstance(images, Tensor):
        raise ValueError(f"images must be a torch.Tensor, got {type(images).__name__}")
    if images.dim() == 4:
        images = images[None]
    if images.dim() != 5:
        raise ValueError(f"images must be [S, 3, H, W] or [B, S, 3, H, W], got shape {tuple(images.shape)}")
    B, S, C, H, W = images.shape
    if C != 3:
        raise ValueError(f"images must have 3 (RGB) channels in dim -3, got {C} (shape {tuple(images.shape)})")
    if B == 0 or S == 0:
        raise ValueError(f"images must hold at least one frame, got shape {tuple(images.shape)}")
    if H % patch_size or W % patch_size or H == 0 or W == 0:
        fix_h, fix_w = max(patch_size, round(H / patch_size) * patch_size), max(patch_size, round(W / patch_size) * patch_size)
        raise ValueError(f"image size {H}x{W} (HxW) is not a multiple of the patch size {patch_size}: "
                         f"resize or crop to e.g. {fix_h}x{fix_w} (vggt_ft.backbone.load_and_preprocess_images does this)")
    if not images.is_floating_point():
        raise ValueError(f"images must be floating point in [0, 1], got {images.dtype} (divide uint8 images by 255)")
    if images.device.type != "meta" and not torch.isfinite(images).all():
        raise ValueError("images contain NaN or infinite values")
    return images


def check_query_points(query_points: Tensor, images: Tensor) -> None:
    """``[B, N, 2]`` pixel coordinates (x, y) of frame 0, inside the ``H x W`` image."""
    B, _, _, H, W = images.shape
    if query_points.dim() != 3 or query_points.shape[-1] != 2 or query_points.shape[0] != B:
        raise ValueError(f"query_points must be [B={B}, N, 2] pixels (x, y), got shape {tuple(query_points.shape)}")
    if query_points.device.type == "meta":
        return
    if not torch.isfinite(query_points).all():
        raise ValueError("query_points contain NaN or infinite values")
    x, y = query_points[..., 0], query_points[..., 1]
    outside = (x < 0) | (x > W - 1) | (y < 0) | (y > H - 1)
    if outside.any():
        b, n = outside.nonzero()[0].tolist()
        raise ValueError(f"query point {n} of batch {b} at (x, y)=({x[b, n].item():.1f}, {y[b, n].item():.1f}) lies "
                         f"outside the {W}x{H} (WxH) image; expected 0 <= x <= {W - 1}, 0 <= y <= {H - 1}")
