"""``DynamicTask``: adapt VGGT to moving and deforming scenes.

VGGT assumes one rigid world: on videos with people, animals or traffic its cameras drift and its points smear.
This task keeps VGGT's outputs (cameras, depth, point maps in frame 0's camera) but trains the point map of frame
``t`` on where frame ``t``'s pixels are *at time t*, adds a dynamic-mask head that says what moves and biases
global attention away from it (PAGE4D), and reweights moving pixels in the aleatoric losses (St4RTrack). The
training policy of the published adaptations (PAGE4D: frame and global blocks 10-19 of 24 trained) is the
backbone's ``trainable: patterns`` (see ``configs/paper/dynamic-pointodyssey.yaml``).

Batches are scene dicts (keys of :func:`vggt_ft.data.synthetic.render_scene`, batched): ``images``,
``extrinsics``, ``intrinsics``, ``depth``, ``world_points`` (time-varying), ``valid``, and where known
``dynamic_mask`` (+ ``dynamic_mask_valid``) or ``motion``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn

from vggt_ft.backbone.module import VGGTBackbone
from vggt_ft.cameras import pose_encoding_to_extri_intri
from vggt_ft.loggers import colorize, log_images, to_uint8
from vggt_ft.tasks.base import TaskModule
from vggt_ft.supervision.metrics import CameraPoseAUC
from vggt_ft.supervision.normalize import normalize_scene

from .losses import DynamicLoss, dynamic_pixels
from .mask_head import DynamicMaskHead
from .metrics import MaskMetrics, RegionPointMetrics, TrajectoryMetrics, VideoDepthMetrics

__all__ = ["DynamicTask"]


class DynamicTask(TaskModule):
    """Args:
        backbone: a :class:`VGGTBackbone` with the ``camera``, ``depth`` and ``point`` heads.
        loss: :class:`DynamicLoss` (its defaults when ``None``).
        mask_block, bias_blocks: where the dynamic-mask head reads the aggregator and which global blocks it
            biases (see :class:`DynamicMaskHead`; ``None``: PAGE4D's blocks 10-19 of 24, scaled to the depth);
            ``bias_blocks: []`` predicts masks without biasing attention.
        auc_thresholds: pose AUC thresholds in degrees.
        video_depth_align: ``"scale"`` or ``"scale_shift"`` for the video depth metrics.
        **kwargs: :class:`TaskModule`'s optimiser, schedule, clipping and logging options.
    """

    evaluation_hparams = TaskModule.evaluation_hparams + ("auc_thresholds", "video_depth_align")

    def __init__(self, backbone: VGGTBackbone, loss: DynamicLoss | None = None, mask_block: int | None = None,
                 bias_blocks: Sequence[int] | None = None, auc_thresholds: tuple[int, ...] = (30,),
                 video_depth_align: str = "scale", **kwargs) -> None:
        super().__init__(backbone, **kwargs)
        missing = [h for h in ("camera", "depth", "point") if h not in backbone.heads]
        if missing:
            raise ValueError(f"the dynamic task needs the backbone heads camera, depth and point; {missing} are not "
                             f"built (backbone heads: {backbone.heads})")
        self.loss = loss if loss is not None else DynamicLoss()
        config = backbone.config
        self.mask_head = DynamicMaskHead(config.embed_dim, config.depth, 1 + config.num_register_tokens,
                                         mask_block, bias_blocks)
        self.metrics = nn.ModuleDict({
            stage: nn.ModuleDict({"pose": CameraPoseAUC(auc_thresholds), "trajectory": TrajectoryMetrics(),
                                  "depth": VideoDepthMetrics(video_depth_align), "points": RegionPointMetrics(),
                                  "mask": MaskMetrics()})
            for stage in ("val", "test")})

    # ------------------------------------------------------------------------------------------------
    def forward(self, images: Tensor) -> dict:
        """``images [B, S, 3, H, W]`` in [0, 1] -> VGGT's predictions plus ``dynamic_logits [B, S, H, W]``."""
        pred = self.backbone(images, global_bias=self.mask_head.global_bias)
        p = self.backbone.patch_size
        H, W = images.shape[-2:]
        pred["dynamic_logits"] = self.mask_head.take_logits((H // p, W // p), (H, W))
        return pred

    def compute_loss(self, batch: dict, stage: str) -> tuple[dict[str, Tensor], dict]:
        target, _ = normalize_scene(batch)
        predictions = self(batch["images"])
        losses = self.loss(predictions, target)
        return losses, {"predictions": predictions, "target": target}

    def update_metrics(self, batch: dict, outputs: dict, stage: str) -> None:
        pred, gt = outputs["predictions"], outputs["target"]
        metrics = self.metrics[stage]
        extrinsics, _ = pose_encoding_to_extri_intri(pred["pose_enc"], batch["images"].shape[-2:])
        metrics["pose"].update(extrinsics, gt["extrinsics"])
        # The video protocols align each sequence themselves (Sim(3), median scale) and cap depth in metres:
        # trajectory and depth are scored against the raw ground truth, in the dataset's units.
        metrics["trajectory"].update(extrinsics, batch["extrinsics"])
        metrics["depth"].update(pred["depth"], batch["depth"], batch["valid"])
        dynamic = dynamic_pixels(gt, self.loss.dynamic_rule)
        if dynamic is None:
            dynamic = torch.zeros_like(gt["valid"], dtype=torch.bool)
        metrics["points"].update(pred["world_points"], gt["world_points"], gt["valid"], dynamic)
        if "dynamic_mask" in gt:
            known = gt["valid"].bool()
            if "dynamic_mask_valid" in gt:
                known = known & gt["dynamic_mask_valid"].bool()[..., None, None]
            metrics["mask"].update(pred["dynamic_logits"], gt["dynamic_mask"], known)

    # ------------------------------------------------------------------------------------------------
    def log_examples(self, batch: dict, outputs: dict, batch_idx: int) -> None:
        """Scene 0, per frame: RGB | true depth | predicted depth | true dynamic mask | predicted mask."""
        pred, gt = outputs["predictions"], outputs["target"]
        rows = []
        for s in range(batch["images"].shape[1]):
            valid = gt["valid"][0, s].cpu().numpy()
            g = gt["depth"][0, s].float().cpu().numpy()
            lo, hi = (np.percentile(g[valid], 2), np.percentile(g[valid], 98)) if valid.any() else (None, None)
            prob = torch.sigmoid(pred["dynamic_logits"][0, s].float()).cpu().numpy()
            tiles = [to_uint8(batch["images"][0, s].float().cpu().numpy()), colorize(g, valid, lo, hi),
                     colorize(pred["depth"][0, s, ..., 0].float().cpu().numpy(), None, lo, hi)]
            if "dynamic_mask" in gt:
                tiles.append(colorize(gt["dynamic_mask"][0, s].float().cpu().numpy(), None, 0.0, 1.0))
            tiles.append(colorize(prob, None, 0.0, 1.0))
            rows.append(np.concatenate(tiles, axis=1))
        log_images(self, "val/examples", [np.concatenate(rows, axis=0)],
                   caption="rgb | true depth | predicted depth | (true mask |) predicted dynamic probability")

    def predict_step(self, batch: dict, batch_idx: int) -> dict:
        """Per scene: cameras (OpenCV camera-from-world, frame 0's coordinates), depth, time-varying points,
        confidences, ``dynamic_prob [B, S, H, W]`` and ``names``."""
        images = batch["images"]
        pred = self(images)
        extrinsics, intrinsics = pose_encoding_to_extri_intri(pred["pose_enc"], images.shape[-2:])
        out = {"images": images, "extrinsics": extrinsics, "intrinsics": intrinsics, "depth": pred["depth"][..., 0],
               "depth_conf": pred["depth_conf"], "world_points": pred["world_points"],
               "world_points_conf": pred["world_points_conf"],
               "dynamic_prob": torch.sigmoid(pred["dynamic_logits"].float())}
        out["names"] = list(batch.get("name", [f"scene{batch_idx:05d}_{i}" for i in range(images.shape[0])]))
        return out
