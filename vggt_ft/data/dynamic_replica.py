"""Dynamic Replica stereo videos (animated humans and animals in Replica rooms) as dynamic fine-tuning scenes.

Layout (facebookresearch/dynamic_stereo: ``datasets/dynamic_stereo_datasets.py`` ``DynamicReplicaDataset`` and
``notebooks/Dynamic_Replica_demo.ipynb``)::

    <root>/<split>/frame_annotations_<split>.jgz     gzipped JSON list of frame annotations
    <root>/<split>/<seq>_source_<left|right>/...      images, depths, masks, trajectories (paths as annotated)

Each frame annotation is PyTorch3D Implicitron's ``FrameAnnotation`` (``pytorch3d/implicitron/dataset/types.py``)
plus ``camera_name`` (``"left"`` / ``"right"``) and ``trajectories`` (``{"path": ...}``): ``sequence_name``,
``frame_number``, ``image {path, size: [H, W]}``, ``depth {path, scale_adjustment, mask_path}``, ``mask {path}``,
``viewpoint {R, T, focal_length, principal_point, intrinsics_format}``. Paths are relative to ``<root>/<split>``.

Decode rules and where they come from:

- cameras: ``viewpoint`` is a PyTorch3D ``PerspectiveCameras`` in right-multiply form, ``X_view = X_world @ R + T``
  with view axes +X left, +Y up (types.py, docs/notes/cameras.md). As PyTorch3D's
  ``_opencv_from_cameras_projection`` (``pytorch3d/renderer/camera_conversions.py``, behind
  ``pytorch3d.utils.opencv_from_cameras_projection``): OpenCV ``R = diag(-1, -1, 1) R_p3d^T``, ``t = diag(-1, -1, 1)
  T_p3d``, ``f_px = f_ndc * s``, ``c_px = (W / 2, H / 2) - p_ndc * s`` with ``s = min(H, W) / 2`` for
  ``"ndc_isotropic"`` (per axis ``(W / 2, H / 2)`` for the legacy ``"ndc_norm_image_bounds"``, as
  ``DynamicStereo._get_pytorch3d_camera`` also accepts). That screen space has ``(0, 0)`` at the top-left corner of
  the top-left pixel (cameras.md; ``get_ndc_to_screen_transform``; the rasterizer's pixel ``i`` centre is NDC
  ``-range / 2 + (range * i + range / 2) / S``, i.e. screen ``i + 0.5``), so vggt-ft's principal point is
  ``c_px - 0.5``; a loader that keeps ``c_px`` is half a pixel off.
- depth: 16-bit PNG whose bits are float16 z-depth (``_load_16big_png_depth``) times ``depth.scale_adjustment``
  (Implicitron: ``depth = png * scale_adjustment``); in the cameras' world units (metres in Replica). Non-finite
  values and values below 1e-5 (the official ``depth_eps``) are invalid; a ``depth.mask_path``, when given, keeps
  depth where the mask is > 127.
- trajectories (left view only, says the notebook): one ``torch.save``'d dict per frame with ``traj_3d_world
  [N, 3]`` (every mesh vertex visible somewhere in the sequence, world frame), ``traj_2d [N, 3]`` (its pixel in
  columns 0-1) and ``verts_inds_vis [N]`` (visible in this frame). They are read with ``torch.load(weights_only=True)``
  only; a file that needs more is refused. ``tracks`` are ``traj_3d_world`` projected with the converted cameras
  (exact in our convention); with ``verify`` each loaded frame requires ``traj_2d - 0.5`` (the corner-origin screen
  space above) to agree with them (median <= 0.25 px) and the depth map with their camera z (median <= 5 %).
  That makes an error naming the file of ``traj_2d`` in another screen convention than the cameras (pixel centres:
  0.71 px; half a pixel along one axis: 0.5 px), cameras in another rotation convention, and depth in other units.
  It cannot see a half-pixel error that the cameras and ``traj_2d`` share (a renderer's pixel grid half a pixel
  from PyTorch3D's): ``traj_2d`` comes from the same cameras, so the offset moves with them, and the depth check
  samples smooth depth at rounded pixels. Reprojecting depth between frames would not see it either: a principal
  point off by ``d`` in every frame moves a reprojected pixel by ``(I - J) d``, ``J`` the Jacobian of the map
  between the frames' pixels (to first order): exactly 0 between the rectified stereo views, about 0.01 px
  between frames 1 degree and 3 cm apart, 0.1 px at 10 degrees (measured for 1280 x 720, f = 640 px, d = 0.5 px).
  Only the images could tell; the 0.5 rests on PyTorch3D's documented convention, not on a check of the data.
- dynamic mask: ``mask`` is the binary foreground (the animated characters, the only moving things; the Replica
  room is static) as ``Prob(fg) * 255`` (Implicitron ``MaskAnnotation``; the official loader divides by 255):
  ``dynamic_mask = mask > 127``, known for every frame that has a mask.
"""

