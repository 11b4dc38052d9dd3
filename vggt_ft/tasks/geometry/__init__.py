"""Fine-tuning VGGT's own camera / depth / point / track heads (the reference training code's task)."""

from .losses import GeometryLoss
from .task import GeometryTask

__all__ = ["GeometryLoss", "GeometryTask"]
