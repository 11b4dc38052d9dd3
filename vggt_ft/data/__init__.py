"""Datasets for vggt-ft: procedural synthetic scenes with exact geometry, tracks and cameras, and the batching
(:class:`SceneDataModule`, :class:`FrameBudgetBatchSampler`) every scene task shares."""

from .batching import FrameBudgetBatchSampler, ResumableDataLoader
from .fisheye_views import DEFAULT_LENSES, FisheyeViews
from .folder import ImageFolders
from .module import SceneDataModule
from .scannetpp import ScanNetPPDslrScenes
from .synthetic import SceneConfig, SyntheticScenes, render_scene

__all__ = ["DEFAULT_LENSES", "FisheyeViews", "FrameBudgetBatchSampler", "ImageFolders", "ResumableDataLoader", "ScanNetPPDslrScenes", "SceneConfig", "SceneDataModule", "SyntheticScenes",
           "render_scene"]
