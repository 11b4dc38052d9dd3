"""Fisheye and wide-angle adaptation: Kannala-Brandt distortion beside VGGT's camera, range for depth, ray-based
losses and metrics (see :mod:`vggt_ft.tasks.fisheye.task`)."""

from .losses import FisheyeLoss, ray_angle_error, ray_loss
from .metrics import ANGLE_BANDS, RangeMetrics, RayErrorMetrics
from .normalize import normalize_wide_scene
from .task import DistortionHead, FisheyeTask, lens_from_predictions
from .writer import FisheyePredictionWriter

__all__ = [
    "ANGLE_BANDS", "DistortionHead", "FisheyeLoss", "FisheyePredictionWriter", "FisheyeTask",
    "lens_from_predictions", "normalize_wide_scene", "RangeMetrics", "ray_angle_error", "ray_loss",
    "RayErrorMetrics",
]
