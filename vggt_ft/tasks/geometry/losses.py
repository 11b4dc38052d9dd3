"""The geometry task's loss: VGGT's multi-task loss over the shared terms of :mod:`vggt_ft.supervision.losses`."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor, nn

from vggt_ft.supervision.losses import camera_loss, dense_loss_terms, track_loss

__all__ = ["GeometryLoss"]


class GeometryLoss(nn.Module):
    """VGGT's multi-task loss: ``loss = w_c L_camera + w_d L_depth + w_p L_point + w_t L_track``.

    ``L_depth = loss_conf_depth + loss_reg_depth + loss_grad_depth`` (likewise for points);
    ``L_track = loss_track_l1 + loss_vis + loss_track_conf``. A term is skipped when its weight is 0 or its
    predictions / ground truth are absent.

    Defaults are the reference's: camera 5 (``default.yaml``), depth 1, point 1 (its commented point config;
    ``default.yaml`` itself disables the point loss), track 0.05 (the paper's lambda; the reference's track loss
    is unfinished).

    ``forward(predictions, batch)``: VGGT's prediction dict (``pose_enc_list``, ``depth`` [B, S, H, W, 1],
    ``depth_conf``, ``world_points``, ``world_points_conf``, ``track_list`` or ``track``, ``vis``, ``conf``) and the
    **normalised** batch (``images``, ``extrinsics``, ``intrinsics``, ``depth`` [B, S, H, W], ``world_points``,
    ``valid``, optional ``tracks`` / ``track_visibility``). Returns every part, ``loss_camera`` / ``loss_depth`` /
    ``loss_point`` / ``loss_track`` (unweighted) and ``loss`` (the weighted total).
    """

    def __init__(
        self,
        camera_weight: float = 5.0,
        depth_weight: float = 1.0,
        point_weight: float = 1.0,
        track_weight: float = 0.05,
        *,
        camera_loss_type: str = "l1",
        camera_gamma: float = 0.6,
        weight_trans: float = 1.0,
        weight_rot: float = 1.0,
        weight_fov: float = 0.5,
        huber_delta: float = 1.0,
        alpha: float = 0.2,
        conf_gamma: float = 1.0,
        depth_gradient: str | None = "grad",
        point_gradient: str | None = "normal",
        gradient_conf: bool = False,
        valid_range: float = 0.98,
        quantile_min_elements: int = 1000,
        min_valid_pixels: int = 100,
        track_gamma: float = 0.8,
        track_conf_radius: float = 3.0,
    ) -> None:
        super().__init__()
        for name, value in (("camera_weight", camera_weight), ("depth_weight", depth_weight),
                            ("point_weight", point_weight), ("track_weight", track_weight)):
            if value < 0:
                raise ValueError(f"{name} must be >= 0, got {value}")
        self.weights = {"camera": camera_weight, "depth": depth_weight, "point": point_weight, "track": track_weight}
        self.camera_kwargs = dict(loss_type=camera_loss_type, gamma=camera_gamma, weight_trans=weight_trans,
                                  weight_rot=weight_rot, weight_fov=weight_fov, huber_delta=huber_delta)
        self.dense_kwargs = dict(alpha=alpha, gamma=conf_gamma, gradient_conf=gradient_conf, valid_range=valid_range,
                                 min_elements=quantile_min_elements)
        self.gradients = {"depth": depth_gradient, "point": point_gradient}
        self.min_valid_pixels = min_valid_pixels
        self.track_kwargs = dict(gamma=track_gamma, conf_radius=track_conf_radius)

    def _dense(self, name: str, pred: Tensor, conf: Tensor, gt: Tensor, valid: Tensor) -> dict[str, Tensor]:
        return dense_loss_terms(name, pred, conf, gt, valid, min_valid_pixels=self.min_valid_pixels,
                                gradient=self.gradients[name], **self.dense_kwargs)

    def forward(self, predictions: Mapping, batch: Mapping) -> dict[str, Tensor]:
        out: dict[str, Tensor] = {}
        total: Tensor | float = 0.0
        valid = batch.get("valid")
        tensors = [v for v in (*predictions.values(), *batch.values()) if isinstance(v, Tensor)]
        device_type = tensors[0].device.type if tensors else "cpu"
        # Losses run in float32 whatever the surrounding autocast (the model's heads do the same).
        with torch.autocast(device_type=device_type, enabled=False):
            pose_list = predictions.get("pose_enc_list")
            if pose_list is None and "pose_enc" in predictions:
                pose_list = [predictions["pose_enc"]]
            if self.weights["camera"] > 0 and pose_list is not None and "extrinsics" in batch and "intrinsics" in batch:
                if "images" in batch:
                    image_hw = batch["images"].shape[-2:]
                elif valid is not None:
                    image_hw = valid.shape[-2:]
                else:
                    raise KeyError("the camera loss needs batch['images'] or batch['valid'] for the image size (H, W)")
                scene_mask = None
                if valid is not None:
                    # Reference: a scene counts when its frame 0 has more than min_valid_pixels valid pixels.
                    scene_mask = valid[:, 0].sum(dim=(-1, -2)) > self.min_valid_pixels
                parts = camera_loss(pose_list, batch["extrinsics"], batch["intrinsics"], image_hw,
                                    scene_mask=scene_mask, **self.camera_kwargs)
                out.update(parts)
                total = total + self.weights["camera"] * parts["loss_camera"]

            if (self.weights["depth"] > 0 and "depth" in predictions and "depth_conf" in predictions
                    and "depth" in batch and valid is not None):
                pred = predictions["depth"]
                pred = pred if pred.ndim == 5 else pred[..., None]
                parts = self._dense("depth", pred, predictions["depth_conf"], batch["depth"][..., None], valid)
                out.update(parts)
                total = total + self.weights["depth"] * parts["loss_depth"]

            if (self.weights["point"] > 0 and "world_points" in predictions and "world_points_conf" in predictions
                    and "world_points" in batch and valid is not None):
                parts = self._dense("point", predictions["world_points"], predictions["world_points_conf"],
                                    batch["world_points"], valid)
                out.update(parts)
                total = total + self.weights["point"] * parts["loss_point"]

            track_list = predictions.get("track_list")
            if track_list is None and predictions.get("track") is not None:
                track_list = [predictions["track"]]
            if (self.weights["track"] > 0 and track_list is not None and "tracks" in batch
                    and "track_visibility" in batch):
                parts = track_loss(track_list, batch["tracks"], batch["track_visibility"], predictions.get("vis"),
                                   predictions.get("conf"), **self.track_kwargs)
                parts["loss_track"] = sum(parts.values())
                out.update(parts)
                total = total + self.weights["track"] * parts["loss_track"]

        if not isinstance(total, Tensor):
            raise ValueError(
                "GeometryLoss: no term could be computed; it needs pose_enc_list + extrinsics/intrinsics, "
                "depth/depth_conf + depth/valid, world_points/world_points_conf + world_points/valid, or "
                "track(_list) + tracks/track_visibility, with a weight > 0"
            )
        out["loss"] = total
        return out
