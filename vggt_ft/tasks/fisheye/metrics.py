"""Metrics of the fisheye task, each overall and by ray angle from the optical axis (0-30, 30-60, 60-90, 90-180 deg).

- :class:`RayErrorMetrics`: angle between predicted and true per-pixel rays, mean and median in degrees, and the
  share of pixels the predicted lens cannot unproject.
- :class:`RangeMetrics`: AbsRel and ``delta < 1.25`` of range (distance along the ray) on the native fisheye grid.

Pose AUC@30 comes from the shared :class:`~vggt_ft.supervision.metrics.CameraPoseAUC`. States are sums
and histograms (reduced by summation), so DDP ranks combine losslessly: counts exactly, float64 sums to rounding.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torchmetrics import Metric

from vggt_ft.supervision.metrics import check_depth_align

from .losses import ray_angle_error

__all__ = ["ANGLE_BANDS", "RangeMetrics", "RayErrorMetrics", "angle_band"]

# Bands of the true ray's angle from the optical axis, degrees: [low, high).
ANGLE_BANDS = {"0-30": (0.0, 30.0), "30-60": (30.0, 60.0), "60-90": (60.0, 90.0), "90-180": (90.0, 180.01)}
_BAND_NAMES = ("all", *ANGLE_BANDS)
_HIST_BINS = 18000  # 0.01 degree bins over [0, 180]: medians exact to 0.01 degree


def angle_band(angle_deg: Tensor) -> Tensor:
    """Band index ``[...]`` int64 (0-based into :data:`ANGLE_BANDS`) of angles in degrees."""
    edges = torch.tensor([30.0, 60.0, 90.0], dtype=angle_deg.dtype, device=angle_deg.device)
    return torch.bucketize(angle_deg, edges, right=True)


def _band_masks(angle_deg: Tensor, mask: Tensor) -> list[Tensor]:
    band = angle_band(angle_deg)
    return [mask] + [mask & (band == i) for i in range(len(ANGLE_BANDS))]


def _key(base: str, band: str) -> str:
    return base if band == "all" else f"{base}/{band}"


class RayErrorMetrics(Metric):
    """``update(pred_rays [B, S, H, W, 3], pred_has_ray [B, S, H, W], gt_rays [B, S, H, W, 3], valid [B, S, H, W])``.

    Pixels count where ``valid``; those where the predicted lens has no ray count in ``ray_missing`` (a fraction)
    and not in the angle statistics. ``compute()`` -> ``ray_error_mean``, ``ray_error_median`` (degrees, pooled
    over pixels) and ``ray_missing``, each also as ``<name>/<band>``; bands without pixels are left out.
    """

    full_state_update = False
    higher_is_better = False
    is_differentiable = False

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        n = len(_BAND_NAMES)
        self.add_state("hist", torch.zeros(n, _HIST_BINS, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("error_sum", torch.zeros(n, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("missing", torch.zeros(n, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("pixels", torch.zeros(n, dtype=torch.long), dist_reduce_fx="sum")

    def update(self, pred_rays: Tensor, pred_has_ray: Tensor, gt_rays: Tensor, valid: Tensor) -> None:
        if pred_rays.shape != gt_rays.shape or pred_rays.shape[-1] != 3 or valid.shape != gt_rays.shape[:-1]:
            raise ValueError(f"pred_rays {list(pred_rays.shape)}, gt_rays {list(gt_rays.shape)} must be [..., 3] "
                             f"and valid {list(valid.shape)} their [...]")
        pred, gt = pred_rays.detach().double(), gt_rays.detach().double()
        error = torch.rad2deg(ray_angle_error(pred, gt))
        gt_angle = torch.rad2deg(torch.atan2(gt[..., :2].norm(dim=-1), gt[..., 2]))
        valid = valid.bool()
        has_ray = pred_has_ray.bool()
        for i, mask in enumerate(_band_masks(gt_angle, valid)):
            counted = mask & has_ray
            values = error[counted]
            bins = (values / 180.0 * _HIST_BINS).long().clamp(0, _HIST_BINS - 1)
            self.hist[i] += torch.bincount(bins, minlength=_HIST_BINS).to(self.hist)
            self.error_sum[i] += values.sum().to(self.error_sum)
            self.missing[i] += (mask & ~has_ray).sum().to(self.missing)
            self.pixels[i] += mask.sum().to(self.pixels)

    def compute(self) -> dict[str, Tensor]:
        out = {}
        for i, band in enumerate(_BAND_NAMES):
            if int(self.pixels[i]) == 0:
                continue
            counted = int(self.pixels[i] - self.missing[i])
            out[_key("ray_missing", band)] = self.missing[i].float() / self.pixels[i].float()
            if counted == 0:
                continue
            out[_key("ray_error_mean", band)] = (self.error_sum[i] / counted).float()
            cumulative = torch.cumsum(self.hist[i], 0)
            middle = int(torch.searchsorted(cumulative, torch.tensor((counted + 1) // 2, device=cumulative.device)))
            out[_key("ray_error_median", band)] = torch.tensor((middle + 0.5) * 180.0 / _HIST_BINS)
        return out


class RangeMetrics(Metric):
    """AbsRel and ``delta < 1.25`` of range, per pixel, pooled over pixels, overall and by ray angle.

    ``update(pred_range [B, S, H, W], gt_range [B, S, H, W], valid [B, S, H, W], gt_rays [B, S, H, W, 3])``.
    With ``align="median"`` (default, as the geometry task's depth metrics) each frame's prediction is scaled by
    ``median(gt) / median(pred)`` over its valid pixels first. Pixels count where ``valid``, ``gt > 0`` and the
    prediction is finite and positive. ``compute()`` -> ``abs_rel``, ``delta_1.25`` and ``<name>/<band>``.
    """

    full_state_update = False
    is_differentiable = False

    def __init__(self, align: str = "median", delta_threshold: float = 1.25, **kwargs) -> None:
        super().__init__(**kwargs)
        self.align = check_depth_align(align)
        self.delta_threshold = float(delta_threshold)
        n = len(_BAND_NAMES)
        self.add_state("abs_rel_sum", torch.zeros(n, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("delta_sum", torch.zeros(n, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("pixels", torch.zeros(n, dtype=torch.long), dist_reduce_fx="sum")

    def update(self, pred_range: Tensor, gt_range: Tensor, valid: Tensor, gt_rays: Tensor) -> None:
        if pred_range.shape != gt_range.shape or valid.shape != gt_range.shape or gt_rays.shape[:-1] != gt_range.shape:
            raise ValueError(f"pred_range {list(pred_range.shape)}, valid {list(valid.shape)} and gt_rays "
                             f"{list(gt_rays.shape)} must match gt_range [B, S, H, W] = {list(gt_range.shape)}")
        pred, gt = pred_range.detach().double(), gt_range.detach().double()
        mask = valid.bool() & (gt > 0) & torch.isfinite(gt) & (pred > 0) & torch.isfinite(pred)
        if self.align == "median":
            scale = torch.ones(pred.shape[:2], dtype=pred.dtype, device=pred.device)
            for b, s in torch.nonzero(mask.flatten(2).any(-1)).tolist():
                m = mask[b, s]
                scale[b, s] = torch.quantile(gt[b, s][m], 0.5) / torch.quantile(pred[b, s][m], 0.5)
            pred = pred * scale[..., None, None]
        abs_rel = (pred - gt).abs() / gt.clamp_min(1e-12)
        delta = (torch.maximum(pred / gt.clamp_min(1e-12), gt / pred.clamp_min(1e-12)) < self.delta_threshold)
        rays = gt_rays.detach().double()
        gt_angle = torch.rad2deg(torch.atan2(rays[..., :2].norm(dim=-1), rays[..., 2]))
        for i, band_mask in enumerate(_band_masks(gt_angle, mask)):
            self.abs_rel_sum[i] += abs_rel[band_mask].sum().to(self.abs_rel_sum)
            self.delta_sum[i] += delta[band_mask].sum().to(self.delta_sum)
            self.pixels[i] += band_mask.sum().to(self.pixels)

    def compute(self) -> dict[str, Tensor]:
        out = {}
        for i, band in enumerate(_BAND_NAMES):
            if int(self.pixels[i]) == 0:
                continue
            n = self.pixels[i].to(self.abs_rel_sum)
            out[_key("abs_rel", band)] = (self.abs_rel_sum[i] / n).float()
            out[_key("delta_1.25", band)] = (self.delta_sum[i] / n).float()
        return out
