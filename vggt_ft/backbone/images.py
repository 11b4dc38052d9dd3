"""VGGT's input preprocessing: image files resized to sides a multiple of the 14 px patch (reading is
:mod:`vggt_ft.images`, shared by every loader of the toolkit).

Follows the reference ``load_and_preprocess_images`` but reads and resizes with OpenCV instead of PIL.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import torch

from vggt_ft.images import IMAGE_EXTENSIONS, read_rgb

__all__ = ["load_and_preprocess_images"]

_MODES = ("crop", "pad")
_PATCH = 14


def _resolve_paths(paths: str | os.PathLike | Sequence[str | os.PathLike]) -> list[Path]:
    """Expand a folder into its image files sorted by name; a single file path becomes a one-item list."""
    if isinstance(paths, (str, os.PathLike)):
        path = Path(paths)
        if not path.is_dir():
            return [path]
        files = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)
        if not files:
            raise ValueError(f"no image files ({', '.join(IMAGE_EXTENSIONS)}) in folder {path}")
        return files
    return [Path(p) for p in paths]


def _resize(image: np.ndarray, width: int, height: int) -> np.ndarray:
    old_height, old_width = image.shape[:2]
    if (width, height) == (old_width, old_height):
        return image
    # The reference resizes with PIL's BICUBIC, which antialiases when shrinking; cv2's INTER_CUBIC does not, so
    # shrinking uses INTER_AREA instead. Pixel values differ slightly from the reference.
    shrinking = width <= old_width and height <= old_height
    interpolation = cv2.INTER_AREA if shrinking else cv2.INTER_CUBIC
    return cv2.resize(image, (width, height), interpolation=interpolation)


def _pad_white(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """Centre ``image`` on a white ``height x width`` canvas; odd padding puts the extra pixel bottom/right."""
    pad_h, pad_w = height - image.shape[0], width - image.shape[1]
    if pad_h <= 0 and pad_w <= 0:
        return image
    top, left = pad_h // 2, pad_w // 2
    return np.pad(image, ((top, pad_h - top), (left, pad_w - left), (0, 0)), constant_values=1.0)


def _multiple_of_patch(length: float) -> int:
    # At least one patch, so a very elongated image cannot collapse to zero size.
    return max(_PATCH, round(length / _PATCH) * _PATCH)


def _preprocess(image: np.ndarray, mode: str, target_size: int) -> np.ndarray:
    height, width = image.shape[:2]
    if mode == "crop" or width >= height:
        new_width, new_height = target_size, _multiple_of_patch(height * target_size / width)
    else:
        new_width, new_height = _multiple_of_patch(width * target_size / height), target_size
    image = _resize(image, new_width, new_height)
    if mode == "crop":
        top = max(0, (new_height - target_size) // 2)
        return image[top : top + target_size]
    return _pad_white(image, target_size, target_size)


def load_and_preprocess_images(
    paths: str | os.PathLike | Sequence[str | os.PathLike], mode: str = "crop", target_size: int = 518
) -> torch.Tensor:
    """Load images as one VGGT input batch.

    Args:
        paths: image files, or a folder whose ``IMAGE_EXTENSIONS`` files are loaded sorted by name.
        mode: ``"crop"``: width ``target_size``, height kept in proportion (rounded to a multiple of 14) and
            centre-cropped to ``target_size`` if taller. ``"pad"``: longest side ``target_size``, the other kept in
            proportion (multiple of 14), then padded with white to a ``target_size`` square.
        target_size: side length in pixels, a positive multiple of 14.

    Returns:
        ``[S, 3, H, W]`` float32 RGB in [0, 1]. Images whose shapes still differ are padded with white, centred,
        to the largest ``H`` and ``W``, with a warning.
    """
    if mode not in _MODES:
        raise ValueError(f"mode must be one of {', '.join(map(repr, _MODES))}, got {mode!r}")
    if isinstance(target_size, bool) or not isinstance(target_size, int) or target_size <= 0 or target_size % _PATCH:
        raise ValueError(f"target_size must be a positive multiple of {_PATCH}, got {target_size!r}")
    files = _resolve_paths(paths)
    if not files:
        raise ValueError("at least one image is required, got an empty list of paths")

    images = [_preprocess(read_rgb(path), mode, target_size) for path in files]
    shapes = sorted({image.shape[:2] for image in images})
    if len(shapes) > 1:
        height, width = max(h for h, _ in shapes), max(w for _, w in shapes)
        warnings.warn(
            f"images have different shapes {shapes}; padding all to {height}x{width} with white", stacklevel=2
        )
        images = [_pad_white(image, height, width) for image in images]
    batch = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2)
    return batch.clamp_(0.0, 1.0).contiguous()
