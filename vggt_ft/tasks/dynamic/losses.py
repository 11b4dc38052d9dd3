"""Losses of the dynamic task: VGGT's camera, depth and point losses on time-varying targets, with St4RTrack-style
reweighting of moving pixels, and a dynamic-mask loss.

Targets are normalised as every task's (:func:`~vggt_ft.supervision.normalize.normalize_scene`: frame 0's
camera, unit mean point distance); ``world_points`` of frame ``t`` are where frame ``t``'s pixels are at time ``t``.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vggt_ft.supervision.losses import camera_loss, dense_loss_terms, zero_loss

__all__ = ["DYNAMIC_RULES", "DynamicLoss", "dynamic_pixels"]

DYNAMIC_RULES = ("mask", "mean", "p75")


def dynamic_pixels(batch: Mapping[str, Tensor], rule: str = "mask") -> Tensor | None:
    """Which pixels count as dynamic for reweighting, ``[B, S, H, W]`` bool, or ``None`` when nothing says.

    ``"mask"``: the batch's ``dynamic_mask`` (frames whose ``dynamic_mask_valid`` is false count as static), else
    as ``"mean"``. ``"mean"`` / ``"p75"`` (St4RTrack's rule): pixels whose ``motion`` (how far the pixel's surface point
    travels over the sequence) exceeds the sequence's mean / 75th percentile over its valid pixels.
    """
    if rule not in DYNAMIC_RULES:
        raise ValueError(f"dynamic rule must be one of {DYNAMIC_RULES}, got {rule!r}")
    valid = batch["valid"].bool()
    if rule == "mask" and "dynamic_mask" in batch:
        mask = batch["dynamic_mask"].bool() & valid
        if "dynamic_mask_valid" in batch:
            mask = mask & batch["dynamic_mask_valid"].bool()[..., None, None]
        return mask
    if "motion" not in batch:
        return None
    motion = batch["motion"].float()
    out = torch.zeros_like(valid)
    for b in range(motion.shape[0]):
        values = motion[b][valid[b]]
        if values.numel() == 0:
            continue
        threshold = values.mean() if rule in ("mask", "mean") else torch.quantile(values, 0.75)
        out[b] = valid[b] & (motion[b] > threshold)
    return out


class DynamicLoss(nn.Module):
    """``loss = w_c L_camera + w_d L_depth + w_p L_point + w_m L_mask``.

    - ``L_camera``: VGGT's pose-encoding loss over the refinement iterations.
    - ``L_depth``, ``L_point``: VGGT's aleatoric regression (confidence, plain and gradient terms) of z-depth and of
      the time-varying point map; the confidence term of dynamic pixels (:func:`dynamic_pixels` with
      ``dynamic_rule``) is weighted ``dynamic_weight`` times the static pixels' (then renormalised to mean 1):
      moving pixels are hard, and an aleatoric loss would otherwise learn to give them low confidence and ignore
      them (St4RTrack). ``dynamic_weight = 1`` is VGGT's loss.
    - ``L_mask``: binary cross-entropy of the predicted dynamic logits on valid pixels of frames whose mask is known
      (``dynamic_mask_valid``), positives weighted by the negatives / positives ratio of the batch (capped at
      ``max_pos_weight``), since moving pixels are the minority.
    """

    def __init__(self, camera_weight: float = 5.0, depth_weight: float = 1.0, point_weight: float = 1.0,
                 mask_weight: float = 0.5, *, dynamic_weight: float = 3.0, dynamic_rule: str = "mask",
                 max_pos_weight: float = 10.0, alpha: float = 0.2, depth_gradient: str | None = "grad",
                 point_gradient: str | None = "normal", valid_range: float = 0.98, min_valid_pixels: int = 100) -> None:
        super().__init__()
        self.weights = {"camera": camera_weight, "depth": depth_weight, "point": point_weight, "mask": mask_weight}
        for name, value in (*self.weights.items(), ("dynamic", dynamic_weight)):
            if value < 0:
                raise ValueError(f"{name}_weight must be >= 0, got {value}")
        if dynamic_rule not in DYNAMIC_RULES:
            raise ValueError(f"dynamic_rule must be one of {DYNAMIC_RULES}, got {dynamic_rule!r}")
        self.dynamic_weight = float(dynamic_weight)
        self.dynamic_rule = dynamic_rule
        self.max_pos_weight = float(max_pos_weight)
        self.dense_kwargs = dict(alpha=alpha, valid_range=valid_range)
        self.gradients = {"depth": depth_gradient, "point": point_gradient}
        self.min_valid_pixels = int(min_valid_pixels)

    def _dense(self, name: str, pred: Tensor, conf: Tensor, gt: Tensor, valid: Tensor,
               weight: Tensor | None) -> dict[str, Tensor]:
        return dense_loss_terms(name, pred, conf, gt, valid, min_valid_pixels=self.min_valid_pixels,
                                gradient=self.gradients[name], conf_weight=weight, **self.dense_kwargs)

    def forward(self, predictions: Mapping, target: Mapping) -> dict[str, Tensor]:
        out: dict[str, Tensor] = {}
        total: Tensor | float = 0.0
        valid = target["valid"].bool()
        dynamic = dynamic_pixels(target, self.dynamic_rule)
        weight = None
        if dynamic is not None and self.dynamic_weight != 1.0:
            weight = torch.where(dynamic, self.dynamic_weight, 1.0).to(torch.float32)
        with torch.autocast(device_type=valid.device.type, enabled=False):
            if self.weights["camera"] > 0 and "pose_enc_list" in predictions:
                scene_mask = valid[:, 0].sum(dim=(-1, -2)) > self.min_valid_pixels
                parts = camera_loss(predictions["pose_enc_list"], target["extrinsics"], target["intrinsics"],
                                    valid.shape[-2:], scene_mask=scene_mask)
                out.update(parts)
                total = total + self.weights["camera"] * parts["loss_camera"]
            if self.weights["depth"] > 0 and "depth" in predictions and "depth" in target:
                parts = self._dense("depth", predictions["depth"], predictions["depth_conf"],
                                    target["depth"][..., None], valid, weight)
                out.update(parts)
                total = total + self.weights["depth"] * parts["loss_depth"]
            if self.weights["point"] > 0 and "world_points" in predictions:
                parts = self._dense("point", predictions["world_points"], predictions["world_points_conf"],
                                    target["world_points"], valid, weight)
                out.update(parts)
                total = total + self.weights["point"] * parts["loss_point"]
            if self.weights["mask"] > 0 and "dynamic_logits" in predictions and "dynamic_mask" not in target:
                # In the graph all the same: DDP needs every rank to use the mask head on every step.
                out["loss_mask"] = zero_loss(predictions["dynamic_logits"])
                total = total + out["loss_mask"]
            elif self.weights["mask"] > 0 and "dynamic_logits" in predictions:
                known = valid
                if "dynamic_mask_valid" in target:
                    known = known & target["dynamic_mask_valid"].bool()[..., None, None]
                logits = predictions["dynamic_logits"].float()
                if bool(known.any()):
                    labels = target["dynamic_mask"].bool()[known]
                    positives = labels.sum().clamp_min(1)
                    pos_weight = ((labels.numel() - positives) / positives).clamp(1.0, self.max_pos_weight)
                    loss = F.binary_cross_entropy_with_logits(logits[known], labels.float(), pos_weight=pos_weight)
                else:
                    loss = zero_loss(logits)
                out["loss_mask"] = loss
                total = total + self.weights["mask"] * loss
        if not isinstance(total, Tensor):
            raise ValueError("DynamicLoss: no term could be computed; every weight is 0 or its inputs are absent")
        out["loss"] = total
        return out
