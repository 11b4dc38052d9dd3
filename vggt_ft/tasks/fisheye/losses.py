"""Losses of the fisheye task: VGGT's camera loss plus Kannala-Brandt distortion, a per-pixel ray-direction loss,
and VGGT's aleatoric range and point losses.

Targets are normalised by :func:`~vggt_ft.tasks.fisheye.normalize.normalize_wide_scene` (frame 0's camera, unit
mean point distance, ``rays`` added). Only pixels with ground truth count (``valid``: inside the image circle,
with depth, not masked).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor, nn

from vggt_ft.cameras import PINHOLE_AS_KANNALA_BRANDT, KannalaBrandt, camera_model_id, ray_angle
from vggt_ft.supervision.losses import camera_loss, dense_loss_terms, zero_loss

__all__ = ["FisheyeLoss", "ray_angle_error", "ray_loss"]

KB = camera_model_id("kannala_brandt")
PINHOLE = camera_model_id("pinhole")
PANORAMA = camera_model_id("equirectangular")


def ray_angle_error(pred: Tensor, gt: Tensor) -> Tensor:
    """Angle in radians between rays ``[..., 3]`` (any lengths): ``atan2(|p x g|, p . g)``, accurate at 0 and pi;
    the cross product's norm is softened by 1e-12 so its gradient is finite when the rays agree."""
    cross = torch.linalg.cross(pred, gt, dim=-1)
    return torch.atan2(torch.sqrt((cross * cross).sum(-1) + 1e-24), (pred * gt).sum(-1))


def ray_loss(pred_params: Tensor, gt_rays: Tensor, mask: Tensor) -> Tensor:
    """Mean angle (radians) between the rays of predicted Kannala-Brandt cameras and the true rays.

    Args:
        pred_params: ``[B, S, 8]`` predicted ``(fx, fy, cx, cy, k1..k4)``.
        gt_rays: ``[B, S, H, W, 3]`` unit camera-frame rays; mask: bool ``[B, S, H, W]`` pixels that count.

    A pixel the predicted lens cannot unproject (its ``theta_d`` folds back before reaching the pixel) has no
    predicted ray; there the loss is a hinge on the lens's monotonicity, ``relu(-theta_d'(theta))`` averaged over
    angles ``theta`` from 0 to the true ray's angle: zero once the lens is one-to-one that far, and its gradient
    pushes the coefficients towards a lens that covers the pixel.
    """
    H, W = gt_rays.shape[-3:-1]
    lens = KannalaBrandt(pred_params)
    pred_rays, has_ray = lens.rays(H, W)
    use = mask & has_ray
    terms = []
    if bool(use.any()):
        terms.append(ray_angle_error(pred_rays[use], gt_rays[use]))
    missing = mask & ~has_ray
    if bool(missing.any()):
        theta = ray_angle(gt_rays)[missing]  # [M]
        k = pred_params[..., 4:][:, :, None, None, :].expand(*missing.shape, 4)[missing]  # [M, 4]
        steps = torch.linspace(0.0, 1.0, 9, device=theta.device, dtype=theta.dtype)[1:]
        slope = KannalaBrandt.distort_slope(theta[:, None] * steps, k[:, None, :])
        terms.append(torch.relu(-slope).mean(-1))
    if not terms:
        return zero_loss(pred_params)
    return torch.cat(terms).mean()


