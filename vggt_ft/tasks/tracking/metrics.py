"""TAP-Vid point-tracking metrics: occlusion accuracy, <delta^x, Jaccard at 1/2/4/8/16 px and their averages.

:func:`compute_tapvid_metrics` follows TAP-Vid's reference function (same signature, numpy arrays, layout
``[B, N, T]`` and query points ``(t, y, x)``); :class:`TapVidMetrics` wraps it as a torchmetrics ``Metric`` taking
the toolkit's layout (``[B, T, N]``, queries ``(t, x, y)``).

Protocol facts:

- The benchmark numbers are computed in a 256x256 pixel grid: tracks predicted at another resolution are
  rescaled by ``256 / size`` per axis before thresholding.
- ``"first"`` query mode evaluates only the frames strictly after the query frame (the tracks are known occluded
  before it); ``"strided"`` evaluates every frame except the query frame.
- A point is "within delta" when its squared distance is strictly below ``delta**2``; Jaccard counts a true
  positive where ground truth and prediction are both visible and the point is within delta, a false positive
  where the prediction is visible but ground truth is occluded or the point is too far.
- Scores are per video (means over that video's evaluated points); the benchmark averages videos.
- Predicted visibility probabilities count as visible above ``visibility_threshold``, 0.9 by default: the value
  CoTracker2's TAP-Vid evaluator uses (github facebookresearch/co-tracker, branch ``cotracker2v1_release``,
  ``cotracker/evaluation/core/evaluator.py``, ``Evaluator.compute_metrics``: ``thr = 0.9``,
  ``pred_visibility > thr``).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

import numpy as np
import torch
from torchmetrics import Metric

__all__ = ["DEFAULT_VISIBILITY_THRESHOLD", "THRESHOLDS", "TAPVID_SIZE", "TapVidMetrics", "compute_tapvid_metrics",
           "static_baseline", "summarize"]

THRESHOLDS = (1, 2, 4, 8, 16)  # pixels, in the 256x256 grid
TAPVID_SIZE = (256, 256)  # (H, W) of the evaluation protocol
_QUERY_MODES = ("first", "strided")
# CoTracker2's TAP-Vid evaluator thresholds visibility probabilities at 0.9 (github facebookresearch/co-tracker,
# branch cotracker2v1_release, cotracker/evaluation/core/evaluator.py: `thr = 0.9`, `pred_visibility > thr`).
DEFAULT_VISIBILITY_THRESHOLD = 0.9


def _eval_frames(query_frame: np.ndarray, num_frames: int, query_mode: str) -> np.ndarray:
    """Evaluated frames ``[B, N, T]`` bool of integer query frames ``[B, N]``."""
    t = np.arange(num_frames)
    q = query_frame[..., None]
    if query_mode == "first":
        return t > q
    if query_mode == "strided":
        return t != q
    raise ValueError(f"query_mode must be one of {_QUERY_MODES}, got {query_mode!r}")


def compute_tapvid_metrics(
    query_points: np.ndarray,
    gt_occluded: np.ndarray,
    gt_tracks: np.ndarray,
    pred_occluded: np.ndarray,
    pred_tracks: np.ndarray,
    query_mode: str,
    get_trackwise_metrics: bool = False,
) -> dict[str, np.ndarray]:
    """TAP-Vid metrics per video.

    Args:
        query_points: ``[B, N, 3]`` as ``(t, y, x)`` (only ``t`` is used; it is rounded to the nearest frame).
        gt_occluded: ``[B, N, T]`` bool, True = occluded.
        gt_tracks: ``[B, N, T, 2]`` pixels ``(x, y)`` in the 256x256 grid.
        pred_occluded: ``[B, N, T]`` bool predictions.
        pred_tracks: ``[B, N, T, 2]`` predictions.
        query_mode: ``"first"`` (frames after the query frame) or ``"strided"`` (all but the query frame).
        get_trackwise_metrics: return ``[B, N]`` per-track scores instead of ``[B]``.

    Returns:
        ``occlusion_accuracy``, ``pts_within_{1,2,4,8,16}``, ``jaccard_{1,2,4,8,16}``, ``average_jaccard``,
        ``average_pts_within_thresh``: float arrays ``[B]`` (``[B, N]`` trackwise). A video with no evaluated
        (or no visible) point yields NaN, as the reference does.
    """
    gt_occluded = np.asarray(gt_occluded, dtype=bool)
    pred_occluded = np.asarray(pred_occluded, dtype=bool)
    gt_tracks = np.asarray(gt_tracks, dtype=np.float64)
    pred_tracks = np.asarray(pred_tracks, dtype=np.float64)
    query_points = np.asarray(query_points)
    if gt_occluded.ndim != 3:
        raise ValueError(f"gt_occluded must be [B, N, T], got shape {gt_occluded.shape}")
    B, N, T = gt_occluded.shape
    for name, arr, shape in (("pred_occluded", pred_occluded, (B, N, T)), ("gt_tracks", gt_tracks, (B, N, T, 2)),
                             ("pred_tracks", pred_tracks, (B, N, T, 2)), ("query_points", query_points, (B, N, 3))):
        if arr.shape != shape:
            raise ValueError(f"{name} must have shape {shape} (from gt_occluded [B, N, T]), got {arr.shape}")

    axes = (2,) if get_trackwise_metrics else (1, 2)
    query_frame = np.round(query_points[..., 0]).astype(np.int64)
    evaluated = _eval_frames(query_frame, T, query_mode)
    visible = ~gt_occluded
    pred_visible = ~pred_occluded

    def _count(mask: np.ndarray) -> np.ndarray:
        return np.sum(mask & evaluated, axis=axes)

    out: dict[str, np.ndarray] = {}
    with np.errstate(invalid="ignore", divide="ignore"):  # empty videos give NaN, like the reference
        out["occlusion_accuracy"] = _count(pred_occluded == gt_occluded) / np.sum(evaluated, axis=axes)
        sq_dist = np.sum((pred_tracks - gt_tracks) ** 2, axis=-1)
        num_visible = _count(visible)
        within_all, jaccard_all = [], []
        for thresh in THRESHOLDS:
            within = sq_dist < thresh**2
            correct = within & visible
            frac = _count(correct) / num_visible
            true_pos = _count(correct & pred_visible)
            # TP + FN is every visible ground-truth point; FP is predicted visible but occluded or too far.
            false_pos = _count(pred_visible & (~visible | ~within))
            jac = true_pos / (num_visible + false_pos)
            out[f"pts_within_{thresh}"] = frac
            out[f"jaccard_{thresh}"] = jac
            within_all.append(frac)
            jaccard_all.append(jac)
        out["average_jaccard"] = np.mean(np.stack(jaccard_all, axis=-1), axis=-1)
        out["average_pts_within_thresh"] = np.mean(np.stack(within_all, axis=-1), axis=-1)
    return out


_KEYS = (["average_jaccard", "average_pts_within_thresh", "occlusion_accuracy"]
         + [f"jaccard_{t}" for t in THRESHOLDS] + [f"pts_within_{t}" for t in THRESHOLDS])
_ALIASES = {"AJ": "average_jaccard", "delta_avg": "average_pts_within_thresh", "OA": "occlusion_accuracy"}


class TapVidMetrics(Metric):
    """TAP-Vid metrics accumulated per video and averaged over videos.

    ``update`` takes the toolkit's layout and rescales pixels from ``image_size`` (``(H, W)`` of the frames the
    tracks live in) to the 256x256 protocol grid. ``compute`` returns the mean over all videos seen of every key
    of :func:`compute_tapvid_metrics` plus the short names ``AJ`` (average_jaccard), ``delta_avg``
    (average_pts_within_thresh) and ``OA`` (occlusion_accuracy), as 0-d float tensors in [0, 1]. Videos whose
    score is NaN (no evaluated/visible point) are left out of that key's mean.

    Args:
        query_mode: ``"first"`` or ``"strided"``.
        image_size: default ``(H, W)`` of the input pixel grid; ``update`` may override it per call.
        visibility_threshold: a predicted visibility probability ``p`` counts as visible where ``p >
            visibility_threshold`` (boolean predictions are taken as they are). Default 0.9, CoTracker2's TAP-Vid
            evaluator's ``thr`` (co-tracker, branch ``cotracker2v1_release``,
            ``cotracker/evaluation/core/evaluator.py``); must lie in [0, 1).
    """

    full_state_update = False
    higher_is_better = True

    def __init__(self, query_mode: str = "first", image_size: Sequence[int] = TAPVID_SIZE,
                 visibility_threshold: float = DEFAULT_VISIBILITY_THRESHOLD, **kwargs) -> None:
        super().__init__(**kwargs)
        if query_mode not in _QUERY_MODES:
            raise ValueError(f"query_mode must be one of {_QUERY_MODES}, got {query_mode!r}")
        self.query_mode = query_mode
        self.visibility_threshold = visibility_threshold
        self.image_size = (int(image_size[0]), int(image_size[1]))
        for key in _KEYS:
            self.add_state(key, default=[], dist_reduce_fx="cat")

    @property
    def visibility_threshold(self) -> float:
        """Probabilities above it count as visible; checked wherever it is set, at construction or later."""
        return self._visibility_threshold

    @visibility_threshold.setter
    def visibility_threshold(self, value: float) -> None:
        if not 0.0 <= float(value) < 1.0:
            raise ValueError(f"visibility_threshold must lie in [0, 1) (a probability above it counts as visible), "
                             f"got {value!r}")
        self._visibility_threshold = float(value)

    @torch.no_grad()
    def update(self, queries: torch.Tensor, gt_tracks: torch.Tensor, gt_visible: torch.Tensor,
               pred_tracks: torch.Tensor, pred_visible: torch.Tensor,
               image_size: Sequence[int] | None = None) -> None:
        """Add a batch of videos.

        Args:
            queries: ``[B, N, 3]`` ``(t, x, y)``, t a frame index, x/y pixels.
            gt_tracks, pred_tracks: ``[B, T, N, 2]`` pixels ``(x, y)`` in an ``image_size`` grid.
            gt_visible: ``[B, T, N]`` bool (True = visible).
            pred_visible: ``[B, T, N]`` bool, or probabilities: visible where ``> visibility_threshold``.
            image_size: ``(H, W)`` of the pixel grid (default: the constructor's).
        """
        H, W = image_size if image_size is not None else self.image_size
        if gt_tracks.ndim != 4 or gt_tracks.shape[-1] != 2:
            raise ValueError(f"gt_tracks must be [B, T, N, 2], got shape {tuple(gt_tracks.shape)}")
        B, T, N, _ = gt_tracks.shape
        for name, x, shape in (("pred_tracks", pred_tracks, (B, T, N, 2)), ("gt_visible", gt_visible, (B, T, N)),
                               ("pred_visible", pred_visible, (B, T, N)), ("queries", queries, (B, N, 3))):
            if tuple(x.shape) != shape:
                raise ValueError(f"{name} must have shape {shape} (from gt_tracks [B, T, N, 2]), got "
                                 f"{tuple(x.shape)}")
        scale = np.array([TAPVID_SIZE[1] / W, TAPVID_SIZE[0] / H])
        pred_vis = pred_visible if pred_visible.dtype == torch.bool else pred_visible > self.visibility_threshold
        to_np = lambda x: x.detach().cpu().double().numpy()  # noqa: E731
        result = compute_tapvid_metrics(
            query_points=to_np(queries)[..., [0, 2, 1]],  # (t, x, y) -> TAP-Vid's (t, y, x)
            gt_occluded=~gt_visible.detach().cpu().bool().numpy().transpose(0, 2, 1),
            gt_tracks=to_np(gt_tracks).transpose(0, 2, 1, 3) * scale,
            pred_occluded=~pred_vis.detach().cpu().bool().numpy().transpose(0, 2, 1),
            pred_tracks=to_np(pred_tracks).transpose(0, 2, 1, 3) * scale,
            query_mode=self.query_mode,
        )
        for key in _KEYS:
            getattr(self, key).append(torch.as_tensor(result[key], dtype=torch.float64, device=self.device))

    def compute(self) -> dict[str, torch.Tensor]:
        out: dict[str, torch.Tensor] = {}
        for key in _KEYS:
            values = getattr(self, key)
            values = torch.cat(values) if isinstance(values, list) and values else values
            if isinstance(values, list) or values.numel() == 0:
                out[key] = torch.tensor(float("nan"), dtype=torch.float64)
            else:
                out[key] = values.nanmean()
        for short, key in _ALIASES.items():
            out[short] = out[key]
        return out


def static_baseline(samples: Iterable[Mapping[str, torch.Tensor]]) -> dict[str, float]:
    """TAP-Vid metrics (``"first"`` mode) of "points do not move": each query's position copied to every frame,
    visible throughout. ``samples``: track samples (``video [T, 3, H, W]``, ``queries [N, 3]``, ``tracks [T, N, 2]``,
    ``visibility`` / ``valid [T, N]``); tracks never valid are left out, as evaluation does."""
    metric = TapVidMetrics("first")
    for s in samples:
        keep = s["valid"].any(0)
        q, T = s["queries"][keep][None], s["tracks"].shape[0]
        metric.update(q, s["tracks"][:, keep][None], (s["visibility"] & s["valid"])[:, keep][None],
                      q[:, None, :, 1:].expand(1, T, -1, -1), torch.ones(1, T, int(keep.sum())),
                      image_size=tuple(s["video"].shape[-2:]))
    return {k: float(v) for k, v in metric.compute().items()}


def summarize(results: Mapping[str, np.ndarray]) -> dict[str, float]:
    """Mean over videos of :func:`compute_tapvid_metrics`'s per-video arrays (the benchmark's numbers)."""
    return {key: float(np.nanmean(value)) for key, value in results.items()}

