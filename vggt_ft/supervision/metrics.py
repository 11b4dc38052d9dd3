"""Evaluation metrics of VGGT's outputs, shared by the tasks: camera pose AUC, depth AbsRel / delta, point-map Chamfer
after Umeyama.

Every metric is a ``torchmetrics.Metric`` whose states are sums (``dist_reduce_fx="sum"``; int64 counts and float32
values, which every device holds), so they merge across ``update`` calls and DDP ranks; computation follows the
inputs' device (float64 where it has it). Results are fractions in [0, 1] (the paper prints them x100) or lengths in
the ground truth's unit.

Protocols:

- pose (paper Tables 1 and 6, following PoseDiffusion / VGGT's CO3D evaluation): for every frame pair ``i < j`` of a
  scene the relative pose ``E_i E_j^{-1}``; RRA error = geodesic angle between predicted and true relative
  rotations; RTA error = angle between the relative translations **up to sign** (``acos |cos|``, so in [0, 90]
  degrees, as the reference's squared dot product makes it); a zero-length translation gives 90 degrees.
  ``AUC@T`` = ``np.histogram`` of ``max(RRA, RTA)`` with bins ``0, 1, ..., T``, cumulative-summed and averaged:
  the mean over ``t = 1..T`` of the fraction of pairs with error ``< t`` (``<= T`` for the last bin, which numpy
  closes). ``RRA@T`` / ``RTA@T`` = fraction with error ``< T``.
- depth: the paper compares multi-view depth on DTU with point metrics (accuracy / completeness), not AbsRel;
  AbsRel and ``delta < 1.25`` are the usual monocular / video depth metrics (DUSt3R, MonST3R and VGGT follow-ups),
  there with median scaling because predictions are up to scale. Here: per-frame median alignment by default,
  metrics per frame over valid pixels, averaged over frames.
- point maps (paper Tables 2-3, ETH3D / DTU): predicted points aligned to the ground truth by Umeyama's
  similarity on the valid pixels' correspondences, then accuracy = mean distance pred -> nearest GT point,
  completeness = mean distance GT -> nearest predicted point, overall = their mean (Chamfer); per scene,
  averaged over scenes.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor
from torchmetrics import Metric

from vggt_ft.cameras import closed_form_inverse_se3, mat_to_quat

__all__ = [
    "CameraPoseAUC",
    "DepthMetrics",
    "PointMapMetrics",
    "nearest_neighbor_distances",
    "relative_pose_errors",
    "check_depth_align",
    "umeyama_alignment",
]


def _precise(device: torch.device) -> torch.dtype:
    # float64 for the geometry where the device has it (MPS does not).
    return torch.float32 if device.type == "mps" else torch.float64


def _check(name: str, x: Tensor, ndim: int, trailing: tuple[int, ...], expected: str) -> None:
    if x.ndim != ndim or tuple(x.shape[x.ndim - len(trailing):]) != trailing:
        raise ValueError(f"{name} must have shape {expected}, got {list(x.shape)}")


# ----------------------------------------------------------------------------------------------------------------
# camera pose
def relative_pose_errors(pred_extrinsics: Tensor, gt_extrinsics: Tensor,
                         translation_sign_ambiguity: bool = True) -> tuple[Tensor, Tensor]:
    """Relative rotation and translation-direction errors over all frame pairs ``i < j`` of each scene.

    Args:
        pred_extrinsics, gt_extrinsics: ``[B, S, 3, 4]`` OpenCV camera-from-world (any world frame / scale:
            relative poses do not depend on them).
        translation_sign_ambiguity: fold the translation angle into [0, 90] degrees as the reference does.

    Returns:
        ``(rra_deg, rta_deg)``, each ``[B, S (S - 1) / 2]`` in degrees (pairs in ``torch.combinations`` order).
    """
    _check("pred_extrinsics", pred_extrinsics, 4, (3, 4), "[B, S, 3, 4]")
    if gt_extrinsics.shape != pred_extrinsics.shape:
        raise ValueError(f"gt_extrinsics must have shape {list(pred_extrinsics.shape)} like the predictions, "
                         f"got {list(gt_extrinsics.shape)}")
    dtype = _precise(pred_extrinsics.device)
    S = pred_extrinsics.shape[1]
    i, j = torch.combinations(torch.arange(S, device=pred_extrinsics.device), 2).unbind(-1)

    def relative(ext: Tensor) -> tuple[Tensor, Tensor]:
        ext = ext.to(dtype)
        inv_j = closed_form_inverse_se3(ext[:, j])  # camera j -> world
        rot = ext[:, i, :, :3] @ inv_j[..., :3]
        trans = (ext[:, i, :, :3] @ inv_j[..., 3:]).squeeze(-1) + ext[:, i, :, 3]
        return rot, trans

    rot_p, t_p = relative(pred_extrinsics)
    rot_g, t_g = relative(gt_extrinsics)
    # Geodesic angle of R_gt^T R_pred from its quaternion: 2 atan2(|xyz|, |w|) is the reference's
    # arccos(2 <q_gt, q_pred>^2 - 1) without arccos' loss of precision near 0.
    q = mat_to_quat(rot_g.transpose(-1, -2) @ rot_p)
    rra = torch.rad2deg(2 * torch.atan2(q[..., :3].norm(dim=-1), q[..., 3].abs()))
    eps = 1e-15  # the reference's: a zero translation gets cos = 0, i.e. 90 degrees
    cos = ((t_p / (t_p.norm(dim=-1, keepdim=True) + eps)) * (t_g / (t_g.norm(dim=-1, keepdim=True) + eps))).sum(-1)
    cos = cos.abs() if translation_sign_ambiguity else cos
    rta = torch.rad2deg(torch.acos(cos.clamp(-1.0, 1.0)))
    # Non-finite errors count as failures (the reference's default_err).
    big = torch.full((), 1e6, dtype=dtype, device=rra.device)
    return torch.where(torch.isfinite(rra), rra, big), torch.where(torch.isfinite(rta), rta, big)


class CameraPoseAUC(Metric):
    """Pose AUC@T, RRA@T and RTA@T over all frame pairs of every scene.

    ``update(pred_extrinsics [B, S, 3, 4], gt_extrinsics [B, S, 3, 4])`` (OpenCV camera-from-world; decode pose
    encodings with ``pose_encoding_to_extri_intri`` first); ``compute()`` -> ``{"auc@T", "rra@T", "rta@T"}`` for
    each threshold, fractions in [0, 1]. Pairs are pooled over scenes (each pair counts once).
    States: per-threshold hit counts (int64 sums), so memory is constant in the number of scenes.
    """

    full_state_update = False
    higher_is_better = True
    is_differentiable = False

    def __init__(self, thresholds: Sequence[int] = (30,), translation_sign_ambiguity: bool = True, **kwargs) -> None:
        super().__init__(**kwargs)
        thresholds = tuple(int(t) for t in thresholds)
        if not thresholds or min(thresholds) < 1:
            raise ValueError(f"thresholds must be positive integers (degrees), got {thresholds}")
        self.thresholds = thresholds
        self.translation_sign_ambiguity = translation_sign_ambiguity
        top = max(thresholds)
        # hits[k, t - 1]: pairs with max error below t (at most T_k for t = T_k), for t <= T_k.
        self.add_state("hits", torch.zeros(len(thresholds), top, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("rra_hits", torch.zeros(len(thresholds), dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("rta_hits", torch.zeros(len(thresholds), dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("pairs", torch.zeros((), dtype=torch.long), dist_reduce_fx="sum")

    def update(self, pred_extrinsics: Tensor, gt_extrinsics: Tensor) -> None:
        rra, rta = relative_pose_errors(pred_extrinsics.detach(), gt_extrinsics.detach(),
                                        self.translation_sign_ambiguity)
        rra, rta = rra.reshape(-1), rta.reshape(-1)
        if rra.numel() == 0:
            return  # single-frame scenes have no pairs
        err = torch.maximum(rra, rta)
        top = self.hits.shape[1]
        steps = torch.arange(1, top + 1, device=err.device, dtype=err.dtype)
        below = err[:, None] < steps  # [P, top]
        for k, T in enumerate(self.thresholds):
            hits = below[:, :T].sum(0)
            hits[T - 1] = (err <= T).sum()  # numpy's last histogram bin is closed
            self.hits[k, :T] += hits.to(self.hits.device)
            self.rra_hits[k] += (rra < T).sum().to(self.hits.device)
            self.rta_hits[k] += (rta < T).sum().to(self.hits.device)
        self.pairs += err.numel()

    def compute(self) -> dict[str, Tensor]:
        pairs = self.pairs.clamp(min=1).float()
        out = {}
        for k, T in enumerate(self.thresholds):
            out[f"auc@{T}"] = self.hits[k, :T].sum().float() / (T * pairs)
            out[f"rra@{T}"] = self.rra_hits[k].float() / pairs
            out[f"rta@{T}"] = self.rta_hits[k].float() / pairs
        return out


# ----------------------------------------------------------------------------------------------------------------
# depth
def check_depth_align(align: str) -> str:
    """``align`` of a depth metric (``median`` or ``none``), else a ValueError naming the choices."""
    if align not in ("median", "none"):
        raise ValueError(f"align must be 'median' or 'none', got {align!r}")
    return align


class DepthMetrics(Metric):
    """AbsRel and ``delta < 1.25`` of depth maps over valid pixels, per frame, averaged over frames.

    ``update(pred_depth [B, S, H, W] or [B, S, H, W, 1], gt_depth [B, S, H, W], valid bool [B, S, H, W])``.
    With ``align="median"`` (default) each frame's prediction is first scaled by ``median(gt) / median(pred)``
    over its valid pixels (predictions are up to scale); ``align="none"`` compares as is. Pixels count as valid
    where ``valid`` and ``gt > 0`` and the prediction is finite and positive; frames without such pixels are
    skipped. ``compute()`` -> ``{"abs_rel", "delta_1.25"}`` (``delta`` a fraction in [0, 1]).
    """

    full_state_update = False
    is_differentiable = False

    def __init__(self, align: str = "median", delta_threshold: float = 1.25, **kwargs) -> None:
        super().__init__(**kwargs)
        self.align = check_depth_align(align)
        self.delta_threshold = float(delta_threshold)
        self.add_state("abs_rel_sum", torch.zeros((), dtype=torch.float32), dist_reduce_fx="sum")
        self.add_state("delta_sum", torch.zeros((), dtype=torch.float32), dist_reduce_fx="sum")
        self.add_state("frames", torch.zeros((), dtype=torch.long), dist_reduce_fx="sum")

    def update(self, pred_depth: Tensor, gt_depth: Tensor, valid: Tensor) -> None:
        if pred_depth.ndim == 5 and pred_depth.shape[-1] == 1:
            pred_depth = pred_depth[..., 0]
        _check("gt_depth", gt_depth, 4, (), "[B, S, H, W]")
        if pred_depth.shape != gt_depth.shape or valid.shape != gt_depth.shape:
            raise ValueError(f"pred_depth {list(pred_depth.shape)} and valid {list(valid.shape)} must match "
                             f"gt_depth [B, S, H, W] = {list(gt_depth.shape)}")
        dtype = _precise(gt_depth.device)
        pred = pred_depth.detach().to(dtype).flatten(2)
        gt = gt_depth.detach().to(dtype).flatten(2)
        mask = valid.bool().flatten(2) & (gt > 0) & torch.isfinite(gt) & (pred > 0) & torch.isfinite(pred)
        for b, s in torch.nonzero(mask.any(-1)).tolist():
            p, g = pred[b, s][mask[b, s]], gt[b, s][mask[b, s]]
            if self.align == "median":
                # quantile(0.5) averages the two middle values like np.median (torch.median takes the lower one).
                p = p * (torch.quantile(g, 0.5) / torch.quantile(p, 0.5))
            abs_rel = ((p - g).abs() / g).mean()
            delta = (torch.maximum(p / g, g / p) < self.delta_threshold).to(dtype).mean()
            self.abs_rel_sum += abs_rel.to(self.abs_rel_sum)
            self.delta_sum += delta.to(self.delta_sum)
            self.frames += 1

    def compute(self) -> dict[str, Tensor]:
        frames = self.frames.clamp(min=1).to(self.abs_rel_sum)
        return {"abs_rel": (self.abs_rel_sum / frames).float(), "delta_1.25": (self.delta_sum / frames).float()}


# ----------------------------------------------------------------------------------------------------------------
# point maps
def umeyama_alignment(src: Tensor, dst: Tensor, with_scale: bool = True) -> tuple[Tensor, Tensor, Tensor]:
    """Least-squares similarity (Umeyama 1991) taking ``src`` onto ``dst``: ``dst ~ s R src + t``.

    Args:
        src, dst: ``[N, 3]`` corresponding points (N >= 3, not all collinear for a unique rotation).
        with_scale: estimate ``s``; otherwise ``s = 1`` (rigid).

    Returns:
        ``s`` scalar, ``R [3, 3]`` (a proper rotation, det +1), ``t [3]``, in the inputs' dtype.
    """
    _check("src", src, 2, (3,), "[N, 3]")
    if dst.shape != src.shape:
        raise ValueError(f"dst must have shape {list(src.shape)} like src, got {list(dst.shape)}")
    if src.shape[0] < 3:
        raise ValueError(f"umeyama_alignment needs at least 3 point pairs, got {src.shape[0]}")
    dtype = _precise(src.device)
    x, y = src.to(dtype), dst.to(dtype)
    mu_x, mu_y = x.mean(0), y.mean(0)
    xc, yc = x - mu_x, y - mu_y
    cov = yc.T @ xc / x.shape[0]
    U, D, Vh = torch.linalg.svd(cov)
    # Flip the weakest axis when the best orthogonal map is a reflection.
    sign = torch.ones(3, dtype=dtype, device=src.device)
    sign[2] = torch.sign(torch.linalg.det(U) * torch.linalg.det(Vh))
    if sign[2] == 0:
        sign[2] = 1
    R = U @ torch.diag(sign) @ Vh
    var_x = xc.pow(2).sum() / x.shape[0]
    s = (D * sign).sum() / var_x if with_scale else torch.ones((), dtype=dtype, device=src.device)
    t = mu_y - s * (R @ mu_x)
    return s.to(src.dtype), R.to(src.dtype), t.to(src.dtype)


def nearest_neighbor_distances(query: Tensor, reference: Tensor, chunk_size: int = 4096) -> Tensor:
    """Euclidean distance ``[Q]`` from each ``query [Q, 3]`` point to its nearest ``reference [R, 3]`` point.

    Brute force with ``torch.cdist`` over ``chunk_size`` queries at a time: peak extra memory is about
    ``chunk_size * R * 4`` bytes in float32 (4096 x 100k points: 1.6 GB); lower ``chunk_size`` to fit.
    """
    if reference.shape[0] == 0:
        raise ValueError("nearest_neighbor_distances needs a non-empty reference cloud")
    out = []
    for q in query.split(chunk_size):
        # cdist's matmul form is fast but loses ~1e-3 to cancellation near 0: it only picks the neighbour,
        # whose distance is then recomputed directly.
        nearest = torch.cdist(q, reference).argmin(dim=1)
        out.append((q - reference[nearest]).norm(dim=-1))
    return torch.cat(out) if out else query.new_zeros(0)


class PointMapMetrics(Metric):
    """Accuracy, completeness and overall (Chamfer) of point maps after Umeyama similarity alignment.

    ``update(pred_points [B, S, H, W, 3], gt_points [B, S, H, W, 3], valid bool [B, S, H, W])``: per scene, the
    valid pixels' points (at least 3; other scenes are skipped) give the pred -> GT similarity
    (``align=False`` skips it; ``with_scale=False`` makes it rigid); then at most ``max_points`` of them
    (the same pixels for both clouds, drawn by a ``torch.Generator`` seeded with ``seed`` afresh for each scene,
    so results do not depend on how scenes are split into updates) enter the nearest-neighbour search
    (:func:`nearest_neighbor_distances`, ``chunk_size`` queries at a time).
    ``compute()`` -> ``{"accuracy", "completeness", "overall"}``, means over scenes, in GT units.
    """

    full_state_update = False
    higher_is_better = False
    is_differentiable = False

    def __init__(self, max_points: int | None = 100_000, seed: int = 0, align: bool = True, with_scale: bool = True,
                 chunk_size: int = 4096, **kwargs) -> None:
        super().__init__(**kwargs)
        if max_points is not None and max_points < 1:
            raise ValueError(f"max_points must be >= 1 or None, got {max_points}")
        self.max_points, self.seed, self.align, self.with_scale = max_points, seed, align, with_scale
        self.chunk_size = chunk_size
        self.add_state("accuracy_sum", torch.zeros((), dtype=torch.float32), dist_reduce_fx="sum")
        self.add_state("completeness_sum", torch.zeros((), dtype=torch.float32), dist_reduce_fx="sum")
        self.add_state("scenes", torch.zeros((), dtype=torch.long), dist_reduce_fx="sum")

    def update(self, pred_points: Tensor, gt_points: Tensor, valid: Tensor) -> None:
        _check("gt_points", gt_points, 5, (3,), "[B, S, H, W, 3]")
        if pred_points.shape != gt_points.shape or valid.shape != gt_points.shape[:-1]:
            raise ValueError(f"pred_points {list(pred_points.shape)} must match gt_points {list(gt_points.shape)} "
                             f"and valid {list(valid.shape)} must be [B, S, H, W] = {list(gt_points.shape[:-1])}")
        pred_all, gt_all = pred_points.detach().flatten(1, 3), gt_points.detach().flatten(1, 3)
        mask_all = valid.bool().flatten(1) & torch.isfinite(pred_all).all(-1) & torch.isfinite(gt_all).all(-1)
        for b in range(gt_points.shape[0]):
            pred, gt = pred_all[b][mask_all[b]].float(), gt_all[b][mask_all[b]].float()
            if gt.shape[0] < 3:
                continue
            if self.align:
                s, R, t = umeyama_alignment(pred, gt, with_scale=self.with_scale)
                pred = s * pred @ R.T + t
            if self.max_points is not None and gt.shape[0] > self.max_points:
                gen = torch.Generator().manual_seed(self.seed)
                keep = torch.randperm(gt.shape[0], generator=gen)[: self.max_points].to(gt.device)
                pred, gt = pred[keep], gt[keep]
            accuracy = nearest_neighbor_distances(pred, gt, self.chunk_size).mean()
            completeness = nearest_neighbor_distances(gt, pred, self.chunk_size).mean()
            self.accuracy_sum += accuracy.to(self.accuracy_sum)
            self.completeness_sum += completeness.to(self.completeness_sum)
            self.scenes += 1

    def compute(self) -> dict[str, Tensor]:
        scenes = self.scenes.clamp(min=1).to(self.accuracy_sum)
        accuracy, completeness = self.accuracy_sum / scenes, self.completeness_sum / scenes
        return {"accuracy": accuracy.float(), "completeness": completeness.float(),
                "overall": ((accuracy + completeness) / 2).float()}
