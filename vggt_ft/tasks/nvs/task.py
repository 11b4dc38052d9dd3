"""``NVSTask``: fine-tune VGGT for pose-free novel view synthesis (the paper's VGGT-NVS, LVSM's protocol).

Batches are the NVS sample dicts of :mod:`vggt_ft.tasks.nvs.data`, batched: ``context_images [B, Sc, 3, H, W]``,
``target_images [B, St, 3, H, W]``, ``target_extrinsics [B, St, 3, 4]`` / ``target_intrinsics [B, St, 3, 3]`` in the
first context view's normalised frame, ``name`` (B strings). Context cameras may be in the batch; they are never
read (the model is not given input cameras).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from vggt_ft.backbone.module import VGGTBackbone
from vggt_ft.loggers import label_rows, log_images, to_uint8
from vggt_ft.tasks.base import TaskModule

from .losses import NVSLoss
from .metrics import NVSMetrics, psnr_per_image
from .model import NVSNetwork
from .rays import plucker_rays

__all__ = ["NVSTask", "example_grid"]


class NVSTask(TaskModule):
    """Args:
        backbone: a :class:`VGGTBackbone`, usually with ``heads: []`` (only the aggregator is used).
        loss: the image loss; default ``NVSLoss(perceptual_weight=0)``, MSE only, which needs no extra weights
            (the paper preset asks for LVSM's ``0.5`` LPIPS, and fails at construction where LPIPS is missing).
        joint_targets: render all targets of a scene in one sequence (see :mod:`vggt_ft.tasks.nvs.model`);
            default one sequence per target, as LVSM.
        target_chunk_size: targets rendered per forward pass at evaluation and prediction (``None``: all at
            once); with ``joint_targets=False`` chunking does not change the images.
        head_features: DPT fusion width (default: the backbone config's).
        lpips_metric: report LPIPS in validation / test where it is available.
        max_logged_scenes: validation scenes of batch 0 that get an example grid.
        **kwargs: :class:`TaskModule`'s optimiser, schedule, clipping and logging options.
    """

    evaluation_hparams = TaskModule.evaluation_hparams + ("target_chunk_size", "lpips_metric", "max_logged_scenes")

    def __init__(self, backbone: VGGTBackbone, loss: NVSLoss | None = None, joint_targets: bool = False,
                 target_chunk_size: int | None = None, head_features: int | None = None, lpips_metric: bool = True,
                 max_logged_scenes: int = 4, **kwargs) -> None:
        super().__init__(backbone, **kwargs)
        self.loss = loss if loss is not None else NVSLoss(perceptual_weight=0.0)
        self.nvs = NVSNetwork(backbone, joint_targets=joint_targets, head_features=head_features)
        if target_chunk_size is not None and target_chunk_size < 1:
            raise ValueError(f"target_chunk_size must be >= 1 or None, got {target_chunk_size}")
        self.target_chunk_size = target_chunk_size
        self.max_logged_scenes = int(max_logged_scenes)
        self.metrics = nn.ModuleDict({stage: NVSMetrics(lpips=lpips_metric) for stage in ("val", "test")})

    # ------------------------------------------------------------------------------------------------
    def forward(self, context_images: Tensor, target_extrinsics: Tensor, target_intrinsics: Tensor,
                chunk_size: int | None = None) -> Tensor:
        """Render targets ``[B, St, 3, H, W]`` in (0, 1) of the cameras ``[B, St, 3, 4]`` / ``[B, St, 3, 3]``
        (view 0's normalised frame, pixels of the ``H x W`` context images), ``chunk_size`` targets at a time."""
        H, W = context_images.shape[-2:]
        St = target_extrinsics.shape[1]
        chunk = chunk_size or St
        outputs = []
        for start in range(0, St, chunk):
            # Rays in float32 even under bf16 autocast: moments and directions lose little, but cheaply so.
            rays = plucker_rays(target_extrinsics[:, start:start + chunk].float(),
                                target_intrinsics[:, start:start + chunk].float(), H, W)
            outputs.append(self.nvs(self.backbone, context_images, rays))
        return torch.cat(outputs, dim=1)

    def compute_loss(self, batch: dict, stage: str) -> tuple[dict[str, Tensor], dict]:
        chunk = None if stage == "train" else self.target_chunk_size
        pred = self(batch["context_images"], batch["target_extrinsics"], batch["target_intrinsics"], chunk)
        losses = self.loss(pred, batch["target_images"])
        return losses, {"pred": pred}

    def update_metrics(self, batch: dict, outputs: dict, stage: str) -> None:
        self.metrics[stage].update(outputs["pred"], batch["target_images"], scene_ids=batch.get("name"))

    # ------------------------------------------------------------------------------------------------
    def log_examples(self, batch: dict, outputs: dict, batch_idx: int) -> None:
        """One grid per validation scene of the batch: inputs | targets | predictions, top to bottom."""
        count = min(self.max_logged_scenes, batch["context_images"].shape[0])
        grids = [example_grid(batch["context_images"][b], batch["target_images"][b], outputs["pred"][b])
                 for b in range(count)]
        log_images(self, "val/examples", grids, caption="inputs (top) | targets | predicted (bottom)")

    def predict_step(self, batch: dict, batch_idx: int, dataloader_idx: int = 0) -> dict:
        """Render the batch's target cameras: ``{"images": [B, St, 3, H, W], "name": [B], "context_images"}``."""
        images = self(batch["context_images"], batch["target_extrinsics"], batch["target_intrinsics"],
                      self.target_chunk_size)
        return {"images": images, "name": batch.get("name"), "context_images": batch["context_images"]}


def example_grid(context: Tensor, target: Tensor, pred: Tensor, gap: int = 2) -> np.ndarray:
    """``[Sc, 3, H, W]``, ``[St, 3, H, W]`` x2 in [0, 1] -> one ``[3H + 2 gap, L + max(Sc, St) W, 3]`` uint8 image:
    rows inputs | targets | predicted (each prediction's PSNR in dB), padded with white where one row has fewer
    views, named in a label column ``L`` pixels wide on the left."""
    rows = []
    width = max(context.shape[0], target.shape[0])
    for views in (context, target, pred):
        tiles = [to_uint8(v.detach().float().cpu().numpy()) for v in views]
        h, w = tiles[0].shape[:2]
        tiles += [np.full((h, w, 3), 255, np.uint8)] * (width - len(tiles))
        rows.append(np.concatenate(tiles, axis=1))
    spacer = np.full((gap, rows[0].shape[1], 3), 255, np.uint8)
    grid = np.concatenate([rows[0], spacer, rows[1], spacer, rows[2]], axis=0)
    h = context.shape[-2]
    # Each prediction's PSNR, left to right, as many as fit under the two title lines.
    psnr = psnr_per_image(pred.detach().float().clamp(0, 1), target.detach().float())
    room = max((h - 10) // 12 + 1 - 2, 0)
    scores = "".join(f"\n{float(v):.1f}" for v in psnr[:room])
    return label_rows(grid, [("inputs", 0), ("targets", h + gap), (f"predicted\nPSNR dB{scores}", 2 * (h + gap))],
                      width=64)