from __future__ import annotations

import gzip
import json
import os
import pickle
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from ..images import read_image_file, read_rgb
from .point_odyssey import check_track_geometry
from .roots import require_root
from .sequences import dynamic_views_to_scene, parse_strides, sample_window, select_tracks
from .transforms import reference_target_hw, scene_item

__all__ = ["DynamicReplicaScenes", "load_trajectory", "opencv_from_pytorch3d", "read_dynamic_replica_depth",
           "read_frame_annotations"]

_DEPTH_EPS = 1e-5  # dynamic_stereo_datasets.py: depth below this is invalid
_TRACK_PX = 0.25  # median px between traj_2d - 0.5 and the projected traj_3d_world (0.71 px: centre convention)
_FLIP = np.diag([-1.0, -1.0, 1.0])  # PyTorch3D view axes (x left, y up) <-> OpenCV's (x right, y down)


def read_frame_annotations(path: str | os.PathLike) -> list[dict]:
    """The frame annotations of a ``frame_annotations_<split>.jgz`` (gzipped JSON list of dicts)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Dynamic Replica annotation file not found: {path}")
    try:
        with gzip.open(path, "rt", encoding="utf8") as file:
            frames = json.load(file)
    except (OSError, EOFError, json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"{path}: not a gzip-compressed JSON annotation file ({error})") from None
    if not isinstance(frames, list) or not all(isinstance(f, dict) for f in frames):
        raise ValueError(f"{path}: expected a JSON list of frame annotations (objects), got {type(frames).__name__}")
    return frames


def opencv_from_pytorch3d(R, T, focal_length, principal_point, image_size_hw: Sequence[int],
                          intrinsics_format: str = "ndc_isotropic") -> tuple[np.ndarray, np.ndarray]:
    """``(extrinsics [3, 4], intrinsics [3, 3])`` float64 in vggt-ft's conventions of a PyTorch3D NDC camera.

    ``R [3, 3]`` / ``T [3]`` right-multiply world-to-view (``X_view = X_world @ R + T``), ``focal_length`` /
    ``principal_point`` ``[2]`` in NDC units of ``intrinsics_format``, ``image_size_hw`` the image's ``(H, W)``.
    """
    R = np.asarray(R, dtype=np.float64)
    T = np.asarray(T, dtype=np.float64)
    f = np.asarray(focal_length, dtype=np.float64)
    p = np.asarray(principal_point, dtype=np.float64)
    if R.shape != (3, 3) or T.shape != (3,) or f.shape != (2,) or p.shape != (2,):
        raise ValueError(f"viewpoint needs R [3, 3], T [3], focal_length [2], principal_point [2], got "
                         f"{list(R.shape)}, {list(T.shape)}, {list(f.shape)}, {list(p.shape)}")
    h, w = (float(v) for v in image_size_hw)
    half = np.array([w / 2.0, h / 2.0])
    fmt = str(intrinsics_format).lower()
    if fmt == "ndc_isotropic":
        scale = np.full(2, min(half))
    elif fmt == "ndc_norm_image_bounds":
        scale = half
    else:
        raise ValueError(f"unknown intrinsics_format {intrinsics_format!r}: expected 'ndc_isotropic' or "
                         "'ndc_norm_image_bounds'")
    focal_px = f * scale
    centre = half - p * scale - 0.5  # screen origin at the top-left pixel's corner -> integer pixel centres
    K = np.array([[focal_px[0], 0.0, centre[0]], [0.0, focal_px[1], centre[1]], [0.0, 0.0, 1.0]])
    extrinsics = np.concatenate([_FLIP @ R.T, (_FLIP @ T)[:, None]], axis=1)
    return extrinsics, K


def read_dynamic_replica_depth(path: str | os.PathLike, scale_adjustment: float = 1.0,
                               mask_path: str | os.PathLike | None = None) -> np.ndarray:
    """Depth ``[H, W]`` float32 (0 = unknown) of a PNG whose 16-bit pixels are float16 bits."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Dynamic Replica depth map missing: {path}")
    raw = read_image_file(path, cv2.IMREAD_UNCHANGED)
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise ValueError(f"{path}: expected a single-channel 16-bit PNG of float16 bits, got {raw.dtype} "
                         f"{list(raw.shape)}")
    with np.errstate(invalid="ignore", over="ignore"):
        depth = raw.view(np.float16).astype(np.float32) * np.float32(scale_adjustment)
    depth[~np.isfinite(depth) | (depth < _DEPTH_EPS)] = 0.0
    if mask_path is not None:
        mask_path = Path(mask_path)
        if not mask_path.is_file():
            raise FileNotFoundError(f"Dynamic Replica depth mask missing: {mask_path}")
        mask = read_image_file(mask_path, cv2.IMREAD_GRAYSCALE)
        if mask.shape != depth.shape:
            raise ValueError(f"{mask_path}: depth mask is {list(mask.shape)}, depth map is {list(depth.shape)}")
        depth[mask <= 127] = 0.0
    return depth


