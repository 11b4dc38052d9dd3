"""Datasets for vggt-ft: procedural synthetic scenes with exact geometry, tracks and cameras, and the batching
(:class:`SceneDataModule`, :class:`FrameBudgetBatchSampler`) every scene task shares."""

from .batching import FrameBudgetBatchSampler, ResumableDataLoader
from .module import SceneDataModule
from .synthetic import SceneConfig, SyntheticScenes, project_fisheye, render_scene, unproject_fisheye

__all__ = ["FrameBudgetBatchSampler", "ResumableDataLoader", "SceneConfig", "SceneDataModule", "SyntheticScenes",
           "project_fisheye", "render_scene", "unproject_fisheye"]
