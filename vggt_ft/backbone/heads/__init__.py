"""VGGT prediction heads: camera, DPT (depth / points / features) and tracking."""

from .camera import CameraHead
from .dpt import DPTHead
from .track import TrackHead

__all__ = ["CameraHead", "DPTHead", "TrackHead"]