class FisheyeLoss(nn.Module):
    """``loss = w_c L_camera + w_k L_distortion + w_r L_ray + w_d L_range + w_p L_point``.

    - ``L_camera``: VGGT's pose-encoding loss (:func:`~vggt_ft.supervision.losses.camera_loss`) over the
      refinement iterations; the FoV entries encode the focal length (``2 atan(W / 2 / fx)``) whatever the lens.
    - ``L_distortion``: L1 between predicted and true k1..k4 on Kannala-Brandt frames; pinhole frames target the
      coefficients that imitate a pinhole (:data:`~vggt_ft.cameras.PINHOLE_AS_KANNALA_BRANDT`); panoramas none.
    - ``L_ray``: :func:`ray_loss`, the mean angle between predicted and true per-pixel rays (radians), on
      Kannala-Brandt and pinhole frames (a panorama's rays are known, nothing to predict).
    - ``L_range``, ``L_point``: VGGT's aleatoric regression (confidence, plain, gradient terms) of range (distance
      along the ray) and of frame-0 point maps (:func:`~vggt_ft.supervision.losses.regression_loss`).

    ``forward(predictions, target)``: predictions with ``pose_enc_list``, ``distortion [B, S, 4]``,
    ``ray_depth [B, S, H, W]`` + ``ray_depth_conf``, ``world_points`` + ``world_points_conf``; the normalised
    target with ``extrinsics``, ``intrinsics``, ``distortion``, ``camera_model``, ``rays``, ``ray_depth``,
    ``world_points``, ``valid``. A term is skipped when its weight is 0 or its inputs are absent.
    """

    def __init__(self, camera_weight: float = 5.0, distortion_weight: float = 5.0, ray_weight: float = 5.0,
                 range_weight: float = 1.0, point_weight: float = 1.0, *, alpha: float = 0.2,
                 range_gradient: str | None = "grad", point_gradient: str | None = "normal",
                 valid_range: float = 0.98, min_valid_pixels: int = 100) -> None:
        super().__init__()
        self.weights = {"camera": camera_weight, "distortion": distortion_weight, "ray": ray_weight,
                        "range": range_weight, "point": point_weight}
        for name, value in self.weights.items():
            if value < 0:
                raise ValueError(f"{name}_weight must be >= 0, got {value}")
        self.dense_kwargs = dict(alpha=alpha, valid_range=valid_range)
        self.gradients = {"range": range_gradient, "point": point_gradient}
        self.min_valid_pixels = int(min_valid_pixels)

    def _dense(self, name: str, pred: Tensor, conf: Tensor, gt: Tensor, valid: Tensor) -> dict[str, Tensor]:
        return dense_loss_terms(name, pred, conf, gt, valid, min_valid_pixels=self.min_valid_pixels,
                                gradient=self.gradients[name], **self.dense_kwargs)

    def forward(self, predictions: Mapping, target: Mapping) -> dict[str, Tensor]:
        out: dict[str, Tensor] = {}
        total: Tensor | float = 0.0
        valid = target["valid"].bool()
        model = target["camera_model"]
        device_type = valid.device.type
        with torch.autocast(device_type=device_type, enabled=False):
            if self.weights["camera"] > 0 and "pose_enc_list" in predictions:
                scene_mask = valid[:, 0].sum(dim=(-1, -2)) > self.min_valid_pixels
                pose_list = predictions["pose_enc_list"]
                panorama = model == PANORAMA
                if bool(panorama.any()):
                    # A panorama has no focal length to learn: its FoV entries are left out of the loss (set to
                    # the encoding of its own intrinsics, which then match).
                    H, W = valid.shape[-2:]
                    K = target["intrinsics"].float()
                    own = torch.stack([2 * torch.atan((H / 2) / K[..., 1, 1]), 2 * torch.atan((W / 2) / K[..., 0, 0])],
                                      dim=-1)
                    pose_list = [torch.cat([p[..., :7], torch.where(panorama[..., None], own, p[..., 7:])], dim=-1)
                                 for p in pose_list]
                parts = camera_loss(pose_list, target["extrinsics"], target["intrinsics"], valid.shape[-2:],
                                    scene_mask=scene_mask)
                out.update(parts)
                total = total + self.weights["camera"] * parts["loss_camera"]

            if self.weights["distortion"] > 0 and "distortion" in predictions:
                pred_k = predictions["distortion"].float()
                pinhole_k = torch.tensor(PINHOLE_AS_KANNALA_BRANDT, dtype=pred_k.dtype, device=pred_k.device)
                gt_k = torch.where((model == PINHOLE)[..., None], pinhole_k, target["distortion"].float())
                frames = model != PANORAMA
                loss = (pred_k - gt_k).abs().sum(-1)[frames].mean() if bool(frames.any()) else zero_loss(pred_k)
                out["loss_distortion"] = loss
                total = total + self.weights["distortion"] * loss

            if self.weights["ray"] > 0 and "kb_params" in predictions:
                mask = valid & (model != PANORAMA)[..., None, None]
                loss = ray_loss(predictions["kb_params"].float(), target["rays"].float(), mask)
                out["loss_ray"] = loss
                total = total + self.weights["ray"] * loss

            if self.weights["range"] > 0 and "ray_depth" in predictions:
                parts = self._dense("range", predictions["ray_depth"][..., None], predictions["ray_depth_conf"],
                                    target["ray_depth"][..., None], valid)
                out.update(parts)
                total = total + self.weights["range"] * parts["loss_range"]

            if self.weights["point"] > 0 and "world_points" in predictions:
                parts = self._dense("point", predictions["world_points"], predictions["world_points_conf"],
                                    target["world_points"], valid)
                out.update(parts)
                total = total + self.weights["point"] * parts["loss_point"]
        if not isinstance(total, Tensor):
            raise ValueError("FisheyeLoss: no term could be computed; every weight is 0 or its predictions are absent")
        out["loss"] = total
        return out
