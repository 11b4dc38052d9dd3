"""VGGT's input preprocessing: image files resized to sides a multiple of the 14 px patch (reading is
:mod:`vggt_ft.images`, shared by every loader of the toolkit).

Follows the reference ``load_and_preprocess_images`` but reads and resizes with OpenCV instead of PIL.

:class:`PixelMap` records where each photo's pixels went (``return_maps=True``), so a camera predicted at the
working size can be given in the photo's own pixels (``vggt-ft colmap``). Pixel convention: integer coordinates
at pixel centres (the toolkit's, and ``cv2.resize``'s: output pixel ``x`` samples input ``(x + 0.5) / s - 0.5``).
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from vggt_ft.images import IMAGE_EXTENSIONS, read_rgb

__all__ = ["PixelMap", "load_and_preprocess_images"]

_MODES = ("crop", "pad")
_PATCH = 14


@dataclass(frozen=True)
class PixelMap:
    """Where a photo's pixels land in the model's input: ``x_in = scale_x * x + offset_x`` (and ``y`` likewise),
    pixels ``(x, y)`` at pixel centres in both; ``original_hw`` is the photo's ``(height, width)``."""

    original_hw: tuple[int, int]
    scale_x: float
    scale_y: float
    offset_x: float
    offset_y: float

    @property
    def matrix(self) -> np.ndarray:
        """``[3, 3]`` float64: homogeneous photo pixels -> input pixels (``K_input = matrix @ K_photo``)."""
        return np.array([[self.scale_x, 0.0, self.offset_x], [0.0, self.scale_y, self.offset_y], [0.0, 0.0, 1.0]])

    def shifted(self, dx: int, dy: int) -> "PixelMap":
        return PixelMap(self.original_hw, self.scale_x, self.scale_y, self.offset_x + dx, self.offset_y + dy)

    def as_array(self) -> np.ndarray:
        """``[6]`` float64: ``height, width, scale_x, scale_y, offset_x, offset_y`` (the npz field ``pixel_maps``)."""
        return np.array([*self.original_hw, self.scale_x, self.scale_y, self.offset_x, self.offset_y], dtype=np.float64)

    @classmethod
    def from_array(cls, row) -> "PixelMap":
        height, width, sx, sy, ox, oy = (float(v) for v in row)
        return cls((int(height), int(width)), sx, sy, ox, oy)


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
    return _preprocess_mapped(image, mode, target_size)[0]


def _preprocess_mapped(image: np.ndarray, mode: str, target_size: int) -> tuple[np.ndarray, PixelMap]:
    height, width = image.shape[:2]
    if mode == "crop" or width >= height:
        new_width, new_height = target_size, _multiple_of_patch(height * target_size / width)
    else:
        new_width, new_height = _multiple_of_patch(width * target_size / height), target_size
    image = _resize(image, new_width, new_height)
    # cv2.resize keeps pixel centres' positions in proportion: x_out + 0.5 = (x_in + 0.5) * s.
    sx, sy = new_width / width, new_height / height
    mapped = PixelMap((height, width), sx, sy, 0.5 * sx - 0.5, 0.5 * sy - 0.5)
    if mode == "crop":
        top = max(0, (new_height - target_size) // 2)
        return image[top : top + target_size], mapped.shifted(0, -top)
    pad_h, pad_w = target_size - image.shape[0], target_size - image.shape[1]
    return _pad_white(image, target_size, target_size), mapped.shifted(max(pad_w, 0) // 2, max(pad_h, 0) // 2)


def load_and_preprocess_images(
    paths: str | os.PathLike | Sequence[str | os.PathLike], mode: str = "crop", target_size: int = 518,
    return_maps: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, list[Path], list[PixelMap]]:
    """Load images as one VGGT input batch.

    Args:
        paths: image files, or a folder whose ``IMAGE_EXTENSIONS`` files are loaded sorted by name.
        mode: ``"crop"``: width ``target_size``, height kept in proportion (rounded to a multiple of 14) and
            centre-cropped to ``target_size`` if taller. ``"pad"``: longest side ``target_size``, the other kept in
            proportion (multiple of 14), then padded with white to a ``target_size`` square.
        target_size: side length in pixels, a positive multiple of 14.
        return_maps: also return the files read, in order, and each one's :class:`PixelMap`.

    Returns:
        ``[S, 3, H, W]`` float32 RGB in [0, 1]. Images whose shapes still differ are padded with white, centred,
        to the largest ``H`` and ``W``, with a warning. With ``return_maps``: ``(images, files, maps)``.
    """
    if mode not in _MODES:
        raise ValueError(f"mode must be one of {', '.join(map(repr, _MODES))}, got {mode!r}")
    if isinstance(target_size, bool) or not isinstance(target_size, int) or target_size <= 0 or target_size % _PATCH:
        raise ValueError(f"target_size must be a positive multiple of {_PATCH}, got {target_size!r}")
    files = _resolve_paths(paths)
    if not files:
        raise ValueError("at least one image is required, got an empty list of paths")

    images, maps = zip(*(_preprocess_mapped(read_rgb(path), mode, target_size) for path in files))
    images, maps = list(images), list(maps)
    shapes = sorted({image.shape[:2] for image in images})
    if len(shapes) > 1:
        height, width = max(h for h, _ in shapes), max(w for _, w in shapes)
        warnings.warn(
            f"images have different shapes {shapes}; padding all to {height}x{width} with white", stacklevel=2
        )
        maps = [m.shifted((width - image.shape[1]) // 2, (height - image.shape[0]) // 2)
                for m, image in zip(maps, images)]
        images = [_pad_white(image, height, width) for image in images]
    batch = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).clamp_(0.0, 1.0).contiguous()
    return (batch, files, maps) if return_maps else batch
