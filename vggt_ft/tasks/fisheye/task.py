"""``FisheyeTask``: teach VGGT wide-angle and fisheye cameras (Kannala-Brandt lenses, rays past 90 degrees).

What changes against the geometry task:

- the camera head's pose encoding is kept and a :class:`DistortionHead` beside it predicts Kannala-Brandt
  k1..k4 from the same camera tokens; the encoding's FoV entries give the focal length (``fx = W / 2 /
  tan(fov_w / 2)``) and the principal point is the image centre, as in VGGT. The head starts at the coefficients
  that imitate a pinhole lens (its correction is zero-initialised), so with released weights and no fine-tuning
  every output VGGT gives stays exactly what it was, and the lens predicted is VGGT's pinhole camera to 0.1 % of
  the ray angle up to 45 degrees (a degree-9 polynomial in the angle cannot be ``tan`` exactly);
- the depth head's channel is read as **range** (distance along the pixel's ray), which stays positive past 90
  degrees where z-depth turns negative; near the axis range and z-depth coincide, which is where the released
  model starts from;
- point maps stay VGGT's (frame 0's camera coordinates), which no camera model constrains.

Supervision: ``"ground_truth"`` (scenes with depth and cameras: synthetic fisheye scenes, ScanNet++ DSLR, COLMAP
fisheye reconstructions, pinhole datasets warped by :class:`~vggt_ft.data.fisheye_views.FisheyeViews`) or
``"teacher"`` (label-free, as Fisheye3R: perspective images warped to fisheye with ``keep_source=True``; a frozen
pinhole VGGT's predictions on the perspective originals give cameras, range and points, and the warp's known
lens gives the rays).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vggt_ft.backbone.module import VGGTBackbone
from vggt_ft.cameras import (
    PINHOLE_AS_KANNALA_BRANDT,
    KannalaBrandt,
    camera_model_id,
    pose_encoding_to_extri_intri,
)
from vggt_ft.loggers import colorize, log_images, to_uint8
from vggt_ft.tasks.base import TaskModule
from vggt_ft.tasks.priors.encoder import PriorEncoder, check_priors
from vggt_ft.tasks.priors.inputs import batch_priors
from vggt_ft.supervision.metrics import CameraPoseAUC

from .losses import FisheyeLoss, ray_angle_error
from .metrics import RangeMetrics, RayErrorMetrics
from .normalize import normalize_wide_scene

__all__ = ["DistortionHead", "FisheyeTask", "lens_from_predictions"]

_PANORAMA = camera_model_id("equirectangular")
_SUPERVISION = ("ground_truth", "teacher")


class DistortionHead(nn.Module):
    """Kannala-Brandt ``k1..k4 [B, S, 4]`` from camera tokens ``[B, S, 2C]`` (the last aggregated layer's token 0,
    which VGGT's camera head reads): the pinhole-imitating coefficients plus an MLP correction whose last layer
    starts at zero, each coefficient's share scaled by ``gain / theta_ref ** (2 j)`` (``theta_ref`` = 90 degrees).

    Why the per-coefficient scale: ``k_j`` multiplies ``theta ** (2 j + 1)``, so the same step in k4 moves a ray at
    110 degrees ~50x more than one in k1 would. Scaled this way a unit of the MLP's output moves
    ``theta_d(90 deg) / theta`` by ``gain`` whichever coefficient it reaches, and k4 no longer turns optimiser noise
    into degrees of ray error at the image border.

    ``gain``: how fast the lens moves. Adam's first steps on the zero-initialised last layer move each output by
    about ``lr * |h|_1`` (``h`` the hidden activations: all weights step by ``lr`` in the same direction). A
    fisheye lens's ``theta_d(90 deg) / theta`` lies 0.01-0.4 from the pinhole-imitating one's. The tiny model from
    scratch (hidden 32, lr 2e-3) learns with gain 10; VGGT-1B's head (hidden 512, lr 5e-5) would move it ~0.1 a
    step at gain 10 (0.003 per output), so the paper preset sets 1.
    """

    def __init__(self, dim_in: int, hidden: int | None = None, gain: float = 10.0) -> None:
        super().__init__()
        hidden = hidden or max(dim_in // 4, 16)
        self.gain = float(gain)
        self.norm = nn.LayerNorm(dim_in)
        self.mlp = nn.Sequential(nn.Linear(dim_in, hidden), nn.GELU(), nn.Linear(hidden, 4))
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)
        self.register_buffer("prior", torch.tensor(PINHOLE_AS_KANNALA_BRANDT), persistent=False)
        powers = torch.arange(1, 5, dtype=torch.float32) * 2
        self.register_buffer("scale", self.gain * (math.pi / 2) ** -powers, persistent=False)

    def forward(self, camera_tokens: Tensor) -> Tensor:
        return self.prior + self.scale * self.mlp(self.norm(camera_tokens))


def lens_from_predictions(pose_enc: Tensor, distortion: Tensor, image_hw: tuple[int, int]) -> Tensor:
    """Kannala-Brandt params ``[B, S, 8]`` (fx, fy, cx, cy, k1..k4) of predicted cameras: focal from the pose
    encoding's FoV (clamped into (0, 180) degrees so the focal stays finite), centre ``(W / 2, H / 2)``."""
    H, W = image_hw
    half = (pose_enc[..., 7:9] / 2).clamp(1e-3, math.pi / 2 - 1e-3)
    fy = (H / 2) / torch.tan(half[..., 0])
    fx = (W / 2) / torch.tan(half[..., 1])
    centre = torch.tensor([W / 2, H / 2], dtype=pose_enc.dtype, device=pose_enc.device).expand(*fx.shape, 2)
    return torch.cat([fx[..., None], fy[..., None], centre, distortion.to(pose_enc.dtype)], dim=-1)


class FisheyeTask(TaskModule):
    """Args:
        backbone: a :class:`VGGTBackbone` with the ``camera``, ``depth`` and ``point`` heads.
        loss: :class:`FisheyeLoss` (its defaults when ``None``).
        distortion_hidden: hidden width of the :class:`DistortionHead` (``None``: a quarter of the token width).
        distortion_gain: the :class:`DistortionHead`'s ``gain``.
        supervision: ``"ground_truth"`` or ``"teacher"`` (label-free; needs ``teacher``): batches without ground
            truth (no ``ray_depth``) are then labelled by the teacher, those with it (validation) use it.
        teacher: the frozen pinhole VGGT for ``"teacher"`` supervision (usually the released weights). It is not
            part of the checkpoint: the recipe rebuilds it from its weights.
        auc_thresholds: pose AUC thresholds in degrees.
        priors: known lenses and poses fed in (``intrinsics``, ``pose``: the scenes' own, as the priors task feeds
            them, :class:`~vggt_ft.tasks.priors.PriorEncoder`; zero-initialised, so ``[]`` and the untrained
            adapters leave the task as it is). Fisheye scenes give range, not z-depth: no ``depth``. ``vggt-ft
            predict`` runs without them (photo folders carry no lens).
        eval_priors: the priors every frame gets in validation and test (``None``: ``priors``; ``[]``: none).
        prior_drop_probability: in training, the chance that a frame's prior is withheld (each prior, each frame).
        **kwargs: :class:`TaskModule`'s optimiser, schedule, clipping and logging options.
    """

    evaluation_hparams = TaskModule.evaluation_hparams + ("auc_thresholds", "eval_priors")

    def __init__(self, backbone: VGGTBackbone, loss: FisheyeLoss | None = None, distortion_hidden: int | None = None,
                 distortion_gain: float = 10.0, supervision: str = "ground_truth",
                 teacher: VGGTBackbone | None = None, auc_thresholds: tuple[int, ...] = (30,),
                 priors: Sequence[str] = (), eval_priors: Sequence[str] | None = None,
                 prior_drop_probability: float = 0.5, **kwargs) -> None:
        super().__init__(backbone, **kwargs)
        missing = [h for h in ("camera", "depth", "point") if h not in backbone.heads]
        if missing:
            raise ValueError(f"the fisheye task needs the backbone heads camera, depth and point; {missing} are not "
                             f"built (backbone heads: {backbone.heads})")
        if supervision not in _SUPERVISION:
            raise ValueError(f"supervision must be one of {_SUPERVISION}, got {supervision!r}")
        if supervision == "teacher" and teacher is None:
            raise ValueError("supervision 'teacher' needs a teacher backbone (the frozen pinhole VGGT)")
        self.priors = check_priors(priors, "priors")
        self.eval_priors = self.priors if eval_priors is None else check_priors(eval_priors, "eval_priors")
        if "depth" in self.priors or not set(self.eval_priors) <= set(self.priors):
            raise ValueError(f"priors {list(self.priors)} / eval_priors {list(self.eval_priors)}: the fisheye task takes "
                             "intrinsics and pose (its scenes give range, not z-depth), eval_priors among priors")
        if not 0.0 <= prior_drop_probability <= 1.0:
            raise ValueError(f"prior_drop_probability must be in [0, 1], got {prior_drop_probability}")
        self.prior_drop_probability = float(prior_drop_probability)
        self.prior_encoder = (PriorEncoder(backbone.config.embed_dim, backbone.patch_size, self.priors)
                              if self.priors else None)
        self.loss = loss if loss is not None else FisheyeLoss()
        self.distortion_head = DistortionHead(backbone.token_dim, distortion_hidden, distortion_gain)
        self.supervision = supervision
        # Kept outside the module tree: frozen, not optimised, not checkpointed, not wrapped by DDP.
        self._teacher = [teacher.requires_grad_(False).eval()] if teacher is not None else []
        self.metrics = nn.ModuleDict({
            stage: nn.ModuleDict({"pose": CameraPoseAUC(auc_thresholds), "rays": RayErrorMetrics(),
                                  "range": RangeMetrics()})
            for stage in ("val", "test")})

    @property
    def teacher(self) -> VGGTBackbone | None:
        return self._teacher[0] if self._teacher else None

    # ------------------------------------------------------------------------------------------------
    def forward(self, images: Tensor, priors: dict | None = None) -> dict:
        """``images [B, S, 3, H, W]`` in [0, 1] -> VGGT's predictions plus ``distortion [B, S, 4]``, ``kb_params
        [B, S, 8]`` (the predicted lens), ``ray_depth [B, S, H, W]`` and ``ray_depth_conf`` (the depth head's
        outputs read as range). ``priors``: known lenses / poses (:class:`~vggt_ft.tasks.priors.PriorEncoder`'s
        keys), when the task takes them."""
        last = self.backbone.config.num_layers - 1
        offset = None if self.prior_encoder is None else self.prior_encoder.offset(images, priors)
        pred = self.backbone(images, extra_layers=[last], patch_offset=offset)
        tokens = pred.pop("aggregated_tokens")[last][:, :, 0]
        with torch.autocast(device_type=images.device.type, enabled=False):
            pred["distortion"] = self.distortion_head(tokens.float())
            pred["kb_params"] = lens_from_predictions(pred["pose_enc"].float(), pred["distortion"], images.shape[-2:])
        pred["ray_depth"] = pred["depth"][..., 0]
        pred["ray_depth_conf"] = pred["depth_conf"]
        return pred

    def _teacher_target(self, batch: dict) -> dict:
        """Pseudo ground truth from the frozen pinhole teacher on the perspective originals (``source_images``),
        sampled where each fisheye pixel came from (``source_pixels``, bilinear)."""
        for key in ("source_images", "source_pixels", "source_valid", "source_intrinsics"):
            if key not in batch:
                raise KeyError(f"teacher supervision needs batch[{key!r}]: wrap the dataset in "
                               "vggt_ft.data.fisheye_views.FisheyeViews with keep_source: true")
        teacher = self.teacher.to(batch["images"].device)
        with torch.no_grad():
            out = teacher(batch["source_images"])
        B, S, _, Hs, Ws = batch["source_images"].shape
        extrinsics, _ = pose_encoding_to_extri_intri(out["pose_enc"].float(), (Hs, Ws))
        pixels = batch["source_pixels"].float()  # [B, S, H, W, 2]
        H, W = pixels.shape[2:4]
        # Integer pixel coordinates are pixel centres: align_corners=True maps -1 / 1 to the outer centres.
        grid = torch.stack([pixels[..., 0] / max(Ws - 1, 1), pixels[..., 1] / max(Hs - 1, 1)], -1) * 2 - 1
        maps = torch.cat([out["depth"].float(), out["world_points"].float()], dim=-1)  # [B, S, Hs, Ws, 4]
        # Border padding: source pixels within half a pixel outside the centres are inside the image.
        sampled = F.grid_sample(maps.flatten(0, 1).permute(0, 3, 1, 2), grid.flatten(0, 1), mode="bilinear",
                                padding_mode="border", align_corners=True).permute(0, 2, 3, 1).unflatten(0, (B, S))
        z, world = sampled[..., 0], sampled[..., 1:]
        K = batch["source_intrinsics"].float()[:, :, None, None]
        # The fisheye pixel's ray is the source pixel's ray: range = z |((u - cx) / fx, (v - cy) / fy, 1)|.
        a = (pixels[..., 0] - K[..., 0, 2]) / K[..., 0, 0]
        b = (pixels[..., 1] - K[..., 1, 2]) / K[..., 1, 1]
        ray_depth = z * torch.sqrt(a * a + b * b + 1)
        valid = batch["source_valid"].bool() & torch.isfinite(ray_depth) & (ray_depth > 0) & torch.isfinite(
            world).all(-1)
        target = {key: batch[key] for key in ("images", "intrinsics", "distortion", "camera_model")}
        target.update(extrinsics=extrinsics, ray_depth=torch.where(valid, ray_depth, torch.zeros_like(ray_depth)),
                      world_points=torch.where(valid[..., None], world, torch.zeros_like(world)), valid=valid)
        return target

    def compute_loss(self, batch: dict, stage: str) -> tuple[dict[str, Tensor], dict]:
        # Teacher labels stand in for missing ground truth only: validation on scenes with ground truth measures
        # the true error, also in a label-free run.
        use_teacher = self.supervision == "teacher" and "ray_depth" not in batch
        source = self._teacher_target(batch) if use_teacher else batch
        target, _ = normalize_wide_scene(source)
        training = stage == "train"
        given = self.priors if training else self.eval_priors
        priors = batch_priors(batch, given, drop=training, drop_probability=self.prior_drop_probability) if given \
            else None
        predictions = self(batch["images"], priors)
        losses = self.loss(predictions, target)
        return losses, {"predictions": predictions, "target": target}

    def update_metrics(self, batch: dict, outputs: dict, stage: str) -> None:
        pred, gt = outputs["predictions"], outputs["target"]
        metrics = self.metrics[stage]
        H, W = batch["images"].shape[-2:]
        extrinsics, _ = pose_encoding_to_extri_intri(pred["pose_enc"], (H, W))
        metrics["pose"].update(extrinsics, gt["extrinsics"])
        rays, has_ray = KannalaBrandt(pred["kb_params"].float()).rays(H, W)
        lens_frames = (gt["camera_model"] != _PANORAMA)[..., None, None]
        metrics["rays"].update(rays, has_ray, gt["rays"], gt["valid"] & lens_frames)
        metrics["range"].update(pred["ray_depth"], gt["ray_depth"], gt["valid"], gt["rays"])

    # ------------------------------------------------------------------------------------------------
    def log_examples(self, batch: dict, outputs: dict, batch_idx: int) -> None:
        """Scene 0, per frame: RGB | true range | predicted range | ray error (0 .. 10 degrees)."""
        pred, gt = outputs["predictions"], outputs["target"]
        H, W = batch["images"].shape[-2:]
        rays, has_ray = KannalaBrandt(pred["kb_params"][:1].float()).rays(H, W)
        error = torch.rad2deg(ray_angle_error(rays[0], gt["rays"][0])).float().cpu().numpy()
        rows = []
        for s in range(batch["images"].shape[1]):
            valid = gt["valid"][0, s].cpu().numpy()
            g = gt["ray_depth"][0, s].float().cpu().numpy()
            lo, hi = (np.percentile(g[valid], 2), np.percentile(g[valid], 98)) if valid.any() else (None, None)
            tiles = [to_uint8(batch["images"][0, s].float().cpu().numpy()), colorize(g, valid, lo, hi),
                     colorize(pred["ray_depth"][0, s].float().cpu().numpy(), None, lo, hi),
                     colorize(error[s], valid & has_ray[0, s].cpu().numpy(), 0.0, 10.0)]
            rows.append(np.concatenate(tiles, axis=1))
        log_images(self, "val/examples", [np.concatenate(rows, axis=0)],
                   caption="rgb | true range | predicted range | ray error 0-10 deg")

    def predict_step(self, batch: dict, batch_idx: int) -> dict:
        """Per scene: cameras (OpenCV camera-from-world in frame 0's coordinates, intrinsics, k1..k4), range,
        points, confidences, the predicted lens's rays and which pixels have one, and ``names``."""
        images = batch["images"]
        H, W = images.shape[-2:]
        pred = self(images)
        extrinsics, intrinsics = pose_encoding_to_extri_intri(pred["pose_enc"], (H, W))
        params = pred["kb_params"].float()
        intrinsics = intrinsics.clone()
        intrinsics[..., 0, 0], intrinsics[..., 1, 1] = params[..., 0], params[..., 1]
        rays, has_ray = KannalaBrandt(params).rays(H, W)
        out = {"images": images, "extrinsics": extrinsics, "intrinsics": intrinsics,
               "distortion": pred["distortion"], "ray_depth": pred["ray_depth"],
               "ray_depth_conf": pred["ray_depth_conf"], "world_points": pred["world_points"],
               "world_points_conf": pred["world_points_conf"], "rays": rays, "ray_valid": has_ray}
        out["names"] = list(batch.get("name", [f"scene{batch_idx:05d}_{i}" for i in range(images.shape[0])]))
        return out
