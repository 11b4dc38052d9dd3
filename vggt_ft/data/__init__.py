"""Datasets for vggt-ft: procedural synthetic scenes with exact geometry, tracks and cameras; real datasets in their
released layouts (COLMAP, Co3Dv2, ScanNet++ DSLR, PointOdyssey, Dynamic Replica, Sintel, Bonn, TUM RGB-D); the
pinhole-to-fisheye warp; and the batching (:class:`SceneDataModule`, :class:`FrameBudgetBatchSampler`) every scene
task shares."""

from .batching import FrameBudgetBatchSampler, ResumableDataLoader
from .bonn import BONN_SEQUENCES, BonnScenes
from .dynamic_replica import DynamicReplicaScenes
from .fisheye_views import DEFAULT_LENSES, FisheyeViews
from .folder import ImageFolders
from .mixture import SceneMixture
from .module import SceneDataModule
from .point_odyssey import PointOdysseyScenes
from .scannetpp import ScanNetPPDslrScenes
from .sintel import SINTEL_SEQUENCES, SintelScenes
from .synthetic import SceneConfig, SyntheticScenes, render_scene
from .tum_dynamic import TUM_DYNAMIC_SEQUENCES, TumDynamicScenes

__all__ = [
    "BONN_SEQUENCES", "BonnScenes", "DEFAULT_LENSES", "DynamicReplicaScenes", "FisheyeViews", "FrameBudgetBatchSampler",
    "ImageFolders", "PointOdysseyScenes", "ResumableDataLoader", "SINTEL_SEQUENCES", "ScanNetPPDslrScenes",
    "SceneConfig", "SceneDataModule", "SceneMixture", "SintelScenes", "SyntheticScenes", "TUM_DYNAMIC_SEQUENCES", "TumDynamicScenes",
    "render_scene",
]
