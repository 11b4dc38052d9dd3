"""Dynamic point tracking: a CoTracker2-style tracker on VGGT features (the paper's Table 8).

- :class:`TrackingTask`: the LightningModule (``recipes/tracking.yaml``).
- :class:`VGGTTrackingFeatures`: VGGT as CoTracker's ``fnet`` (clip in, ``[B, T, 128, H/4, W/4]`` out);
  :class:`CoTrackerFnetAdapter` gives it the official CoTracker code's calling convention.
- :class:`CoTracker2Tracker`, :class:`CoTrackerConfig`, :func:`load_cotracker2_weights`: the tracker.
- Data (:class:`KubricMovifDataset`, :class:`TapVidDataset`, and three generators with exact tracks:
  :class:`SyntheticTracks`, :class:`SpriteTracks`, :class:`PhotoWarpTracks`), losses, TAP-Vid metrics,
  and the predict path's :class:`VideoQueries` / :class:`TrackWriter`.
"""

from .cotracker import CoTracker2Tracker, CoTrackerConfig, PerFrameEncoder, WindowPredictions, load_cotracker2_weights
from .data import KubricMovifDataset, SyntheticTracks, TapVidDataset
from .features import CoTrackerFnetAdapter, VGGTTrackingFeatures
from .losses import cotracker2_losses
from .metrics import TapVidMetrics, compute_tapvid_metrics
from .photo_warps import PhotoWarpTracks
from .render import TrackWriter, VideoQueries, compare_tracks, draw_tracks, write_mp4
from .sprites import SpriteTracks
from .tapvid_file import write_tapvid
from .task import TrackingTask

__all__ = ["CoTracker2Tracker", "CoTrackerConfig", "CoTrackerFnetAdapter", "KubricMovifDataset", "PerFrameEncoder",
           "PhotoWarpTracks", "SpriteTracks", "SyntheticTracks", "TapVidDataset", "TapVidMetrics", "TrackWriter",
           "TrackingTask", "VGGTTrackingFeatures", "VideoQueries", "WindowPredictions", "compare_tracks",
           "compute_tapvid_metrics", "cotracker2_losses", "draw_tracks", "load_cotracker2_weights", "write_mp4",
           "write_tapvid"]
