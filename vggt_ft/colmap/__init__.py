"""VGGT's predictions as COLMAP workspaces (``vggt-ft colmap``): cameras in the photos' pixels, points, and
optional bundle adjustment over tracks matched on the photos or from VGGT's track head."""

from .export import CAMERA_MODELS, ExportReport, colmap_cameras, export_colmap, read_masks
from .scene import COLMAP_PIXEL_SHIFT, PredictedScene, read_predictions
from .writer import Points3D, write_model

__all__ = ["CAMERA_MODELS", "COLMAP_PIXEL_SHIFT", "ExportReport", "Points3D", "PredictedScene", "colmap_cameras",
           "export_colmap", "read_masks", "read_predictions", "write_model"]
