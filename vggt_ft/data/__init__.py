"""Datasets for vggt-ft: procedural synthetic scenes with exact geometry, tracks and cameras, and the batching
(:class:`SceneDataModule`, :class:`FrameBudgetBatchSampler`) every scene task shares."""

from .batching import FrameBudgetBatchSampler, ResumableDataLoader
from .folder import ImageFolders
from .module import SceneDataModule
from .synthetic import SceneConfig, SyntheticScenes, project_fisheye, render_scene, unproject_fisheye

__all__ = ["FrameBudgetBatchSampler", "ImageFolders", "ResumableDataLoader", "SceneConfig", "SceneDataModule", "SyntheticScenes",
           "project_fisheye", "render_scene", "unproject_fisheye"]
