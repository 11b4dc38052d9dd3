"""``GeometryTask``: fine-tune VGGT's camera / depth / point (/ track) heads, as the reference trainer does.

Batches are scene dicts (``vggt_ft.data.synthetic.render_scene``'s keys, batched): ``images [B, S, 3, H, W]``,
``depth [B, S, H, W]``, ``world_points [B, S, H, W, 3]``, ``valid [B, S, H, W]``, ``extrinsics [B, S, 3, 4]``,
``intrinsics [B, S, 3, 3]`` and optionally ``tracks [B, S, N, 2]`` / ``track_visibility [B, S, N]``. Ground
truth is normalised into frame 0's camera at unit mean point distance (:func:`normalize_scene`), which is what
VGGT predicts.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
from lightning.pytorch.callbacks import BasePredictionWriter
from torch import Tensor, nn

from vggt_ft.cameras import pose_encoding_to_extri_intri
from vggt_ft.backbone.module import VGGTBackbone
from vggt_ft.loggers import colorize, log_images, to_uint8
from vggt_ft.scene_outputs import (ScenePredictionWriter, SceneOutputs, as_numpy, depth_points,
                                   images_to_uint8)
from vggt_ft.supervision.metrics import CameraPoseAUC, DepthMetrics, PointMapMetrics
from vggt_ft.supervision.normalize import normalize_scene
from vggt_ft.tasks.base import TaskModule

from .losses import GeometryLoss

# Where a scene's point cloud comes from: depth unprojected with the predicted cameras, or the point head.
PLY_SOURCES = ("depth", "point_map")


class GeometryTask(TaskModule):
    """Args:
        backbone: a :class:`VGGTBackbone` with (some of) the ``camera``, ``depth``, ``point``, ``track`` heads.
        loss: the multi-task loss (reference weights by default).
        num_query_points: tracks queried per scene when the backbone has the track head and the batch has
            tracks (the first ones visible in frame 0; VGGT's tracker queries frame 0).
        auc_thresholds: pose AUC thresholds in degrees (the paper reports 30).
        **kwargs: :class:`TaskModule`'s optimiser, schedule, clipping and logging options.
    """

    evaluation_hparams = TaskModule.evaluation_hparams + ("auc_thresholds",)

    def __init__(self, backbone: VGGTBackbone, loss: GeometryLoss | None = None, num_query_points: int = 32,
                 auc_thresholds: tuple[int, ...] = (30,), **kwargs) -> None:
        super().__init__(backbone, **kwargs)
        self.loss = loss if loss is not None else GeometryLoss()
        self.num_query_points = int(num_query_points)
        self.metrics = nn.ModuleDict({
            stage: nn.ModuleDict({"pose": CameraPoseAUC(auc_thresholds), "depth": DepthMetrics(),
                                  "points": PointMapMetrics(max_points=4096)})
            for stage in ("val", "test")})

    # ------------------------------------------------------------------------------------------------
    def _queries(self, batch: dict) -> tuple[Tensor | None, dict]:
        """Query points from the ground-truth tracks: those visible in frame 0 first, ``num_query_points`` of them."""
        if not self.backbone.has_tracker or "tracks" not in batch:
            return None, batch
        tracks, visible = batch["tracks"], batch["track_visibility"].bool()
        order = torch.argsort((~visible[:, 0]).to(torch.int8), dim=1, stable=True)[:, : self.num_query_points]
        take = lambda x: torch.gather(x, 2, order[:, None, :, None].expand(-1, x.shape[1], -1, x.shape[-1]))  # noqa: E731
        tracks = take(tracks)
        visible = take(visible[..., None])[..., 0]
        # Scenes with fewer visible tracks fill up with unsupervised ones (the loss masks them); their frame-0
        # positions may lie outside the image, so clamp the queries into it.
        H, W = batch["images"].shape[-2:]
        limit = torch.tensor([W - 1, H - 1], dtype=tracks.dtype, device=tracks.device)
        queries = torch.minimum(tracks[:, 0].clamp_min(0), limit)
        return queries, {**batch, "tracks": tracks, "track_visibility": visible}

    def forward(self, images: Tensor, query_points: Tensor | None = None) -> dict:
        return self.backbone(images, query_points)

    def compute_loss(self, batch: dict, stage: str) -> tuple[dict[str, Tensor], dict]:
        query_points, batch = self._queries(batch)
        target, _ = normalize_scene(batch)
        predictions = self(batch["images"], query_points)
        losses = self.loss(predictions, target)
        return losses, {"predictions": predictions, "target": target}

    def update_metrics(self, batch: dict, outputs: dict, stage: str) -> None:
        pred, gt = outputs["predictions"], outputs["target"]
        metrics = self.metrics[stage]
        if "pose_enc" in pred:
            extrinsics, _ = pose_encoding_to_extri_intri(pred["pose_enc"], batch["images"].shape[-2:])
            metrics["pose"].update(extrinsics, gt["extrinsics"])
        if "depth" in pred:
            metrics["depth"].update(pred["depth"], gt["depth"], gt["valid"])
        if "world_points" in pred:
            metrics["points"].update(pred["world_points"], gt["world_points"], gt["valid"])

    # ------------------------------------------------------------------------------------------------
    def log_examples(self, batch: dict, outputs: dict, batch_idx: int) -> None:
        """Scene 0: RGB | GT depth | predicted depth per frame, and a top view of the camera centres."""
        pred, gt = outputs["predictions"], outputs["target"]
        rows = []
        for s in range(batch["images"].shape[1]):
            tiles = [to_uint8(batch["images"][0, s].float().cpu().numpy())]
            if "depth" in pred:
                valid = gt["valid"][0, s].cpu().numpy()
                g = gt["depth"][0, s].float().cpu().numpy()
                lo, hi = (np.percentile(g[valid], 2), np.percentile(g[valid], 98)) if valid.any() else (None, None)
                tiles.append(colorize(g, valid, lo, hi))
                tiles.append(colorize(pred["depth"][0, s, ..., 0].float().cpu().numpy(), None, lo, hi))
            rows.append(np.concatenate(tiles, axis=1))
        images = [np.concatenate(rows, axis=0)]
        if "pose_enc" in pred:
            extrinsics, _ = pose_encoding_to_extri_intri(pred["pose_enc"], batch["images"].shape[-2:])
            images.append(camera_top_view(extrinsics[0].float().cpu(), gt["extrinsics"][0].float().cpu()))
        log_images(self, "val/examples", images[:1], caption="rgb | gt depth | predicted depth")
        if len(images) > 1:
            log_images(self, "val/cameras", images[1:], caption="camera centres from above: gt green, predicted red")

    def predict_outputs(self, batch: dict) -> dict:
        """VGGT's predictions for a predict batch (a task that feeds more than the images overrides this)."""
        return self(batch["images"])

    def predict_step(self, batch: dict, batch_idx: int) -> dict:
        """Cameras, depth and points of each scene, its ``images`` and ``names`` (the batch's ``name``, else
        ``scene<batch>_<i>``)."""
        images = batch["images"]
        pred = self.predict_outputs(batch)
        out = {k: v for k, v in pred.items() if isinstance(v, Tensor) and k != "images"}
        out["images"] = images  # the writer's point colours
        if "pose_enc" in pred:
            out["extrinsics"], out["intrinsics"] = pose_encoding_to_extri_intri(pred["pose_enc"], images.shape[-2:])
        out["names"] = list(batch.get("name", [f"scene{batch_idx:05d}_{i}" for i in range(images.shape[0])]))
        return out


class GeometryPredictionWriter(ScenePredictionWriter, BasePredictionWriter):
    """Writes each scene :meth:`GeometryTask.predict_step` predicts, every file atomically, under ``output_dir``
    (``None``: ``<run folder>/predictions``), as ``vggt-ft infer`` does (:class:`vggt_ft.scene_outputs.SceneOutputs`):

    - ``<name>.npz``: ``extrinsics [S, 3, 4]`` (OpenCV camera-from-world, frame 0's camera coordinates),
      ``intrinsics [S, 3, 3]`` pixels, ``pose_enc [S, 9]``, ``depth [S, H, W, 1]``, ``depth_conf [S, H, W]``,
      ``world_points [S, H, W, 3]``, ``world_points_conf [S, H, W]`` (float32; the track head's outputs too when
      it ran) and ``colors [S, H, W, 3]`` uint8, the input pixels.
    - ``<name>.ply`` (``ply``): a binary coloured point cloud in frame 0's camera coordinates (OpenCV axes).
      ``ply_source="depth"`` (default, as the reference demo: VGGT's paper finds depth + cameras more accurate
      than its point head) unprojects each pixel's depth with its predicted camera; ``"point_map"`` takes
      ``world_points``. Kept: finite points whose confidence (``depth_conf``, resp. ``world_points_conf``) is
      above the scene's ``conf_percentile`` percentile (all frames together; 0 keeps all), then at most
      ``max_ply_points``, drawn uniformly (fixed seed).
    - ``<name>_cameras.ply`` (``cameras``): a small frustum per camera, blue (frame 0) to red (the last).
    - ``<name>.glb`` (``glb``): the points and frusta in one glTF file (glTF's axes: ``(x, -y, -z)``).
    - ``<name>/depth_<s:04d>.png``, ``<name>/depth_conf_<s:04d>.png`` (``maps``): depth and confidence, turbo over
      the scene's 2nd-98th percentile.

    Scene names become file names through :func:`~vggt_ft.scene_outputs.safe_name` (one to one, no separator or
    dot); two scenes of one run that would write the same files are an :class:`~vggt_ft.errors.OutputError`
    naming both (:class:`~vggt_ft.scene_outputs.ScenePredictionWriter`). ``written`` lists the files written, in
    order.
    """

    def __init__(self, output_dir: str | None = None, ply: bool = True, cameras: bool = True, glb: bool = True,
                 maps: bool = True, conf_percentile: float = 50.0, max_ply_points: int | None = 2_000_000,
                 ply_source: str = "depth") -> None:
        super().__init__(write_interval="batch")
        if ply_source not in PLY_SOURCES:
            raise ValueError(f"ply_source must be one of {PLY_SOURCES}, got {ply_source!r}")
        self.output_dir = output_dir
        self.outputs = SceneOutputs(ply=ply, cameras=cameras, glb=glb, maps=maps, conf_percentile=conf_percentile,
                                    max_points=max_ply_points)
        self.ply_source = ply_source
        self.written: list[Path] = []

    def write_scene(self, folder: str | Path, name: str, scene: dict) -> list[Path]:
        """Write one scene (``predict_step``'s arrays without the batch dim) as ``folder/name.*``; returns the
        paths."""
        for key in ("images", "extrinsics", "intrinsics", "depth", "depth_conf"):
            if key not in scene:
                raise ValueError(f"scene {name}: the prediction has no {key!r} (the writer needs the camera and "
                                 f"depth heads); it has {sorted(scene)}")
        colors = images_to_uint8(scene["images"])
        arrays = {k: as_numpy(v) for k, v in scene.items() if k != "images"}
        arrays["colors"] = colors
        pinhole = arrays["extrinsics"], arrays["intrinsics"]
        if self.ply_source == "depth":
            points, conf = depth_points(arrays["depth"], *pinhole), arrays["depth_conf"]
        else:
            if "world_points" not in arrays:
                raise ValueError(f"scene {name}: ply_source='point_map' needs the point head's world_points")
            points, conf = arrays["world_points"], arrays["world_points_conf"]
        return self.outputs.write(folder, name, arrays, points=points, conf=conf, colors=colors, pinhole=pinhole)


def camera_top_view(pred_extrinsics: Tensor, gt_extrinsics: Tensor, size: int = 256) -> np.ndarray:
    """Camera centres (x, z of frame 0's camera) seen from above: ground truth green, predicted red, linked."""
    def centres(e: Tensor) -> np.ndarray:
        e = e.detach().float().cpu().numpy()  # numpy: no autocast reaches this
        R, t = e[:, :, :3], e[:, :, 3]
        return (-(R.transpose(0, 2, 1) @ t[..., None])[..., 0])[:, [0, 2]]

    p, g = centres(pred_extrinsics), centres(gt_extrinsics)
    both = np.concatenate([p, g])
    lo, hi = both.min(0), both.max(0)
    span = max(float((hi - lo).max()), 1e-6)
    to_px = lambda c: (16 + (c - lo) / span * (size - 32)).astype(int)  # noqa: E731
    canvas = np.full((size, size, 3), 255, np.uint8)
    for a, b in zip(to_px(g), to_px(p)):
        cv2.line(canvas, tuple(map(int, a)), tuple(map(int, b)), (160, 160, 160), 1)
        cv2.circle(canvas, tuple(map(int, a)), 4, (0, 170, 0), -1)
        cv2.circle(canvas, tuple(map(int, b)), 3, (220, 0, 0), -1)
    return canvas
