"""VGGT's training losses: camera, depth, point map and track, as in the paper and the reference training code.

Shared by every task that supervises VGGT's own outputs (geometry, fisheye, dynamic, and the next one): a task
composes these terms in its loss module and copies no rule. All losses expect ground truth already normalised by
:func:`vggt_ft.supervision.normalize.normalize_scene`
(frame 0's camera frame, unit mean point distance): that is the frame and scale VGGT predicts in.

Facts followed from the reference (``training/loss.py``, ``training/config/default.yaml``):

- camera: L1 (default; the paper says Huber, the reference found L1 more stable) on the 9-d pose encoding per
  refinement iteration ``i`` of ``n``, weighted ``gamma^(n-1-i)`` with ``gamma = 0.6`` and divided by ``n``;
  translation / rotation / FoV weighted 1 / 1 / 0.5; per-element translation error clamped at 100; only scenes
  whose frame 0 has more than ``min_valid_pixels`` (100) valid pixels count; term weight 5.
- depth / point: per valid pixel ``r = ||pred - gt||`` over channels, the aleatoric term ``gamma r c - alpha log c``
  (``alpha = 0.2``), both the aleatoric and the plain ``r`` means enter the loss, plus a gradient term. The 0.98
  quantile filter runs on the flat vector of **valid pixels of the whole batch** (not per frame), separately for
  the aleatoric and the plain term, only with more than 1000 values, after clamping values at 100. Depth's
  gradient term is the masked L1 of finite differences of the residual over 4 scales (``"grad"``); the point
  map's is the normal-consistency term over 3 scales (``"normal"``, the reference's commented-out point config;
  ``default.yaml`` disables the point loss).
- track (the reference's uncleaned code): L1 over refinement iterations weighted ``0.8^(n-1-i)``, on points
  visible in the query frame 0 and the target frame; visibility BCE and confidence BCE (target: within 3 px of
  the last iteration) over tracks visible in frame 0; weight 0.05 as in the paper.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from vggt_ft.cameras import extri_intri_to_pose_encoding

__all__ = [
    "aleatoric_loss",
    "camera_loss",
    "dense_loss_terms",
    "filter_by_quantile",
    "gradient_loss",
    "normal_loss",
    "regression_loss",
    "track_loss",
    "zero_loss",
]

_HARD_MAX = 100.0  # the reference's clamp on per-element losses


def zero_loss(like: Tensor) -> Tensor:
    """A zero that keeps ``like`` in the graph, so DDP sees every parameter used."""
    return (like * 0).sum()


def _finite(x: Tensor, hard_max: float | None = _HARD_MAX) -> Tensor:
    """Non-finite entries to 0, then clamp to ``[-hard_max, hard_max]`` (the reference's ``check_and_fix_inf_nan``)."""
    x = torch.where(torch.isfinite(x), x, torch.zeros((), dtype=x.dtype, device=x.device))
    return x if hard_max is None else x.clamp(-hard_max, hard_max)


# ----------------------------------------------------------------------------------------------------------------
# camera
def camera_loss(
    pose_enc_list: Sequence[Tensor],
    gt_extrinsics: Tensor,
    gt_intrinsics: Tensor,
    image_hw: Sequence[int],
    *,
    scene_mask: Tensor | None = None,
    loss_type: str = "l1",
    gamma: float = 0.6,
    weight_trans: float = 1.0,
    weight_rot: float = 1.0,
    weight_fov: float = 0.5,
    huber_delta: float = 1.0,
) -> dict[str, Tensor]:
    """Pose-encoding loss over all refinement iterations.

    Args:
        pose_enc_list: ``n`` tensors ``[B, S, 9]`` (translation, quaternion xyzw, FoV h/w in radians), first to last.
        gt_extrinsics: ``[B, S, 3, 4]`` OpenCV camera-from-world, normalised; ``gt_intrinsics [B, S, 3, 3]`` pixels.
        image_hw: ``(H, W)`` in pixels, for the ground-truth FoV.
        scene_mask: bool ``[B]``, scenes that count (default all).
        loss_type: ``"l1"`` or ``"huber"`` (element-wise, ``huber_delta``).
        gamma: iteration ``i`` of ``n`` is weighted ``gamma^(n-1-i)`` (the last weighs 1); the sum is divided by ``n``.

    Returns:
        ``loss_camera = weight_trans * loss_T + weight_rot * loss_R + weight_fov * loss_FL`` and the three parts
        (each the weighted iteration average of the element-wise mean).
    """
    if len(pose_enc_list) == 0:
        raise ValueError("pose_enc_list must hold at least one [B, S, 9] pose encoding")
    if loss_type not in ("l1", "huber"):
        raise ValueError(f"loss_type must be 'l1' or 'huber', got {loss_type!r}")
    gt = extri_intri_to_pose_encoding(gt_extrinsics, gt_intrinsics, image_hw)
    for i, pred in enumerate(pose_enc_list):
        if pred.shape != gt.shape:
            raise ValueError(f"pose_enc_list[{i}] must have shape {list(gt.shape)} (from the ground truth), "
                             f"got {list(pred.shape)}")
    if scene_mask is None:
        scene_mask = torch.ones(gt.shape[0], dtype=torch.bool, device=gt.device)
    n = len(pose_enc_list)
    any_scene = bool(scene_mask.any())
    parts = {"loss_T": 0.0, "loss_R": 0.0, "loss_FL": 0.0}
    for i, pred in enumerate(pose_enc_list):
        weight = gamma ** (n - 1 - i)
        pred = pred.float()
        if not any_scene:
            for key in parts:
                parts[key] = parts[key] + zero_loss(pred)
            continue
        p, g = pred[scene_mask], gt[scene_mask]
        if loss_type == "l1":
            err = (p - g).abs()
        else:
            err = F.huber_loss(p, g, reduction="none", delta=huber_delta)
        err = _finite(err)
        # The reference clamps the translation error at 100 before averaging (huge early errors would dominate).
        parts["loss_T"] = parts["loss_T"] + weight * err[..., :3].clamp(max=_HARD_MAX).mean()
        parts["loss_R"] = parts["loss_R"] + weight * err[..., 3:7].mean()
        parts["loss_FL"] = parts["loss_FL"] + weight * err[..., 7:].mean()
    out = {key: value / n for key, value in parts.items()}
    out["loss_camera"] = weight_trans * out["loss_T"] + weight_rot * out["loss_R"] + weight_fov * out["loss_FL"]
    return out


# ----------------------------------------------------------------------------------------------------------------
# dense regression
def aleatoric_loss(residual: Tensor, conf: Tensor, alpha: float = 0.2, gamma: float = 1.0) -> Tensor:
    """``gamma * residual * conf - alpha * log(conf)``, element-wise (same shape).

    For a fixed residual ``r > 0`` it is minimised at ``conf = alpha / (gamma r)`` with value
    ``alpha (1 - log(alpha / (gamma r)))``; VGGT's confidences are ``1 + exp(x) > 1``, so for ``r >= alpha / gamma``
    the minimum over the reachable range is at ``conf -> 1`` (value ``gamma r``).
    """
    return gamma * residual * conf - alpha * torch.log(conf)


def filter_by_quantile(values: Tensor, quantile: float, min_elements: int = 1000,
                       hard_max: float = _HARD_MAX, weights: Tensor | None = None) -> Tensor:
    """Drop the largest values: keep those strictly below the ``quantile`` of ``values`` (flat ``[N]``).

    ``weights [N]``: returned values are multiplied by them *after* the filter has chosen on the unweighted values,
    so that up-weighting a pixel class cannot push it into the discarded tail.

    As the reference: values are first clamped at ``hard_max``; the threshold is the order statistic
    ``k = round(quantile (N - 1)) + 1`` ("nearest"); nothing is filtered with ``N <= min_elements``, and the
    unfiltered (clamped) values are returned when ``min_elements`` or fewer would remain.
    """
    if not 0.0 < quantile <= 1.0:
        raise ValueError(f"quantile must be in (0, 1], got {quantile}")
    values = values.reshape(-1)
    weights = torch.ones_like(values) if weights is None else weights.reshape(-1).to(values.dtype)
    if values.numel() <= min_elements:
        return values * weights
    values = values.clamp(max=hard_max)
    k = int(round(quantile * (values.numel() - 1))) + 1
    threshold = torch.kthvalue(values.detach(), k).values.clamp(max=hard_max)
    keep = values < threshold
    if int(keep.sum()) > min_elements:
        return values[keep] * weights[keep]
    return values * weights


def gradient_loss(pred: Tensor, gt: Tensor, mask: Tensor, conf: Tensor | None = None,
                  alpha: float = 0.2, gamma: float = 1.0) -> Tensor:
    """Masked L1 of the horizontal and vertical finite differences of the residual ``pred - gt``.

    Args:
        pred, gt: ``[N, H, W, C]``; mask: bool ``[N, H, W]``; conf: optional ``[N, H, W]`` (aleatoric weighting of
        each difference with the confidence of its second pixel, as the reference).

    Returns:
        scalar: (sum over valid neighbour pairs and channels, differences clamped at 100) / (valid pixels x C);
        0 (in the graph) without valid pixels.
    """
    m = mask[..., None].to(pred.dtype).expand_as(pred)
    diff = (pred - gt) * m
    grad_x = (diff[:, :, 1:] - diff[:, :, :-1]).abs() * (m[:, :, 1:] * m[:, :, :-1])
    grad_y = (diff[:, 1:] - diff[:, :-1]).abs() * (m[:, 1:] * m[:, :-1])
    grad_x, grad_y = grad_x.clamp(max=_HARD_MAX), grad_y.clamp(max=_HARD_MAX)
    if conf is not None:
        c = conf[..., None].expand_as(pred)
        grad_x = aleatoric_loss(grad_x, c[:, :, 1:], alpha, gamma)
        grad_y = aleatoric_loss(grad_y, c[:, 1:], alpha, gamma)
    divisor = m.sum()
    if divisor == 0:
        return zero_loss(pred)
    return (grad_x.sum() + grad_y.sum()) / divisor


def _point_map_normals(points: Tensor, mask: Tensor, eps: float) -> tuple[Tensor, Tensor]:
    """Unit normals ``[4, N, H, W, 3]`` from the 4 cross products of neighbour directions, and their validity."""
    pts = F.pad(points.permute(0, 3, 1, 2), (1, 1, 1, 1)).permute(0, 2, 3, 1)
    m = F.pad(mask, (1, 1, 1, 1), value=False)
    centre = pts[:, 1:-1, 1:-1]
    up, down = pts[:, :-2, 1:-1] - centre, pts[:, 2:, 1:-1] - centre
    left, right = pts[:, 1:-1, :-2] - centre, pts[:, 1:-1, 2:] - centre
    mc, mu, md, ml, mr = m[:, 1:-1, 1:-1], m[:, :-2, 1:-1], m[:, 2:, 1:-1], m[:, 1:-1, :-2], m[:, 1:-1, 2:]
    normals = torch.stack([
        torch.cross(up, left, dim=-1), torch.cross(left, down, dim=-1),
        torch.cross(down, right, dim=-1), torch.cross(right, up, dim=-1),
    ])
    valids = torch.stack([mc & mu & ml, mc & ml & md, mc & md & mr, mc & mr & mu])
    return F.normalize(normals, dim=-1, eps=eps), valids


def normal_loss(pred: Tensor, gt: Tensor, mask: Tensor, conf: Tensor | None = None,
                alpha: float = 0.2, gamma: float = 1.0, eps: float = 1e-8) -> Tensor:
    """Mean ``1 - cos`` between predicted and ground-truth point-map normals.

    Args:
        pred, gt: point maps ``[N, H, W, 3]``; mask: bool ``[N, H, W]``; conf: optional ``[N, H, W]`` (aleatoric
        weighting with the centre pixel's confidence).

    Returns:
        scalar over the (4 directions x pixels) whose three pixels are valid; 0 (in the graph) with fewer than 10.
    """
    with torch.autocast(device_type=pred.device.type, enabled=False):
        pred_n, pred_v = _point_map_normals(pred.float(), mask, eps)
        gt_n, gt_v = _point_map_normals(gt.float(), mask, eps)
    valid = pred_v & gt_v
    if int(valid.sum()) < 10:
        return zero_loss(pred)
    cos = (pred_n[valid] * gt_n[valid]).sum(dim=-1).clamp(-1 + eps, 1 - eps)
    loss = _finite(1 - cos)
    if conf is not None:
        loss = aleatoric_loss(loss, conf[None].expand(4, *conf.shape)[valid], alpha, gamma)
    return loss.mean()


_GRADIENT_TERMS = {"grad": (gradient_loss, 4), "normal": (normal_loss, 3)}  # the reference's scale counts


def dense_loss_terms(name: str, pred: Tensor, conf: Tensor, gt: Tensor, valid: Tensor, *, min_valid_pixels: int,
                     **kwargs) -> dict[str, Tensor]:
    """:func:`regression_loss` as named terms ``loss_{conf,reg,grad}_<name>`` and their sum ``loss_<name>``.

    With fewer than ``min_valid_pixels`` valid pixels (reference: 100) the terms are zeros that keep ``pred`` and
    ``conf`` in the graph, so DDP sees every parameter used. ``kwargs`` go to :func:`regression_loss`.
    """
    if int(valid.sum()) < min_valid_pixels:
        zero = zero_loss(pred) + zero_loss(conf)
        parts = (zero, zero, zero)
    else:
        parts = regression_loss(pred.float(), gt.float(), valid, conf.float(), **kwargs)
    out = {f"loss_{k}_{name}": v for k, v in zip(("conf", "reg", "grad"), parts)}
    out[f"loss_{name}"] = parts[0] + parts[1] + parts[2]
    return out


def regression_loss(
    pred: Tensor,
    gt: Tensor,
    valid: Tensor,
    conf: Tensor,
    *,
    alpha: float = 0.2,
    gamma: float = 1.0,
    gradient: str | None = "grad",
    gradient_conf: bool = False,
    valid_range: float = 0.98,
    min_elements: int = 1000,
    conf_weight: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Aleatoric, plain and gradient regression terms of a dense prediction.

    Args:
        pred, gt: ``[B, S, H, W, C]`` (depth ``C = 1``, points ``C = 3``); valid: bool ``[B, S, H, W]``;
        conf: ``[B, S, H, W]`` (> 0).
        gradient: ``"grad"`` (finite differences, 4 scales), ``"normal"`` (normals, 3 scales) or ``None``.
        gradient_conf: weight the gradient term with the confidence too (the paper's formula; off in the
            reference's default config).
        valid_range: quantile for :func:`filter_by_quantile` (<= 0 or >= 1 disables it).
        conf_weight: optional ``[B, S, H, W]`` weights (>= 0) of the aleatoric term per pixel, normalised to mean 1
            over the valid pixels: St4RTrack-style reweighting, so that a pixel class the model would rather give
            low confidence (moving things) is not ignored. ``None``: the reference's unweighted loss.

    Returns:
        ``(loss_conf, loss_reg, loss_grad)`` scalars; the residual is the L2 norm over channels at valid pixels.
    """
    if pred.ndim != 5 or pred.shape != gt.shape:
        raise ValueError(f"pred and gt must both be [B, S, H, W, C], got {list(pred.shape)} and {list(gt.shape)}")
    if valid.shape != pred.shape[:-1] or conf.shape != pred.shape[:-1]:
        raise ValueError(
            f"valid {list(valid.shape)} and conf {list(conf.shape)} must be [B, S, H, W] = {list(pred.shape[:-1])}"
        )
    if gradient is not None and gradient not in _GRADIENT_TERMS:
        raise ValueError(f"gradient must be one of {sorted(_GRADIENT_TERMS)} or None, got {gradient!r}")
    valid = valid.bool()
    # Invalid ground truth may be NaN/inf: zero it so masked products stay finite.
    gt = torch.where(valid[..., None] & torch.isfinite(gt), gt, torch.zeros((), dtype=gt.dtype, device=gt.device))

    residual = _finite(torch.linalg.vector_norm(gt[valid] - pred[valid], dim=-1))
    loss_conf = _finite(aleatoric_loss(residual, conf[valid], alpha, gamma))
    weight = None
    if conf_weight is not None and residual.numel() > 0:
        weight = conf_weight[valid].to(loss_conf.dtype)
        weight = weight / weight.mean().clamp_min(1e-12)
    if residual.numel() == 0:
        loss_conf = loss_reg = zero_loss(pred)
    else:
        if 0 < valid_range < 1:
            loss_conf = filter_by_quantile(loss_conf, valid_range, min_elements, weights=weight)
            residual = filter_by_quantile(residual, valid_range, min_elements)
        elif weight is not None:
            loss_conf = loss_conf * weight
        loss_conf, loss_reg = loss_conf.mean(), residual.mean()

    if gradient is None:
        loss_grad = zero_loss(pred)
    else:
        fn, scales = _GRADIENT_TERMS[gradient]
        b, s, h, w, c = pred.shape
        flat_p, flat_g, flat_m = pred.reshape(b * s, h, w, c), gt.reshape(b * s, h, w, c), valid.reshape(b * s, h, w)
        flat_c = conf.reshape(b * s, h, w) if gradient_conf else None
        loss_grad = 0.0
        for scale in range(scales):
            step = 2**scale  # coarser scales see longer-range structure
            sub_c = flat_c[:, ::step, ::step] if flat_c is not None else None
            loss_grad = loss_grad + fn(flat_p[:, ::step, ::step], flat_g[:, ::step, ::step], flat_m[:, ::step, ::step],
                                       sub_c, alpha=alpha, gamma=gamma)
        loss_grad = loss_grad / scales
    return loss_conf, loss_reg, loss_grad


# ----------------------------------------------------------------------------------------------------------------
# tracks
def _bce_prob(prob: Tensor, target: Tensor, eps: float = 1e-6) -> Tensor:
    """BCE of probabilities, via logits so it is safe under autocast and finite at 0 / 1."""
    return F.binary_cross_entropy_with_logits(torch.logit(prob.float(), eps=eps), target.float())


def track_loss(
    track_list: Sequence[Tensor],
    gt_tracks: Tensor,
    gt_visibility: Tensor,
    vis: Tensor | None = None,
    conf: Tensor | None = None,
    *,
    gamma: float = 0.8,
    conf_radius: float = 3.0,
) -> dict[str, Tensor]:
    """Track regression over refinement iterations, visibility and confidence.

    Args:
        track_list: ``n`` tensors ``[B, S, N, 2]`` pixels, first to last iteration (queries in frame 0).
        gt_tracks: ``[B, S, N, 2]`` pixels; gt_visibility: bool ``[B, S, N]``.
        vis, conf: predicted probabilities ``[B, S, N]`` (the model applies the sigmoid), optional.
        gamma: iteration ``i`` of ``n`` is weighted ``gamma^(n-1-i)``; the sum is divided by ``n``.
        conf_radius: the confidence target is "last iteration within this many pixels of the ground truth".

    Returns:
        ``loss_track_l1`` (mean L1 over the 2 coordinates, on points visible in frame 0 and in the frame), and
        ``loss_vis`` / ``loss_track_conf`` (BCE over all frames of tracks visible in frame 0) when ``vis`` / ``conf``
        are given.
    """
    if len(track_list) == 0:
        raise ValueError("track_list must hold at least one [B, S, N, 2] track prediction")
    if gt_tracks.ndim != 4 or gt_tracks.shape[-1] != 2 or gt_visibility.shape != gt_tracks.shape[:-1]:
        raise ValueError(
            f"tracks must be [B, S, N, 2] and track_visibility [B, S, N], got {list(gt_tracks.shape)} and "
            f"{list(gt_visibility.shape)}"
        )
    for i, pred in enumerate(track_list):
        if pred.shape != gt_tracks.shape:
            raise ValueError(f"track_list[{i}] must have shape {list(gt_tracks.shape)} (the ground truth), "
                             f"got {list(pred.shape)}")
    visible = gt_visibility.bool()
    # Only tracks whose query (frame 0) is visible are supervised at all.
    queried = visible[:, :1].expand_as(visible)
    supervised = queried & visible
    n = len(track_list)
    gt_tracks = _finite(gt_tracks, None)
    loss = 0.0
    for i, pred in enumerate(track_list):
        err = _finite((pred.float() - gt_tracks).abs().mean(dim=-1), None)
        # The reference needs more than 2 points for a meaningful mean.
        term = err[supervised].mean() if int(supervised.sum()) > 2 else zero_loss(err)
        loss = loss + gamma ** (n - 1 - i) * term
    out = {"loss_track_l1": loss / n}
    any_query = bool(queried.any())
    if vis is not None:
        out["loss_vis"] = _finite(_bce_prob(vis[queried], visible[queried]), None) if any_query else zero_loss(vis)
    if conf is not None:
        near = (gt_tracks - track_list[-1].detach().float()).norm(dim=-1) < conf_radius
        out["loss_track_conf"] = _finite(_bce_prob(conf[queried], near[queried]), None) if any_query else zero_loss(conf)
    return out
