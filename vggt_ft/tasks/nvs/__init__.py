"""Pose-free novel view synthesis from Plücker-ray target tokens (the paper's VGGT-NVS, LVSM-style)."""

from .data import ObjectViewsDataset, SceneViewsDataset, SyntheticObjectViews
from .losses import NVSLoss
from .metrics import NVSMetrics, lpips_available
from .model import NVSNetwork, RayEmbedding, RGBHead
from .rays import normalize_cameras, plucker_rays
from .render import NVSPredictImages, NVSVideoWriter, orbit_cameras, pinhole_intrinsics, write_frames
from .task import NVSTask

__all__ = [
    "NVSLoss", "NVSMetrics", "NVSNetwork", "NVSPredictImages", "NVSTask", "NVSVideoWriter", "ObjectViewsDataset",
    "RGBHead", "RayEmbedding", "SceneViewsDataset", "SyntheticObjectViews", "lpips_available", "normalize_cameras",
    "orbit_cameras", "pinhole_intrinsics", "plucker_rays", "write_frames",
]
