"""Prediction-time rendering: input images from a folder, target cameras (given or an orbit), PNG frames and MP4.

``vggt-ft predict nvs`` with :class:`NVSPredictImages` as the predict dataset and :class:`NVSVideoWriter` as a
callback (the ``nvs`` recipe lists it) writes, per scene, ``<output_dir>/<name>/frame_0000.png ...`` and
``<output_dir>/<name>.mp4``.

Camera frame of the targets: view 0's OpenCV camera frame (x right, y down, z forward), lengths normalised by
:func:`~vggt_ft.tasks.nvs.rays.normalize_cameras` with ``scale_mode`` (default ``"mean"``: the mean distance of the
input cameras to camera 0), which must be the mode the model was trained with (the datasets' ``scale_mode``).

The orbit without input cameras (nothing tells where the object is): it assumes the object sits on camera 0's
optical axis at ``orbit_distance`` normalised units (camera 0 at the origin, so the centre is ``(0, 0, d)``), and
turns camera 0 about the vertical axis (camera 0's y) through that centre, ``orbit_degrees`` in ``orbit_frames``
steps, each camera looking at the centre; frame 0 of the orbit is camera 0 itself. For objects seen from
evenly spread cameras at radius ``r`` the mean inter-camera distance is about ``1.6 r`` (4 views on a ring), so the
centre is at about 0.6 units: set ``orbit_distance`` from your capture. Intrinsics: a pinhole of ``fov_deg``
(horizontal) with the principal point at the image centre.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from lightning.pytorch.callbacks import BasePredictionWriter
from torch.utils.data import Dataset

from vggt_ft.images import IMAGE_EXTENSIONS
from vggt_ft.data.transforms import resize_crop
from vggt_ft.io import predictions_dir, write_mp4, write_png
from vggt_ft.scene_outputs import OutputNames, scene_names

from .data import NVSDataError, load_rgb
from .rays import SCALE_MODES, normalize_cameras

__all__ = ["NVSPredictImages", "NVSVideoWriter", "orbit_cameras", "pinhole_intrinsics", "write_frames"]

_CAMERA_KEYS = ("w2c", "fx", "fy", "cx", "cy", "w", "h")


def pinhole_intrinsics(height: int, width: int, fov_deg: float) -> torch.Tensor:
    """``[3, 3]`` float32 pixels: horizontal field of view ``fov_deg``, square pixels, principal point at the image
    centre (``(W - 1) / 2, (H - 1) / 2`` in vggt-ft's pixel-centre convention)."""
    if not 0 < fov_deg < 180:
        raise ValueError(f"fov_deg must be in (0, 180), got {fov_deg}")
    f = 0.5 * width / math.tan(math.radians(fov_deg) / 2)
    return torch.tensor([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


def orbit_cameras(num_frames: int, distance: float = 1.0, degrees: float = 360.0) -> torch.Tensor:
    """``[num_frames, 3, 4]`` float32 camera-from-world cameras orbiting the point ``(0, 0, distance)`` of camera 0's
    frame about its y axis, starting at camera 0 (``[I | 0]``) and turning ``degrees`` in equal steps (a full turn
    does not repeat the first frame), each looking at the point."""
    if num_frames < 1:
        raise ValueError(f"orbit_frames must be >= 1, got {num_frames}")
    if distance <= 0:
        raise ValueError(f"orbit_distance must be > 0 (normalised units in front of camera 0), got {distance}")
    step = math.radians(degrees) / (num_frames if abs(degrees) >= 360 else max(num_frames - 1, 1))
    centre = torch.tensor([0.0, 0.0, distance], dtype=torch.float64)
    cameras = []
    for k in range(num_frames):
        a = k * step
        # world-from-camera rotation: camera 0's axes turned by a about y, so +z still points at the centre.
        rot = torch.tensor([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]],
                           dtype=torch.float64)
        position = centre - rot @ centre
        R = rot.T
        cameras.append(torch.cat([R, (-R @ position)[:, None]], dim=1))
    return torch.stack(cameras).float()


class NVSPredictImages(Dataset):
    """One scene for prediction: the images of a folder as context views and target cameras to render.

    Args:
        images: a folder of images (sorted by name; the first is view 0, the reference) or a list of files.
        cameras_json: target cameras; ``None`` renders an orbit (module docstring). The file is
            ``{"target": [camera, ...], "context": [camera, ...] (optional)}``, ``camera = {"w2c": 4x4 or 3x4
            OpenCV world-to-camera, "fx", "fy", "cx", "cy", "w", "h"}`` in pixels of a ``w x h`` image. With
            ``context`` (one camera per image, same order), all cameras are normalised into view 0's frame with
            the context cameras setting the scale, as in training; without it, the targets are taken as already in
            that normalised frame. Intrinsics follow the resize / crop of the images to ``image_size``.
        orbit_frames, orbit_distance, orbit_degrees, fov_deg: the orbit (module docstring).
        image_size: output size, an int (square) or ``(H, W)``, multiples of 14; images are resized to cover it and
            centre-cropped.
        principal_point_origin: ``"corner"`` (default: ``cx = w / 2`` is the centre, as the dataset JSONs) or
            ``"centre"`` (vggt-ft's convention) for the JSON's ``cx, cy``.
        name: the scene's name (output folder); default the folder's name (``.``: the current folder's).
        scale_mode: how given context cameras set the scale (:data:`~vggt_ft.tasks.nvs.rays.SCALE_MODES`): the
            ``scale_mode`` of the dataset the model was trained on.
    """

    def __init__(self, images: str | Sequence[str], cameras_json: str | None = None, orbit_frames: int = 60,
                 orbit_distance: float = 1.0, orbit_degrees: float = 360.0, fov_deg: float = 50.0,
                 image_size: int | Sequence[int] = 224, principal_point_origin: str = "corner",
                 name: str | None = None, scale_mode: str = "mean") -> None:
        if scale_mode not in SCALE_MODES:
            raise ValueError(f"scale_mode must be one of {SCALE_MODES} (the training data's), got {scale_mode!r}")
        self.scale_mode = scale_mode
        self.paths = _image_paths(images)
        hw = (image_size, image_size) if isinstance(image_size, int) else tuple(int(v) for v in image_size)
        if len(hw) != 2 or min(hw) <= 0 or any(v % 14 for v in hw):
            raise ValueError(f"image_size must be positive multiples of 14 (VGGT's patch size), got {image_size!r}")
        if principal_point_origin not in ("corner", "centre"):
            raise ValueError(f"principal_point_origin must be 'corner' or 'centre', got {principal_point_origin!r}")
        self.image_hw = hw
        self.cameras_json = None if cameras_json in (None, "") else Path(cameras_json)
        self.orbit = (int(orbit_frames), float(orbit_distance), float(orbit_degrees))
        self.fov_deg = float(fov_deg)
        self.pixel_shift = 0.5 if principal_point_origin == "corner" else 0.0
        self.name = name or (scene_names([images])[0] if isinstance(images, (str, Path)) else "scene")
        orbit_cameras(*self.orbit)  # checks the orbit's arguments now, not at the first batch
        pinhole_intrinsics(*hw, self.fov_deg)

    def __len__(self) -> int:
        return 1

    def __getitem__(self, index: int) -> dict:
        if index != 0:
            raise IndexError(f"NVSPredictImages holds one scene, got index {index}")
        images = []
        for path in self.paths:
            image = load_rgb(path)
            k = torch.eye(3, dtype=torch.float64)  # the context intrinsics are unknown and never used
            images.append(resize_crop(image, k, self.image_hw)[0])
        if self.cameras_json is None:
            extrinsics = orbit_cameras(*self.orbit)
            intrinsics = pinhole_intrinsics(*self.image_hw, self.fov_deg).expand(len(extrinsics), 3, 3)
        else:
            extrinsics, intrinsics = self._json_cameras(len(images))
        return {"context_images": torch.stack(images).float(), "target_extrinsics": extrinsics.float().contiguous(),
                "target_intrinsics": intrinsics.float().contiguous(), "name": self.name}

    def _json_cameras(self, num_images: int) -> tuple[torch.Tensor, torch.Tensor]:
        path = self.cameras_json
        if not path.is_file():
            raise FileNotFoundError(f"NVSPredictImages: cameras_json {path} does not exist")
        data = json.loads(path.read_text())
        if not isinstance(data, dict) or not isinstance(data.get("target"), list) or not data["target"]:
            raise NVSDataError(f"{path}: expected an object with a non-empty 'target' list of cameras")
        context = data.get("context")
        if context is not None and len(context) != num_images:
            raise NVSDataError(f"{path}: 'context' has {len(context)} cameras for {num_images} input images")
        targets = [self._camera(c, path, f"target[{i}]") for i, c in enumerate(data["target"])]
        extrinsics = torch.stack([e for e, _ in targets])
        intrinsics = torch.stack([k for _, k in targets])
        if context is not None:
            ctx = torch.stack([self._camera(c, path, f"context[{i}]")[0] for i, c in enumerate(context)])
            both, _ = normalize_cameras(torch.cat([ctx, extrinsics]), 0, self.scale_mode, scale_views=len(ctx))
            extrinsics = both[len(ctx):]
        return extrinsics, intrinsics

    def _camera(self, camera: dict, path: Path, where: str) -> tuple[torch.Tensor, torch.Tensor]:
        missing = [k for k in _CAMERA_KEYS if not isinstance(camera, dict) or k not in camera]
        if missing:
            raise NVSDataError(f"{path}: {where} has no key {missing[0]!r} (expected keys {list(_CAMERA_KEYS)})")
        w2c = torch.as_tensor(np.asarray(camera["w2c"], dtype=np.float64))
        if tuple(w2c.shape) not in ((4, 4), (3, 4)):
            raise NVSDataError(f"{path}: {where}['w2c'] must be 4x4 or 3x4, got shape {list(w2c.shape)}")
        s = self.pixel_shift
        k = torch.tensor([[float(camera["fx"]), 0.0, float(camera["cx"]) - s],
                          [0.0, float(camera["fy"]), float(camera["cy"]) - s], [0.0, 0.0, 1.0]], dtype=torch.float64)
        # The camera describes a w x h image: move its intrinsics through the same resize / crop as the inputs.
        blank = torch.zeros(1, int(camera["h"]), int(camera["w"]))
        k = resize_crop(blank.expand(3, -1, -1), k, self.image_hw)[1]
        return w2c[:3], k


def _image_paths(images: str | Sequence[str]) -> list[Path]:
    if isinstance(images, (str, Path)):
        folder = Path(images)
        if not folder.is_dir():
            raise FileNotFoundError(f"NVSPredictImages: images folder {folder} does not exist")
        paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS)
        if not paths:
            raise FileNotFoundError(f"NVSPredictImages: no image ({', '.join(IMAGE_EXTENSIONS)}) in {folder}")
        return paths
    paths = [Path(p) for p in images]
    if not paths:
        raise ValueError("NVSPredictImages: the list of images is empty")
    return paths


def write_frames(frames: torch.Tensor, folder: str | Path, video: str | Path | None = None,
                 fps: float = 24.0) -> list[Path]:
    """Write ``[N, 3, H, W]`` RGB in [0, 1] as ``folder/frame_0000.png ...`` and, if ``video`` is given, an MP4
    (OpenCV ``VideoWriter``, ``mp4v``). Returns the written paths (PNGs, then the video)."""
    folder = Path(folder)
    pixels = (frames.detach().float().clamp(0, 1) * 255 + 0.5).to(torch.uint8).permute(0, 2, 3, 1).cpu().numpy()
    written = [write_png(folder / f"frame_{i:04d}.png", rgb) for i, rgb in enumerate(pixels)]
    if video is not None:
        written.append(write_mp4(video, pixels, fps))
    return written


class NVSVideoWriter(BasePredictionWriter):
    """Writes each predicted scene (``NVSTask.predict_step``'s output) as PNG frames and an MP4.

    Args:
        output_dir: where ``<name>/frame_*.png`` and ``<name>.mp4`` go (``None``: ``<run folder>/predictions``).
        fps: video frame rate.
        video: also write the MP4 (else PNGs only).

    ``<name>`` is the scene's name as :func:`~vggt_ft.scene_outputs.safe_name` writes it; two scenes of one run
    that would write the same files are an :class:`~vggt_ft.errors.OutputError` naming both
    (:class:`~vggt_ft.scene_outputs.OutputNames`), before either's batch is written. ``written`` lists the files
    written, in order.
    """

    def __init__(self, output_dir: str | None = None, fps: float = 24.0, video: bool = True) -> None:
        super().__init__(write_interval="batch")
        self.output_dir, self.fps, self.video = output_dir, float(fps), bool(video)
        self.written: list[Path] = []
        self.output_names = OutputNames()

    def on_predict_start(self, trainer, pl_module) -> None:
        self.output_names = OutputNames()  # a new run may write its scenes again

    def write_on_batch_end(self, trainer, pl_module, prediction, batch_indices, batch, batch_idx,
                           dataloader_idx=0) -> None:
        images = prediction["images"]
        names = prediction.get("name") or [f"scene_{batch_idx:04d}_{b}" for b in range(images.shape[0])]
        if isinstance(names, str):
            names = [names]
        out = predictions_dir(self.output_dir, trainer)
        for b, name in enumerate(self.output_names.claim(names, out)):
            written = write_frames(images[b], out / name, out / f"{name}.mp4" if self.video else None, self.fps)
            self.written.extend(written)
            print(f"vggt-ft predict: wrote {len(images[b])} frames of {name} to {out / name}"
                  + (f" and {written[-1]}" if self.video else ""))
