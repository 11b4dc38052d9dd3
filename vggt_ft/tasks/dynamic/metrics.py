"""Metrics of the dynamic task, with the community's video protocols (MonST3R, CUT3R, PAGE4D evaluate so).

- :class:`VideoDepthMetrics`: AbsRel and ``delta < 1.25`` of depth after **one** alignment per sequence (all its
  frames together: a median scale, or least-squares scale and shift), on pixels with ``0 < depth < max_depth``
  (70 in the protocols), against ground truth in the dataset's units (metres).
- :class:`TrajectoryMetrics`: camera ATE (RMSE of camera centres after a Sim(3) Umeyama alignment) and RPE
  (translation and rotation error of consecutive relative poses, translations in the aligned scale), in the
  ground truth's units.
- :class:`RegionPointMetrics`: mean point-map error on dynamic and on static pixels, reported apart (in the
  normalised frame VGGT predicts).
- :class:`MaskMetrics`: IoU and accuracy of the predicted dynamic mask.

Every state is a sum over sequences (DDP reduces by summation), and each sequence counts once.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torchmetrics import Metric

from vggt_ft.cameras import closed_form_inverse_se3, mat_to_quat
from vggt_ft.supervision.metrics import umeyama_alignment

__all__ = ["MaskMetrics", "RegionPointMetrics", "TrajectoryMetrics", "VideoDepthMetrics", "camera_centres"]


def camera_centres(extrinsics: Tensor) -> Tensor:
    """World positions ``[..., 3]`` of OpenCV camera-from-world cameras ``[..., 3, 4]``: ``-R^T t``."""
    return closed_form_inverse_se3(extrinsics)[..., :3, 3]


class VideoDepthMetrics(Metric):
    """``update(pred_depth [B, S, H, W], gt_depth [B, S, H, W], valid [B, S, H, W])``, one sequence per scene.

    ``align``: ``"scale"`` (median ratio) or ``"scale_shift"`` (least squares on depth). ``compute()`` ->
    ``video_abs_rel`` and ``video_delta_1.25``, averaged over sequences.
    """

    full_state_update = False
    is_differentiable = False

    def __init__(self, align: str = "scale", max_depth: float = 70.0, **kwargs) -> None:
        super().__init__(**kwargs)
        if align not in ("scale", "scale_shift"):
            raise ValueError(f"align must be 'scale' or 'scale_shift', got {align!r}")
        self.align, self.max_depth = align, float(max_depth)
        self.add_state("abs_rel", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("delta", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("sequences", torch.zeros((), dtype=torch.long), dist_reduce_fx="sum")

    def update(self, pred_depth: Tensor, gt_depth: Tensor, valid: Tensor) -> None:
        if pred_depth.ndim == 5:
            pred_depth = pred_depth[..., 0]
        if pred_depth.shape != gt_depth.shape or valid.shape != gt_depth.shape:
            raise ValueError(f"pred_depth {list(pred_depth.shape)} and valid {list(valid.shape)} must match gt_depth "
                             f"[B, S, H, W] = {list(gt_depth.shape)}")
        pred, gt = pred_depth.detach().double(), gt_depth.detach().double()
        mask = valid.bool() & (gt > 0) & (gt < self.max_depth) & torch.isfinite(pred) & torch.isfinite(gt)
        for b in range(gt.shape[0]):
            p, g = pred[b][mask[b]], gt[b][mask[b]]
            if g.numel() < 2:
                continue
            if self.align == "scale":
                p = p * (torch.quantile(g, 0.5) / torch.quantile(p, 0.5).clamp_min(1e-12))
            else:
                A = torch.stack([p, torch.ones_like(p)], -1)
                scale, shift = torch.linalg.lstsq(A, g[:, None]).solution[:, 0]
                p = scale * p + shift
            p = p.clamp_min(1e-6)  # an aligned depth at or below 0 is a failure, not a division by zero
            self.abs_rel += ((p - g).abs() / g).mean()
            self.delta += (torch.maximum(p / g, g / p) < 1.25).double().mean()
            self.sequences += 1

    def compute(self) -> dict[str, Tensor]:
        n = self.sequences.clamp_min(1).double()
        return {"video_abs_rel": (self.abs_rel / n).float(), "video_delta_1.25": (self.delta / n).float()}


class TrajectoryMetrics(Metric):
    """``update(pred_extrinsics [B, S, 3, 4], gt_extrinsics [B, S, 3, 4])`` (OpenCV camera-from-world).

    Per sequence: the predicted camera centres are aligned to the true ones by Umeyama's Sim(3); ATE is the RMSE of
    the aligned centres; RPE averages, over consecutive frames, the translation error of the relative pose (in the
    ground truth's units, the prediction scaled by the alignment) and its rotation error (degrees). Sequences of
    fewer than 3 frames are skipped (no unique alignment). ``compute()`` -> ``ate``, ``rpe_trans``, ``rpe_rot``.
    """

    full_state_update = False
    higher_is_better = False
    is_differentiable = False

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        for name in ("ate", "rpe_trans", "rpe_rot"):
            self.add_state(name, torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("sequences", torch.zeros((), dtype=torch.long), dist_reduce_fx="sum")

    def update(self, pred_extrinsics: Tensor, gt_extrinsics: Tensor) -> None:
        if pred_extrinsics.shape != gt_extrinsics.shape or pred_extrinsics.shape[-2:] != (3, 4):
            raise ValueError(f"extrinsics must both be [B, S, 3, 4], got {list(pred_extrinsics.shape)} and "
                             f"{list(gt_extrinsics.shape)}")
        pred, gt = pred_extrinsics.detach().double(), gt_extrinsics.detach().double()
        if pred.shape[1] < 3:
            return
        for b in range(pred.shape[0]):
            cp, cg = camera_centres(pred[b]), camera_centres(gt[b])
            if not (torch.isfinite(cp).all() and torch.isfinite(cg).all()):
                continue
            s, R, t = umeyama_alignment(cp, cg)
            aligned = s * cp @ R.T + t
            self.ate += (aligned - cg).pow(2).sum(-1).mean().sqrt()
            # Relative motion i -> i+1 in camera i's frame; the prediction's translation scaled by s.
            rel_p = pred[b, 1:, :, :3] @ closed_form_inverse_se3(pred[b, :-1])[..., :3, :]
            rel_g = gt[b, 1:, :, :3] @ closed_form_inverse_se3(gt[b, :-1])[..., :3, :]
            trans_p = rel_p[..., 3] + pred[b, 1:, :, 3]
            trans_g = rel_g[..., 3] + gt[b, 1:, :, 3]
            self.rpe_trans += (s * trans_p - trans_g).norm(dim=-1).mean()
            q = mat_to_quat(rel_g[..., :3].transpose(-1, -2) @ rel_p[..., :3])
            self.rpe_rot += torch.rad2deg(2 * torch.atan2(q[..., :3].norm(dim=-1), q[..., 3].abs())).mean()
            self.sequences += 1

    def compute(self) -> dict[str, Tensor]:
        n = self.sequences.clamp_min(1).double()
        return {"ate": (self.ate / n).float(), "rpe_trans": (self.rpe_trans / n).float(),
                "rpe_rot": (self.rpe_rot / n).float()}


class RegionPointMetrics(Metric):
    """Mean L2 error of frame-0 point maps on dynamic and static pixels, apart.

    ``update(pred_points [B, S, H, W, 3], gt_points [B, S, H, W, 3], valid [B, S, H, W], dynamic [B, S, H, W])``,
    both point maps in the normalised frame VGGT predicts (frame 0's camera, unit mean distance). Each sequence's
    error is a mean over its pixels of the region; sequences are averaged. ``compute()`` -> ``point_error_dynamic``
    and ``point_error_static`` (a region no sequence had is left out).
    """

    full_state_update = False
    higher_is_better = False
    is_differentiable = False

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        for region in ("dynamic", "static"):
            self.add_state(f"{region}_sum", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
            self.add_state(f"{region}_sequences", torch.zeros((), dtype=torch.long), dist_reduce_fx="sum")

    def update(self, pred_points: Tensor, gt_points: Tensor, valid: Tensor, dynamic: Tensor) -> None:
        if pred_points.shape != gt_points.shape or valid.shape != gt_points.shape[:-1] or dynamic.shape != valid.shape:
            raise ValueError(f"pred_points {list(pred_points.shape)}, gt_points {list(gt_points.shape)}, valid "
                             f"{list(valid.shape)} and dynamic {list(dynamic.shape)} must agree ([B, S, H, W(, 3)])")
        error = (pred_points.detach().double() - gt_points.detach().double()).norm(dim=-1)
        valid = valid.bool() & torch.isfinite(error)
        for b in range(error.shape[0]):
            for region, mask in (("dynamic", valid[b] & dynamic[b].bool()), ("static", valid[b] & ~dynamic[b].bool())):
                if bool(mask.any()):
                    getattr(self, f"{region}_sum").add_(error[b][mask].mean())
                    getattr(self, f"{region}_sequences").add_(1)

    def compute(self) -> dict[str, Tensor]:
        out = {}
        for region in ("dynamic", "static"):
            n = getattr(self, f"{region}_sequences")
            if int(n) > 0:
                out[f"point_error_{region}"] = (getattr(self, f"{region}_sum") / n.double()).float()
        return out


class MaskMetrics(Metric):
    """``update(logits [B, S, H, W], target [B, S, H, W] bool, known [B, S, H, W] bool)``: pixel IoU of the
    dynamic class and accuracy, pooled over pixels (``mask_iou``, ``mask_accuracy``)."""

    full_state_update = False
    is_differentiable = False

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        for name in ("intersection", "union", "correct", "pixels"):
            self.add_state(name, torch.zeros((), dtype=torch.long), dist_reduce_fx="sum")

    def update(self, logits: Tensor, target: Tensor, known: Tensor) -> None:
        pred = (logits.detach() > 0)[known.bool()]
        truth = target.bool()[known.bool()]
        self.intersection += (pred & truth).sum()
        self.union += (pred | truth).sum()
        self.correct += (pred == truth).sum()
        self.pixels += truth.numel()

    def compute(self) -> dict[str, Tensor]:
        out = {"mask_accuracy": self.correct.float() / self.pixels.clamp_min(1).float()}
        if int(self.union) > 0:
            out["mask_iou"] = self.intersection.float() / self.union.float()
        return out
