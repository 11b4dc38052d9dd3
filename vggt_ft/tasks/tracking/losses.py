"""CoTracker2's training losses: gamma-weighted L1 over refinement iterations and a balanced visibility BCE.

What CoTracker2 (``cotracker2v1_release``) does, which these functions reproduce:

- Mask: ``valid`` (ground truth exists) times "frame >= the track's query frame" (:func:`query_frame_mask`;
  the query frame itself is included). Visibility does *not* enter the coordinate loss: occluded points after
  the query are supervised too.
- Coordinates: per iteration ``i`` of ``n``, the mean over x/y of ``|pred - gt|`` is averaged over the masked
  entries (``sum / (1e-6 + count)``), weighted ``gamma ** (n - 1 - i)`` (the last iteration weighs 1), summed,
  divided by ``n`` and by the number of tracks ``N``.
- Visibility: labels ``gt > 0.95`` positive, ``gt < 0.05`` negative; the masked mean of the positives' loss
  plus the masked mean of the negatives' loss, divided by ``N``. Training weighs it by 10.
- Sliding windows: windows of length ``S`` start every ``S // 2`` frames (:func:`sliding_windows`); the
  window losses are summed.

CoTracker2 feeds ``sigmoid`` outputs into a formula written for logits (``softplus(-label * x)``).
:func:`balanced_bce` takes ``from_logits=True`` for logits (that formula, a proper BCE); for probabilities,
``from_logits=False`` computes the proper BCE, while passing the probabilities with ``from_logits=True``
reproduces CoTracker2's numbers exactly.

:func:`correspondence_loss` is not CoTracker2's: an optional auxiliary loss on the feature maps themselves
(``TrackingTask(correspondence_weight=...)``), for backbones trained from scratch (see its docstring).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

from .cotracker_blocks import sample_points_3d

__all__ = ["balanced_bce", "correspondence_loss", "cotracker2_losses", "masked_mean", "query_frame_mask",
           "sequence_loss", "sliding_windows"]

EPS = 1e-6  # CoTracker2's masked-mean denominator guard


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``sum(x * mask) / (1e-6 + sum(mask))`` over all elements (``mask`` broadcast to ``x``)."""
    mask = mask.to(x.dtype).expand_as(x)
    return (x * mask).sum() / (EPS + mask.sum())


def query_frame_mask(query_frames: torch.Tensor, num_frames: int) -> torch.Tensor:
    """``[B, T, N]`` bool: frame ``t >= query_frames [B, N]`` (frame indices, rounded down like ``.long()``)."""
    t = torch.arange(num_frames, device=query_frames.device)
    return query_frames.long()[:, None, :] <= t[None, :, None]


def sliding_windows(num_frames: int, window_len: int) -> list[slice]:
    """CoTracker2's training windows: length ``window_len``, stride ``window_len // 2``, starts below
    ``num_frames - window_len // 2`` (the last window may be shorter than ``window_len``)."""
    if window_len < 2:
        raise ValueError(f"window_len must be >= 2, got {window_len}")
    step = window_len // 2
    return [slice(s, min(s + window_len, num_frames)) for s in range(0, num_frames - step, step)]


