"""Datasets for vggt-ft: procedural synthetic scenes with exact geometry, tracks and cameras."""

from .synthetic import SceneConfig, SyntheticScenes, project_fisheye, render_scene, unproject_fisheye

__all__ = ["SceneConfig", "SyntheticScenes", "project_fisheye", "render_scene", "unproject_fisheye"]
