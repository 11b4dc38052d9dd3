"""Non-rigid adaptation: time-varying point maps, a dynamic-mask head that biases global attention, reweighting
of moving pixels, and video depth / trajectory / region metrics (see :mod:`vggt_ft.tasks.dynamic.task`)."""

from .losses import DYNAMIC_RULES, DynamicLoss, dynamic_pixels
from .mask_head import DynamicMaskHead
from .metrics import MaskMetrics, RegionPointMetrics, TrajectoryMetrics, VideoDepthMetrics, camera_centres
from .task import DynamicTask
from .writer import DynamicPredictionWriter

__all__ = [
    "camera_centres", "dynamic_pixels", "DYNAMIC_RULES", "DynamicLoss", "DynamicMaskHead", "DynamicPredictionWriter",
    "DynamicTask", "MaskMetrics", "RegionPointMetrics", "TrajectoryMetrics", "VideoDepthMetrics",
]