def _check(name: str, x: torch.Tensor, shape: Sequence[int]) -> None:
    if tuple(x.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {tuple(x.shape)}")


def sequence_loss(pred_list: Sequence[torch.Tensor], gt: torch.Tensor, valid: torch.Tensor, gamma: float = 0.8,
                  divide_by_num_tracks: bool = True) -> torch.Tensor:
    """Gamma-weighted L1 over refinement iterations (one window).

    Args:
        pred_list: per iteration ``[B, T, N, 2]`` pixels, the last one the final prediction.
        gt: ``[B, T, N, 2]`` pixels.
        valid: ``[B, T, N]`` mask of supervised entries (CoTracker2: ``valid & query_frame_mask``).
        gamma: iteration ``i`` of ``n`` weighs ``gamma ** (n - 1 - i)``.
        divide_by_num_tracks: divide by ``N`` as CoTracker2 does.

    Returns:
        0-d tensor, pixels (times ``1 / N``).
    """
    if len(pred_list) == 0:
        raise ValueError("pred_list is empty: expected one [B, T, N, 2] prediction per iteration")
    if gt.ndim != 4 or gt.shape[-1] != 2:
        raise ValueError(f"gt must be [B, T, N, 2], got shape {tuple(gt.shape)}")
    _check("valid", valid, gt.shape[:3])
    n = len(pred_list)
    loss = gt.new_zeros(())
    for i, pred in enumerate(pred_list):
        _check(f"pred_list[{i}]", pred, gt.shape)
        per_point = (pred - gt).abs().mean(dim=-1)  # [B, T, N]
        loss = loss + gamma ** (n - 1 - i) * masked_mean(per_point, valid)
    loss = loss / n
    return loss / gt.shape[2] if divide_by_num_tracks else loss


def balanced_bce(pred: torch.Tensor, gt_visible: torch.Tensor, valid: torch.Tensor, from_logits: bool = True,
                 divide_by_num_tracks: bool = True) -> torch.Tensor:
    """Balanced binary cross-entropy of visibility (one window): mean over positives + mean over negatives.

    Args:
        pred: ``[B, T, N]`` logits (``from_logits=True``) or probabilities in [0, 1].
        gt_visible: ``[B, T, N]`` bool or float; ``> 0.95`` is visible, ``< 0.05`` occluded, between is ignored.
        valid: ``[B, T, N]`` mask of supervised entries.
        divide_by_num_tracks: divide by ``N`` as CoTracker2 does.

    Returns:
        0-d tensor (nats, times ``1 / N``).
    """
    if pred.ndim != 3:
        raise ValueError(f"pred must be [B, T, N], got shape {tuple(pred.shape)}")
    _check("gt_visible", gt_visible, pred.shape)
    _check("valid", valid, pred.shape)
    gt = gt_visible.to(pred.dtype)
    pos = (gt > 0.95).to(pred.dtype)
    neg = (gt < 0.05).to(pred.dtype)
    if from_logits:
        # softplus(-label * x) with label = +-1: -log sigmoid(x) for positives, -log(1 - sigmoid(x)) for negatives.
        loss = F.softplus(-(2.0 * pos - 1.0) * pred)
    else:
        p = pred.clamp(1e-7, 1.0 - 1e-7)  # log(0) guard
        loss = -(pos * torch.log(p) + (1.0 - pos) * torch.log1p(-p))
    valid = valid.to(pred.dtype)
    out = masked_mean(loss, pos * valid) + masked_mean(loss, neg * valid)
    return out / pred.shape[2] if divide_by_num_tracks else out


def cotracker2_losses(coord_windows: Sequence[Sequence[torch.Tensor]], vis_windows: Sequence[torch.Tensor],
                      gt_tracks: torch.Tensor, gt_visible: torch.Tensor, valid: torch.Tensor,
                      query_frames: torch.Tensor, window_len: int, gamma: float = 0.8, vis_weight: float = 10.0,
                      vis_from_logits: bool = True) -> dict[str, torch.Tensor]:
    """Both losses over CoTracker2's sliding windows, summed over windows.

    Args:
        coord_windows: per window ``j`` (as :func:`sliding_windows` lists them), per iteration ``[B, S_j, N, 2]``.
        vis_windows: per window ``[B, S_j, N]`` visibility logits (or probabilities, see ``vis_from_logits``).
        gt_tracks: ``[B, T, N, 2]`` pixels; ``gt_visible``, ``valid``: ``[B, T, N]``.
        query_frames: ``[B, N]`` frame index of each track's query.
        window_len: ``S``.

    Returns:
        ``{"flow": ..., "visibility": vis_weight * ..., "total": flow + visibility}``, 0-d tensors.
    """
    B, T, N, _ = gt_tracks.shape
    windows = sliding_windows(T, window_len)
    if len(coord_windows) != len(windows) or len(vis_windows) != len(windows):
        raise ValueError(f"expected {len(windows)} windows for T={T}, window_len={window_len}; got "
                         f"{len(coord_windows)} coordinate and {len(vis_windows)} visibility windows")
    mask = valid.bool() & query_frame_mask(query_frames, T)
    flow = gt_tracks.new_zeros(())
    vis = gt_tracks.new_zeros(())
    for w, preds, vis_pred in zip(windows, coord_windows, vis_windows):
        flow = flow + sequence_loss(preds, gt_tracks[:, w], mask[:, w], gamma)
        vis = vis + balanced_bce(vis_pred, gt_visible[:, w], mask[:, w], from_logits=vis_from_logits)
    vis = vis_weight * vis
    return {"flow": flow, "visibility": vis, "total": flow + vis}


def correspondence_loss(fmaps: torch.Tensor, queries: torch.Tensor, gt_tracks: torch.Tensor, visible: torch.Tensor,
                        stride: int, temperature: float = 0.05) -> torch.Tensor:
    """Dense feature matching on the exact tracks: each query's feature against every cell of every other frame.

    Per track and frame where it is visible (its query frame left out), a cross-entropy over the frame's
    ``h * w`` cells of the cosine similarities between the track's feature at its query (bilinear) and each cell,
    divided by ``temperature``; the target is the cell nearest the ground-truth position. The mean over those
    entries. It trains the feature maps to tell a point from the rest of the frame, which CoTracker2's losses
    teach them only through the tracker: a backbone trained from scratch starts with features that are mostly a
    function of position, and the tracker trained on those learns to hold points still (issue 13).

    Args:
        fmaps: ``[B, T, C, h, w]`` the tracker's feature maps (CoTracker's convention: cell ``(i, j)`` sits at
            pixel ``(x, y) = (stride * j, stride * i)``, i.e. coordinates divided by ``stride``, corners aligned).
        queries: ``[B, N, 3]`` ``(t, x, y)``, t a frame index, x / y pixels.
        gt_tracks: ``[B, T, N, 2]`` pixels ``(x, y)``; ``visible``: ``[B, T, N]`` bool (visible and valid).
        stride: pixels per feature cell.
        temperature: softmax temperature of the cosine similarities.

    Returns:
        a 0-d tensor (0 when no entry is visible).
    """
    B, T, C, h, w = fmaps.shape
    N = queries.shape[1]
    _check("queries", queries, (B, N, 3))
    _check("gt_tracks", gt_tracks, (B, T, N, 2))
    _check("visible", visible, (B, T, N))
    if not temperature > 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    unit = F.normalize(fmaps.float(), dim=2)
    query_frame = queries[..., 0].round().long()  # [B, N]
    points = torch.cat([query_frame[..., None].to(unit.dtype), queries[..., 1:].to(unit.dtype) / stride], dim=-1)
    query_feats = F.normalize(sample_points_3d(unit, points), dim=-1)  # [B, N, C]
    mask = visible.bool() & (torch.arange(T, device=fmaps.device)[None, :, None] != query_frame[:, None, :])
    if not bool(mask.any()):
        return unit.sum() * 0.0  # keeps the graph (DDP expects every parameter's gradient)
    logits = torch.einsum("bnc,btchw->btnhw", query_feats, unit).flatten(3) / temperature  # [B, T, N, h * w]
    cell = (gt_tracks.float() / stride).round().long()
    target = cell[..., 1].clamp(0, h - 1) * w + cell[..., 0].clamp(0, w - 1)  # [B, T, N]
    return F.cross_entropy(logits[mask], target[mask])
