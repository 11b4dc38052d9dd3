"""Fine-tuning VGGT's own camera / depth / point / track heads (the reference training code's task)."""

from .losses import GeometryLoss
from .task import GeometryPredictionWriter, GeometryTask

__all__ = ["GeometryLoss", "GeometryPredictionWriter", "GeometryTask"]
