"""The priors task: VGGT's geometry fine-tuning with known intrinsics, poses and depth fed in where a frame has them.

A :class:`~vggt_ft.tasks.geometry.GeometryTask` (same losses on the same outputs, same metrics) whose forward adds
a :class:`~vggt_ft.tasks.priors.encoder.PriorEncoder`'s offsets to the patch tokens. In training each prior of
each frame is dropped with ``drop_probability`` (MapAnything trains with random subsets of its inputs), and depth
is thinned to ``depth_density`` of its valid pixels (a sparse sensor; in evaluation too, at fixed pixels); validation
and test give ``eval_priors`` to every frame, so their metrics say what the priors bring (compare with ``eval_priors: []``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from vggt_ft.backbone.module import VGGTBackbone
from vggt_ft.supervision.normalize import normalize_scene
from vggt_ft.tasks.geometry import GeometryLoss, GeometryTask

from .encoder import PRIORS, PriorEncoder, check_priors
from .inputs import batch_priors


class PriorsTask(GeometryTask):
    """Args:
        backbone: a :class:`VGGTBackbone` with (some of) the camera, depth, point heads; its ``trainable`` policy
            is the aggregator's (``frozen``: the adapters alone learn; ``lora``; ``full``).
        loss: the geometry loss.
        priors: which priors the encoder takes (:data:`~vggt_ft.tasks.priors.encoder.PRIORS`).
        drop_probability: in training, the chance that a frame's prior is withheld (each prior, each frame).
        depth_density: in training, the share of a frame's valid depth pixels given as its depth prior (1: dense).
        eval_priors: the priors every frame gets in validation, test and predict (``[]``: none, VGGT unchanged).
        **kwargs: :class:`GeometryTask`'s options.
    """

    evaluation_hparams = GeometryTask.evaluation_hparams + ("eval_priors",)

    def __init__(self, backbone: VGGTBackbone, loss: GeometryLoss | None = None,
                 priors: Sequence[str] = PRIORS, drop_probability: float = 0.5, depth_density: float = 0.01,
                 eval_priors: Sequence[str] = PRIORS, **kwargs) -> None:
        super().__init__(backbone, loss, **kwargs)
        self.priors = check_priors(priors, "priors")
        self.eval_priors = check_priors(eval_priors, "eval_priors")
        if not set(self.eval_priors) <= set(self.priors):
            raise ValueError(f"eval_priors {list(self.eval_priors)} must be among priors {list(self.priors)}")
        if not 0.0 <= drop_probability <= 1.0:
            raise ValueError(f"drop_probability must be in [0, 1], got {drop_probability}")
        if not 0.0 < depth_density <= 1.0:
            raise ValueError(f"depth_density must be in (0, 1], got {depth_density}")
        self.drop_probability = float(drop_probability)
        self.depth_density = float(depth_density)
        self.prior_encoder = PriorEncoder(backbone.config.embed_dim, backbone.patch_size, self.priors)

    # ------------------------------------------------------------------------------------------------
    def forward(self, images: Tensor, query_points: Tensor | None = None, priors: dict | None = None) -> dict:
        """VGGT's predictions for ``images`` ``[B, S, 3, H, W]`` given ``priors`` (see :class:`PriorEncoder`; the
        ``images`` key is added here). Without priors (``None``, or no frame with one): VGGT itself."""
        return self.backbone(images, query_points, patch_offset=self.prior_encoder.offset(images, priors))

    def batch_priors(self, batch: dict, given: Sequence[str], drop: bool, generator: torch.Generator | None = None
                     ) -> dict:
        """:func:`~vggt_ft.tasks.priors.inputs.batch_priors` with this task's drop probability and depth density."""
        return batch_priors(batch, given, drop, self.drop_probability, self.depth_density, generator)

    def export_metadata(self) -> dict[str, str]:
        """What `vggt-ft infer` needs to rebuild the prior encoder from the exported file and feed it as trained."""
        return {"priors": ",".join(self.priors), "depth_density": repr(self.depth_density)}

    def compute_loss(self, batch: dict, stage: str) -> tuple[dict[str, Tensor], dict]:
        query_points, batch = self._queries(batch)
        target, _ = normalize_scene(batch)
        training = stage == "train"
        priors = self.batch_priors(batch, self.priors if training else self.eval_priors, drop=training)
        predictions = self(batch["images"], query_points, priors)
        losses = self.loss(predictions, target)
        return losses, {"predictions": predictions, "target": target}

    def predict_outputs(self, batch: dict) -> dict:
        """VGGT's predictions with the batch's own ``eval_priors`` (cameras, depth) given."""
        return self(batch["images"], None, self.batch_priors(batch, self.eval_priors, drop=False))