def load_trajectory(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """One frame's trajectory file as ``traj_3d_world [N, 3]``, ``traj_2d [N, 2]`` float64 and ``visible [N]``
    bool, loaded with ``torch.load(weights_only=True)`` only."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Dynamic Replica trajectory file missing: {path}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError, AttributeError) as error:
        first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise ValueError(f"{path}: not loadable with torch.load(weights_only=True) ({first}); expected a dict of "
                         "tensors traj_3d_world [N, 3], traj_2d [N, 2 or 3], verts_inds_vis [N]. Files that need "
                         "arbitrary unpickling are refused") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a dict of tensors, got {type(data).__name__}")
    arrays = {}
    for key in ("traj_3d_world", "traj_2d", "verts_inds_vis"):
        value = data.get(key)
        if not isinstance(value, torch.Tensor):
            raise ValueError(f"{path}: missing tensor {key!r} (has {sorted(map(str, data))})")
        arrays[key] = value.detach().cpu()
    world, pixels, visible = arrays["traj_3d_world"], arrays["traj_2d"], arrays["verts_inds_vis"]
    n = world.shape[0] if world.ndim == 2 else -1
    if world.shape != (n, 3) or pixels.ndim != 2 or pixels.shape[0] != n or pixels.shape[1] not in (2, 3) \
            or visible.shape != (n,):
        raise ValueError(f"{path}: expected traj_3d_world [N, 3], traj_2d [N, 2 or 3], verts_inds_vis [N], got "
                         f"{list(world.shape)}, {list(pixels.shape)}, {list(visible.shape)}")
    return {"traj_3d_world": world.double().numpy(), "traj_2d": pixels[:, :2].double().numpy(),
            "visible": visible.numpy().astype(bool) if visible.dtype == torch.bool
            else np.nan_to_num(visible.double().numpy()) != 0}


@dataclass
class _Frame:
    number: int
    entry: dict  # the raw annotation


def _path_field(entry: dict, key: str) -> str | None:
    """``entry[key]["path"]`` (or a bare string), ``None`` when absent."""
    value = entry.get(key)
    if value is None:
        return None
    if isinstance(value, str):
        return value
    if isinstance(value, dict) and isinstance(value.get("path"), str):
        return value["path"]
    raise ValueError(f"field {key!r} must be a path string or an object with a 'path' string, got {value!r}")


class DynamicReplicaScenes(Dataset):
    """Dynamic Replica sequences of one camera as a dataset of dynamic scenes: one item per sequence, a temporal
    window of its frames.

    Args:
        root: the dataset folder holding ``<split>/frame_annotations_<split>.jgz``; from a recipe, ``--data.root``.
        split: ``"train"``, ``"valid"``, ``"test"``.
        camera: ``"left"`` (the view with trajectories) or ``"right"`` (then ``num_tracks`` must be 0).
        sequences: sequence names to use (each must be annotated); ``None``: all.
        num_frames: frames per item when the item is a plain index.
        stride: frame step of the window, or a list to draw one from per item.
        out_hw: fixed output ``(H, W)``; by default :func:`reference_target_hw` of the frames' size.
        long_side: long output side when ``out_hw`` is not given (a multiple of 14).
        seed: base seed; an item's frames and tracks depend on ``(seed, epoch, index, num_frames)``.
        centre_principal_point: crop around the principal point like the reference trainer; else scale-and-crop.
        num_tracks: tracks per item (drawn among those visible in at least one frame, padded with invalid ones);
            ``None``: all of them; 0: no track keys and no trajectory files read.
        verify: check every loaded frame's trajectories against its cameras and depth (module docstring).

    Items: ``index`` or ``(index, num_frames)``. Returns (``S`` frames in time order, ``N`` tracks) float32
    ``images [S, 3, H, W]``, ``depth [S, H, W]``, ``valid [S, H, W]`` bool, ``world_points`` / ``cam_points
    [S, H, W, 3]``, ``extrinsics [S, 3, 4]``, ``intrinsics [S, 3, 3]``, ``dynamic_mask [S, H, W]`` /
    ``dynamic_mask_valid [S]`` bool, ``track_points_world [S, N, 3]``, ``tracks [S, N, 2]`` pixels,
    ``track_visibility`` / ``track_valid [S, N]`` bool (valid: finite and in front of the camera),
    ``frame_indices [S]`` int64 (positions in the sequence) and ``name`` (the sequence).
    """

    takes_frame_count = True  # items may be (index, num_frames): see SceneDataModule
    data_roots = {"root": "root"}  # filled by vggt-ft from --data.root (vggt_ft.data.roots)

    def __init__(
        self,
        root: str | os.PathLike | None = None,
        split: str = "train",
        camera: Literal["left", "right"] = "left",
        sequences: Sequence[str] | None = None,
        num_frames: int = 8,
        stride: int | Sequence[int] = 1,
        out_hw: Sequence[int] | None = None,
        long_side: int = 518,
        seed: int = 0,
        centre_principal_point: bool = True,
        num_tracks: int | None = 256,
        verify: bool = True,
    ) -> None:
        if camera not in ("left", "right"):
            raise ValueError(f"DynamicReplicaScenes camera must be 'left' or 'right', got {camera!r}")
        if num_tracks is not None and num_tracks < 0:
            raise ValueError(f"num_tracks must be >= 0 or None, got {num_tracks}")
        if camera == "right" and num_tracks != 0:
            raise ValueError("Dynamic Replica trajectories exist for the left view only: set num_tracks=0 with "
                             "camera='right'")
        self.root, self.split, self.camera = require_root(root, "DynamicReplicaScenes", "root"), split, camera
        self.data_dir = self.root / split
        self.annotation_path = self.data_dir / f"frame_annotations_{split}.jgz"
        self.num_frames, self.strides = int(num_frames), parse_strides(stride)
        self.out_hw, self.long_side, self.seed, self.epoch = out_hw, int(long_side), int(seed), 0
        self.centre_principal_point, self.num_tracks, self.verify = centre_principal_point, num_tracks, verify
        grouped: dict[str, list[_Frame]] = defaultdict(list)
        for i, entry in enumerate(read_frame_annotations(self.annotation_path)):
            where = f"{self.annotation_path}: frame annotation {i}"
            try:
                name, cam = entry["sequence_name"], entry.get("camera_name")
                number = int(entry["frame_number"])
            except (KeyError, TypeError, ValueError) as error:
                raise ValueError(f"{where}: needs sequence_name and frame_number ({error!r})") from None
            if cam not in ("left", "right"):
                raise ValueError(f"{where}: camera_name is {cam!r}, expected 'left' or 'right'")
            if cam == camera:
                self._check_entry(entry, where)
                grouped[name].append(_Frame(number, entry))
        names = sorted(grouped) if sequences is None else list(sequences)
        for name in names:
            if name not in grouped:
                raise ValueError(f"{self.annotation_path}: no {camera} frames of sequence {name!r}")
        self.sequences = [(name, sorted(grouped[name], key=lambda f: f.number)) for name in names]
        if not self.sequences:
            raise ValueError(f"{self.annotation_path}: no {camera} frames annotated")

    def _check_entry(self, entry: dict, where: str) -> None:
        """Require the fields the loader reads (so a malformed file fails when the dataset is built)."""
        try:
            image, viewpoint = entry["image"], entry["viewpoint"]
            size = [int(v) for v in image["size"]]
            if len(size) != 2 or min(size) <= 0 or not isinstance(image["path"], str):
                raise ValueError("image needs path and size [H, W]")
            for key in ("R", "T", "focal_length", "principal_point"):
                viewpoint[key]
            if _path_field(entry, "depth") is None:
                raise ValueError("no depth path")
            _path_field(entry, "mask")
            if self.num_tracks != 0 and _path_field(entry, "trajectories") is None:
                raise ValueError("no trajectories path (set num_tracks=0 to load without tracks)")
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"{where} ({entry.get('sequence_name')!r} frame {entry.get('frame_number')!r}): needs "
                             "image {path, size}, depth {path}, viewpoint {R, T, focal_length, principal_point, "
                             f"intrinsics_format}}, trajectories {{path}}: {error}") from None

    def __len__(self) -> int:
        return len(self.sequences)

    def set_epoch(self, epoch: int) -> None:
        """Draw different windows and tracks for the same item in a new epoch."""
        self.epoch = int(epoch)

    def load_view(self, name: str, frame: _Frame) -> tuple[dict, dict | None]:
        """One frame at its own resolution (a dict for :func:`dynamic_views_to_scene`) and its trajectories
        (``None`` without tracks)."""
        entry = frame.entry
        where = f"Dynamic Replica {name} frame {frame.number}"
        image_path = self.data_dir / entry["image"]["path"]
        image = read_rgb(image_path)
        hw = tuple(int(v) for v in entry["image"]["size"])
        if image.shape[:2] != hw:
            raise ValueError(f"{image_path}: image is {list(image.shape[:2])}, its annotation says size {list(hw)}")
        viewpoint = entry["viewpoint"]
        try:
            E, K = opencv_from_pytorch3d(viewpoint["R"], viewpoint["T"], viewpoint["focal_length"],
                                         viewpoint["principal_point"], hw,
                                         viewpoint.get("intrinsics_format", "ndc_norm_image_bounds"))
        except ValueError as error:
            raise ValueError(f"{self.annotation_path}: {where}: {error}") from None
        if not (np.isfinite(E).all() and np.isfinite(K).all() and K[0, 0] > 0 and K[1, 1] > 0):
            raise ValueError(f"{self.annotation_path}: {where}: viewpoint is not finite or has focal <= 0")
        depth_info = entry["depth"] if isinstance(entry["depth"], dict) else {}
        mask_rel = depth_info.get("mask_path")
        depth = read_dynamic_replica_depth(self.data_dir / _path_field(entry, "depth"),
                                           float(depth_info.get("scale_adjustment") or 1.0),
                                           None if mask_rel is None else self.data_dir / mask_rel)
        if depth.shape != hw:
            raise ValueError(f"{self.data_dir / _path_field(entry, 'depth')}: depth is {list(depth.shape)}, the "
                             f"image is {list(hw)}")
        mask_rel = _path_field(entry, "mask")
        mask = None
        if mask_rel is not None:
            mask_path = self.data_dir / mask_rel
            if not mask_path.is_file():
                raise FileNotFoundError(f"Dynamic Replica mask missing: {mask_path}")
            mask = read_image_file(mask_path, cv2.IMREAD_GRAYSCALE)
            if mask.shape != hw:
                raise ValueError(f"{mask_path}: mask is {list(mask.shape)}, the image is {list(hw)}")
            mask = torch.from_numpy(mask > 127)
        view = {"image": torch.from_numpy(image).permute(2, 0, 1), "intrinsics": torch.from_numpy(K),
                "extrinsics": torch.from_numpy(E), "depth": torch.from_numpy(depth), "dynamic_mask": mask,
                "dynamic_mask_valid": mask is not None}
        if self.num_tracks == 0:
            return view, None
        traj_path = self.data_dir / _path_field(entry, "trajectories")
        traj = load_trajectory(traj_path)
        world = traj["traj_3d_world"]
        cam = world @ E[:, :3].T + E[:, 3]
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            pixels = cam[:, :2] / cam[:, 2:] * K[[0, 1], [0, 1]] + K[:2, 2]
        finite = np.isfinite(pixels).all(-1) & np.isfinite(world).all(-1)
        traj["valid"] = finite
        traj["visible"] &= finite
        if self.verify:
            check_track_geometry(
                f"{traj_path} ({where})", traj["traj_2d"] - 0.5, world, traj["visible"], E, K, depth, _TRACK_PX,
                hint=" (traj_2d are taken in PyTorch3D's screen space, origin at the top-left pixel's corner; an "
                     "offset of about +-0.5 in x and y means the pixel-centre convention)")
        view["tracks"] = torch.from_numpy(np.where(finite[:, None], pixels, 0.0))
        return view, traj

    def __getitem__(self, item) -> dict:
        index, num_frames = scene_item(item, self.num_frames)
        if not 0 <= index < len(self):
            raise IndexError(f"sequence index {index} out of range for {len(self)} Dynamic Replica sequences")
        name, frames = self.sequences[index]
        rng = np.random.default_rng([self.seed, self.epoch, index, num_frames])
        stride = self.strides[int(rng.integers(len(self.strides)))]
        positions = sample_window(len(frames), num_frames, stride, rng)
        loaded = [self.load_view(name, frames[i]) for i in positions]
        views = [view for view, _ in loaded]
        out_hw = self.out_hw or reference_target_hw(*views[0]["image"].shape[1:], long_side=self.long_side)
        scene = dynamic_views_to_scene(views, out_hw, self.centre_principal_point)
        if self.num_tracks == 0:
            scene.pop("tracks", None), scene.pop("tracks_inside", None)
        else:
            trajs = [traj for _, traj in loaded]
            counts = {len(t["valid"]) for t in trajs}
            if len(counts) != 1:
                paths = [str(self.data_dir / _path_field(frames[i].entry, "trajectories")) for i in positions]
                raise ValueError(f"Dynamic Replica {name}: trajectory files of one sequence hold different numbers "
                                 f"of vertices {sorted(counts)}: {paths}")
            scene = select_tracks(scene, np.stack([t["traj_3d_world"] for t in trajs]),
                                  np.stack([t["valid"] for t in trajs]), np.stack([t["visible"] for t in trajs]),
                                  self.num_tracks, rng)
        scene["frame_indices"] = torch.tensor(positions, dtype=torch.int64)
        scene["name"] = name
        return scene
