"""COLMAP reconstructions as geometry fine-tuning scenes.

A scene folder holds ``images/`` (files named as in the model), a sparse model in ``sparse/`` or ``sparse/0/``
(``cameras``, ``images``, ``points3D`` as ``.bin`` or ``.txt``; binary is preferred when both exist) and optionally
MVS depth maps ``stereo/depth_maps/<image name>.geometric.bin`` -- the layout of a COLMAP dense workspace.

Facts about COLMAP used here (from its documentation):

- image poses are ``qw qx qy qz tx ty tz`` world-to-camera, i.e. OpenCV camera-from-world ``[R | t]``;
- COLMAP places the centre of the top-left pixel at ``(0.5, 0.5)``, so principal points (and 2D observations)
  are shifted by -0.5 into vggt-ft's integer-at-pixel-centre convention;
- depth maps are an ASCII header ``width&height&channels&`` followed by float32 values in column-major
  ``(width, height, channels)`` order, i.e. row-major ``[channels, height, width]``.

Camera models: SIMPLE_PINHOLE and PINHOLE are used as they are. SIMPLE_RADIAL, RADIAL and OPENCV (whose radial and
tangential terms are OpenCV's) are undistorted with OpenCV onto a pinhole camera with the same focal lengths and
principal point (images bilinearly, MVS depth nearest-neighbour). With ``fisheye="native"`` the fisheye models that
are Kannala-Brandt (OPENCV_FISHEYE: ``fx fy cx cy k1 k2 k3 k4``; SIMPLE_RADIAL_FISHEYE ``f cx cy k`` and
RADIAL_FISHEYE ``f cx cy k1 k2``, COLMAP's ``theta (1 + k1 theta^2 + k2 theta^4)``; SIMPLE_FISHEYE ``f cx cy`` and
FISHEYE ``fx fy cx cy``, equidistant) are read as they are, without undistortion, as
:class:`~vggt_ft.cameras.KannalaBrandt` frames. Other models raise ``InputError`` naming the model.

The model is checked as it is read (an :class:`~vggt_ft.errors.InputError` naming the file, the camera, image or
point id and the field): camera sizes and focal lengths positive and every parameter finite, image quaternions
finite and not zero, translations and points finite, image names relative paths inside the images folder (no
``..`` component, not absolute), text files UTF-8.

pycolmap (``pycolmap.Reconstruction``) reads the same files with the same parameter order (``Camera.params_info``)
and COLMAP's pixel convention (``img_from_cam`` of the optical axis is ``(cx, cy)`` unshifted); tests/test_colmap.py
compares this reader with it.
"""

from __future__ import annotations

import math
import os
import re
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from ..cameras import CAMERA_MODELS as TOOLKIT_CAMERA_MODELS
from ..cameras import quat_to_mat
from ..errors import InputError
from ..images import read_rgb
from ..io import read_utf8
from .roots import require_root
from .transforms import (
    camera_views_to_scene,
    reference_target_hw,
    resize_nearest,
    sample_frames,
    scene_item,
    views_to_scene,
)

__all__ = [
    "CAMERA_MODELS", "FISHEYE_MODELS", "ColmapCamera", "ColmapImage", "ColmapModel", "ColmapScenes",
    "camera_intrinsics", "find_sparse_dir", "fisheye_camera", "image_extrinsics", "read_cameras", "read_depth_map",
    "read_images", "read_model", "read_points3d",
]

# COLMAP model id -> (name, number of parameters), as colmap/src/colmap/sensor/models.h numbers them.
CAMERA_MODELS = {
    0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5), 4: ("OPENCV", 8),
    5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12), 7: ("FOV", 5), 8: ("SIMPLE_RADIAL_FISHEYE", 4),
    9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12), 11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16),
    12: ("SIMPLE_DIVISION", 4), 13: ("DIVISION", 5), 14: ("SIMPLE_FISHEYE", 3), 15: ("FISHEYE", 4),
    16: ("EUCM", 6), 17: ("EQUIRECTANGULAR", 2),
}
_MODEL_PARAMS = {name: count for name, count in CAMERA_MODELS.values()}
# Which parameters are focal lengths (pycolmap's Camera.focal_length_idxs): one f first, or fx fy first.
_ONE_FOCAL = ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE",
              "SIMPLE_DIVISION", "SIMPLE_FISHEYE")
FOCAL_PARAMS = {name: ((0,) if name in _ONE_FOCAL else () if name == "EQUIRECTANGULAR" else (0, 1))
                for name in _MODEL_PARAMS}
# Below this norm a quaternion has no direction to normalise (COLMAP writes unit quaternions).
_MIN_QUATERNION_NORM = 1e-6
SUPPORTED_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")
# Fisheye models that are Kannala-Brandt with some coefficients fixed at zero: read natively with fisheye="native".
FISHEYE_MODELS = ("OPENCV_FISHEYE", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE", "SIMPLE_FISHEYE", "FISHEYE")
_KANNALA_BRANDT = TOOLKIT_CAMERA_MODELS.index("kannala_brandt")
_PINHOLE = TOOLKIT_CAMERA_MODELS.index("pinhole")


@dataclass
class ColmapCamera:
    """One COLMAP camera: ``params`` in COLMAP's order for ``model``, in COLMAP's pixel convention."""

    id: int
    model: str
    width: int
    height: int
    params: np.ndarray


@dataclass
class ColmapImage:
    """One registered image: ``qvec`` (w, x, y, z) and ``tvec`` world-to-camera; ``xys [N, 2]`` observations in
    COLMAP pixels and ``point3d_ids [N]`` (-1 where unmatched)."""

    id: int
    qvec: np.ndarray
    tvec: np.ndarray
    camera_id: int
    name: str
    xys: np.ndarray
    point3d_ids: np.ndarray


@dataclass
class ColmapModel:
    """A sparse model; ``points3d`` (``ids [P]`` int64, ``xyz [P, 3]`` float64) is read on first use."""

    path: Path
    cameras: dict[int, ColmapCamera]
    images: dict[int, ColmapImage]
    _points3d: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def points3d(self) -> tuple[np.ndarray, np.ndarray]:
        if self._points3d is None:
            self._points3d = read_points3d(_model_file(self.path, "points3D"))
        return self._points3d


# --------------------------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------------------------


class _Bytes:
    """Little-endian reads from a whole binary file, with errors naming the file when it ends early."""

    def __init__(self, path: Path) -> None:
        self.path, self.data, self.offset = path, path.read_bytes(), 0

    def read(self, fmt: str, what: str) -> tuple:
        size = struct.calcsize("<" + fmt)
        if self.offset + size > len(self.data):
            raise InputError(
                f"{self.path}: truncated file: needs {size} more bytes for {what} at byte {self.offset}, "
                f"file has {len(self.data)} bytes"
            )
        values = struct.unpack_from("<" + fmt, self.data, self.offset)
        self.offset += size
        return values

    def array(self, dtype: str, count: int, what: str) -> np.ndarray:
        raw = self.read(f"{count * np.dtype(dtype).itemsize}s", what)[0]
        return np.frombuffer(raw, dtype=np.dtype(dtype).newbyteorder("<")).copy()

    def string(self, what: str) -> str:
        end = self.data.find(b"\0", self.offset)
        if end < 0:
            raise InputError(f"{self.path}: truncated file: unterminated {what} at byte {self.offset}")
        try:
            text = self.data[self.offset : end].decode("utf-8")
        except UnicodeDecodeError as err:
            raise InputError(f"{self.path}: {what} at byte {self.offset} is not UTF-8 text (byte "
                             f"0x{self.data[self.offset + err.start]:02x}); COLMAP writes names as UTF-8") from None
        self.offset = end + 1
        return text

    def finish(self) -> None:
        if self.offset != len(self.data):
            raise InputError(f"{self.path}: {len(self.data) - self.offset} unexpected trailing bytes")


def _text_lines(path: Path) -> list[tuple[int, str]]:
    """Numbered lines with comments removed; blank lines are kept (an image's observation line may be empty)."""
    lines = read_utf8(path, "COLMAP writes its text models as UTF-8").splitlines()
    return [(number, line.strip()) for number, line in enumerate(lines, 1) if not line.lstrip().startswith("#")]


def _parse_error(path: Path, number: int, expected: str, line: str) -> InputError:
    return InputError(f"{path}:{number}: expected {expected}, got {line!r}")


def _check_camera(where: str, camera_id: int, model: str, width: int, height: int, params: np.ndarray) -> None:
    """``where``: the file, and the line of a text file."""
    if model not in _MODEL_PARAMS:
        raise InputError(f"{where}: camera {camera_id} has unknown camera model {model!r}")
    if len(params) != _MODEL_PARAMS[model]:
        raise InputError(
            f"{where}: camera {camera_id} ({model}) needs {_MODEL_PARAMS[model]} parameters, got {len(params)}"
        )
    if width < 1 or height < 1:
        raise InputError(f"{where}: camera {camera_id} ({model}): WIDTH x HEIGHT is {width}x{height}, expected a "
                         "positive size in pixels")
    bad = np.flatnonzero(~np.isfinite(params))
    if len(bad):
        raise InputError(f"{where}: camera {camera_id} ({model}): PARAMS[{bad[0]}] is {params[bad[0]]}, expected "
                         "finite camera parameters")
    for i in FOCAL_PARAMS[model]:
        if params[i] <= 0:
            name = ("fx", "fy")[i] if len(FOCAL_PARAMS[model]) == 2 else "f"
            raise InputError(f"{where}: camera {camera_id} ({model}): focal length {name} (PARAMS[{i}]) is "
                             f"{params[i]}, expected a positive number of pixels")


def relative_name_problem(name: str) -> str | None:
    """Why ``name`` (a file name from a dataset's own files) could point outside the folder it is relative to:
    absolute, or with a ``..`` component (either slash counts as a separator); ``None`` when it cannot."""
    if not name:
        return "is empty"
    if name.startswith(("/", "\\")) or re.match(r"[A-Za-z]:[/\\]", name):
        return "is an absolute path"
    if ".." in re.split(r"[/\\]", name):
        return "has a '..' component"
    return None


def _check_image(where: str, image: ColmapImage) -> None:
    """``where``: the file, and the line of a text file."""
    label = f"image {image.id} ({image.name!r})"
    problem = relative_name_problem(image.name)
    if problem:
        raise InputError(f"{where}: {label}: NAME {problem}; expected a path relative to the scene's images "
                         "folder, inside it")
    q = image.qvec
    if not np.isfinite(q).all() or np.linalg.norm(q) < _MIN_QUATERNION_NORM:
        raise InputError(f"{where}: {label}: QW QX QY QZ is {q.tolist()}, expected a finite rotation quaternion "
                         f"(norm at least {_MIN_QUATERNION_NORM:g}; a zero quaternion is no rotation)")
    if not np.isfinite(image.tvec).all():
        raise InputError(f"{where}: {label}: TX TY TZ is {image.tvec.tolist()}, expected a finite translation")


def read_cameras(path: str | os.PathLike) -> dict[int, ColmapCamera]:
    """Read ``cameras.bin`` or ``cameras.txt`` (by suffix)."""
    path = Path(path)
    cameras = {}
    if path.suffix == ".bin":
        data = _Bytes(path)
        for _ in range(data.read("Q", "the camera count")[0]):
            camera_id, model_id, width, height = data.read("iiQQ", "a camera header")
            if model_id not in CAMERA_MODELS:
                raise InputError(f"{path}: camera {camera_id} has unknown camera model id {model_id}")
            model, count = CAMERA_MODELS[model_id]
            params = data.array("f8", count, f"camera {camera_id}'s parameters")
            _check_camera(str(path), camera_id, model, width, height, params)
            cameras[camera_id] = ColmapCamera(camera_id, model, int(width), int(height), params)
        data.finish()
        return cameras
    for number, line in _text_lines(path):
        if not line:
            continue
        fields = line.split()
        try:
            camera_id, model, width, height = int(fields[0]), fields[1], int(fields[2]), int(fields[3])
            params = np.array([float(v) for v in fields[4:]], dtype=np.float64)
        except (IndexError, ValueError):
            raise _parse_error(path, number, "CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]", line) from None
        _check_camera(f"{path}:{number}", camera_id, model, width, height, params)
        cameras[camera_id] = ColmapCamera(camera_id, model, width, height, params)
    return cameras


def read_images(path: str | os.PathLike, with_points: bool = True) -> dict[int, ColmapImage]:
    """Read ``images.bin`` or ``images.txt`` (by suffix). ``with_points=False`` skips the 2D observations (empty
    ``xys`` / ``point3d_ids``): much faster for models with many, such as ScanNet++'s."""
    path = Path(path)
    images = {}
    no_xys, no_ids = np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
    if path.suffix == ".bin":
        data = _Bytes(path)
        for _ in range(data.read("Q", "the image count")[0]):
            image_id, qw, qx, qy, qz, tx, ty, tz, camera_id = data.read("idddddddi", "an image header")
            name = data.string(f"image {image_id}'s name")
            count = data.read("Q", f"image {image_id}'s observation count")[0]
            raw = data.read(f"{count * 24}s", f"image {image_id}'s {count} observations")[0]
            xys, ids = no_xys, no_ids
            if with_points:
                obs = np.frombuffer(raw, dtype=np.dtype([("xy", "<f8", 2), ("id", "<i8")]))
                xys, ids = obs["xy"].copy(), obs["id"].copy()
            images[image_id] = ColmapImage(image_id, np.array([qw, qx, qy, qz]), np.array([tx, ty, tz]), camera_id,
                                           name, xys, ids)
            _check_image(str(path), images[image_id])
        data.finish()
        return images
    lines = _text_lines(path)
    # Skip blank lines between records but not the (possibly empty) observation line that follows a header.
    i = 0
    while i < len(lines):
        number, line = lines[i]
        if not line:
            i += 1
            continue
        fields = line.split(maxsplit=9)
        try:
            image_id, camera_id, name = int(fields[0]), int(fields[8]), fields[9]
            pose = np.array([float(v) for v in fields[1:8]], dtype=np.float64)
        except (IndexError, ValueError):
            raise _parse_error(path, number, "IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME", line) from None
        obs_number, obs_line = lines[i + 1] if i + 1 < len(lines) else (number + 1, "")
        if not with_points:
            images[image_id] = ColmapImage(image_id, pose[:4], pose[4:], camera_id, name.strip(), no_xys, no_ids)
            _check_image(f"{path}:{number}", images[image_id])
            i += 2
            continue
        try:
            values = obs_line.split()
            xys = np.array([float(v) for v in values[0::3] + values[1::3]], dtype=np.float64)
            xys = xys.reshape(2, -1).T if len(values) else np.zeros((0, 2))
            ids = np.array([int(v) for v in values[2::3]], dtype=np.int64)
            if len(values) % 3:
                raise ValueError
        except ValueError:
            raise _parse_error(path, obs_number, "POINTS2D[] as (X, Y, POINT3D_ID)", obs_line) from None
        images[image_id] = ColmapImage(image_id, pose[:4], pose[4:], camera_id, name.strip(), xys, ids)
        _check_image(f"{path}:{number}", images[image_id])
        i += 2
    return images


def read_points3d(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read ``points3D.bin`` or ``points3D.txt`` (by suffix) as ``(ids [P] int64, xyz [P, 3] float64)``; colours,
    errors and tracks are skipped."""
    path = Path(path)
    ids, xyz = [], []
    if path.suffix == ".bin":
        data = _Bytes(path)
        for _ in range(data.read("Q", "the point count")[0]):
            point_id, x, y, z, _r, _g, _b, _error, track = data.read("QdddBBBdQ", "a 3D point")
            data.read(f"{track * 8}s", f"point {point_id}'s track of {track} observations")
            _check_point(str(path), point_id, (x, y, z))
            ids.append(point_id)
            xyz.append((x, y, z))
        data.finish()
    else:
        for number, line in _text_lines(path):
            if not line:
                continue
            fields = line.split()
            try:
                ids.append(int(fields[0]))
                xyz.append(tuple(float(v) for v in fields[1:4]))
                if len(fields) < 8 or (len(fields) - 8) % 2:
                    raise ValueError
            except (IndexError, ValueError):
                raise _parse_error(path, number, "POINT3D_ID X Y Z R G B ERROR TRACK[]", line) from None
            _check_point(f"{path}:{number}", ids[-1], xyz[-1])
    return np.array(ids, dtype=np.int64), np.array(xyz, dtype=np.float64).reshape(-1, 3)


def _check_point(where: str, point_id: int, xyz: tuple) -> None:
    if not all(map(math.isfinite, xyz)):
        raise InputError(f"{where}: point {point_id}: X Y Z is {list(xyz)}, expected a finite position")


def read_depth_map(path: str | os.PathLike) -> np.ndarray:
    """Read a COLMAP MVS ``.bin`` depth map as ``[H, W]`` float32 (channel 0 of a multi-channel map)."""
    path = Path(path)
    data = path.read_bytes()
    parts = data.split(b"&", 3)
    try:
        width, height, channels = (int(v) for v in parts[:3])
        body = parts[3]
    except (IndexError, ValueError):
        raise InputError(f"{path}: expected a COLMAP array header 'width&height&channels&'") from None
    expected = width * height * channels * 4
    if len(body) != expected or min(width, height, channels) <= 0:
        raise InputError(
            f"{path}: expected {expected} bytes of float32 data for {width}x{height}x{channels}, got {len(body)}"
        )
    # Column-major (width, height, channels) is row-major (channels, height, width).
    return np.frombuffer(body, dtype="<f4").reshape(channels, height, width)[0].copy()


def find_sparse_dir(root: str | os.PathLike) -> Path:
    """The sparse model folder of a scene: ``root/sparse`` if it holds a model, else ``root/sparse/0``."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"COLMAP scene folder does not exist: {root}")
    for candidate in (root / "sparse", root / "sparse" / "0"):
        if any((candidate / f"cameras{ext}").is_file() for ext in (".bin", ".txt")):
            return candidate
    raise FileNotFoundError(
        f"{root}: no COLMAP sparse model: expected cameras.bin or cameras.txt in {root / 'sparse'} "
        f"or {root / 'sparse' / '0'}"
    )


def scene_folders(root: str | os.PathLike, scenes: Sequence[str] | None = None) -> list[Path]:
    """The COLMAP scenes of ``root``: the ``scenes`` named (folders of ``root``); else ``root`` itself when it holds
    ``sparse/``, or its subfolders that do, sorted by name."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"COLMAP root folder does not exist: {root}")
    if scenes is not None:
        folders = [root / str(scene) for scene in ([scenes] if isinstance(scenes, str) else scenes)]
        for folder in folders:
            if not folder.is_dir():
                raise FileNotFoundError(f"COLMAP scene folder does not exist: {folder} (scenes are folders of {root})")
        return folders
    if (root / "sparse").is_dir():
        return [root]
    folders = sorted(p for p in root.iterdir() if (p / "sparse").is_dir())
    if not folders:
        raise FileNotFoundError(f"{root}: neither a COLMAP scene (images/ and sparse/) nor a folder of them")
    return folders


def _model_file(sparse_dir: Path, stem: str) -> Path:
    for ext in (".bin", ".txt"):
        if (sparse_dir / f"{stem}{ext}").is_file():
            return sparse_dir / f"{stem}{ext}"
    raise FileNotFoundError(f"{sparse_dir}: missing {stem}.bin or {stem}.txt")


def read_model(sparse_dir: str | os.PathLike, with_points: bool = True) -> ColmapModel:
    """Read the cameras and images of a sparse model (points are read when first needed); ``with_points=False``
    skips the images' 2D observations (:func:`read_images`)."""
    sparse_dir = Path(sparse_dir)
    cameras = read_cameras(_model_file(sparse_dir, "cameras"))
    images_file = _model_file(sparse_dir, "images")
    images = read_images(images_file, with_points=with_points)
    for image in images.values():
        if image.camera_id not in cameras:
            raise InputError(f"{images_file}: image {image.name!r} uses camera {image.camera_id}, not in the model")
    return ColmapModel(sparse_dir, cameras, images)


# --------------------------------------------------------------------------------------------------------------
# Conversion to vggt-ft cameras
# --------------------------------------------------------------------------------------------------------------


def camera_intrinsics(camera: ColmapCamera, source: str | os.PathLike = "cameras") -> tuple[np.ndarray, np.ndarray]:
    """``(K [3, 3], distortion [4])``: pinhole matrix in vggt-ft pixels (principal point shifted by -0.5) and
    OpenCV's ``k1 k2 p1 p2`` (all zero for pinhole models). ``source`` names the file in errors."""
    p, model = camera.params, camera.model
    if model == "SIMPLE_PINHOLE":
        (fx, cx, cy), fy, dist = p, p[0], (0, 0, 0, 0)
    elif model == "PINHOLE":
        (fx, fy, cx, cy), dist = p, (0, 0, 0, 0)
    elif model == "SIMPLE_RADIAL":
        (fx, cx, cy, k1), fy = p, p[0]
        dist = (k1, 0, 0, 0)
    elif model == "RADIAL":
        (fx, cx, cy, k1, k2), fy = p, p[0]
        dist = (k1, k2, 0, 0)
    elif model == "OPENCV":
        fx, fy, cx, cy, *dist = p
    else:
        hint = " without fisheye='native', which reads it as Kannala-Brandt" if model in FISHEYE_MODELS else ""
        raise InputError(
            f"{source}: camera {camera.id} uses camera model {model}, which is not supported{hint} "
            f"(supported: {', '.join(SUPPORTED_MODELS)}; with fisheye='native' also {', '.join(FISHEYE_MODELS)})"
        )
    K = np.array([[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]], dtype=np.float64)
    return K, np.asarray(dist, dtype=np.float64)


def fisheye_camera(camera: ColmapCamera, source: str | os.PathLike = "cameras") -> tuple[np.ndarray, np.ndarray]:
    """``(K [3, 3], distortion [4])`` of a fisheye camera (:data:`FISHEYE_MODELS`) as Kannala-Brandt: ``K`` in
    vggt-ft pixels (principal point shifted by -0.5), ``k1..k4``. ``source`` names the file in errors."""
    p, model = camera.params, camera.model
    if model == "OPENCV_FISHEYE":
        fx, fy, cx, cy, *k = p
    elif model in ("SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE", "SIMPLE_FISHEYE"):
        (fx, cx, cy), fy = p[:3], p[0]
        k = (*p[3:], 0, 0, 0, 0)[:4]
    elif model == "FISHEYE":
        (fx, fy, cx, cy), k = p, (0, 0, 0, 0)
    else:
        raise InputError(f"{source}: camera {camera.id} uses camera model {model}, which is not a Kannala-Brandt "
                         f"fisheye model (expected one of {', '.join(FISHEYE_MODELS)})")
    K = np.array([[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]], dtype=np.float64)
    return K, np.asarray(k, dtype=np.float64)


def image_extrinsics(image: ColmapImage) -> np.ndarray:
    """OpenCV camera-from-world ``[3, 4]`` float64 of a COLMAP image."""
    qw, qx, qy, qz = image.qvec
    rotation = quat_to_mat(torch.tensor([qx, qy, qz, qw], dtype=torch.float64)).numpy()
    return np.concatenate([rotation, image.tvec[:, None]], axis=1)


def _undistort(image: np.ndarray, depth: np.ndarray | None, K: np.ndarray, dist: np.ndarray):
    """Undistort onto the pinhole camera ``K``: image bilinearly, depth nearest so depths never blend."""
    h, w = image.shape[:2]
    map_x, map_y = cv2.initUndistortRectifyMap(K, dist, None, K, (w, h), cv2.CV_32FC1)
    image = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    if depth is not None:
        depth = cv2.remap(depth, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return image, depth


# --------------------------------------------------------------------------------------------------------------
# Dataset
# --------------------------------------------------------------------------------------------------------------


class ColmapScenes(Dataset):
    """COLMAP scene folders as a dataset of multi-frame scenes, each item a dict like ``render_scene``'s.

    Args:
        roots: scene folders (see the module docstring for the layout); or
        root: one scene folder, or a folder of them (each subfolder holding ``sparse/`` is a scene); from a recipe,
            ``--data.root`` (``--data.val_root`` for the val / test scenes when they are elsewhere).
        scenes: with ``root``, the scene folders of it to use (e.g. some to train on, others to validate on);
            ``None``: every one.
        num_frames: frames per item when the item is a plain index.
        out_hw: fixed output ``(H, W)``; by default :func:`reference_target_hw` of the first sampled frame's size
            with ``long_side``.
        long_side: long output side when ``out_hw`` is not given (a multiple of 14).
        seed: base seed of the frame sampling; an item's frames depend on ``(seed, epoch, index, num_frames)``.
        centre_principal_point: process like the reference trainer (principal point moved to the centre);
            otherwise scale-and-centre-crop.
        use_mvs_depth: read ``stereo/depth_maps/<name>.geometric.bin`` when present; else (or when absent) depth
            is sparse: each image's observed 3D points projected into the final frame, at their rounded pixels.
        fisheye: ``"refuse"`` (fisheye models are an error, as are all models not listed in the module docstring)
            or ``"native"``: the fisheye models of :data:`FISHEYE_MODELS` are read as Kannala-Brandt frames without
            undistortion, and every item gains the keys of wide-angle tasks (below); pinhole-like models are read
            as with ``"refuse"`` (undistorted onto a pinhole when they have distortion) and are pinhole frames.
            COLMAP's MVS runs on undistorted images, so a depth map beside a fisheye image is taken as z-depth on
            that image's own pixel grid (a rendered one, say); it becomes range along each pixel's ray where the
            ray is below 90 degrees.

    Items: ``index`` or ``(index, num_frames)`` (the framework's batch sampler). Returned tensors (``S`` frames):
    ``images [S, 3, H, W]``, ``depth [S, H, W]``, ``world_points`` / ``cam_points [S, H, W, 3]``,
    ``valid [S, H, W]`` bool, ``extrinsics [S, 3, 4]`` (the model's world frame), ``intrinsics [S, 3, 3]``; with
    ``fisheye="native"`` also ``ray_depth [S, H, W]`` (range along the ray), ``distortion [S, 4]`` (Kannala-Brandt
    k1..k4, zeros for pinhole frames) and ``camera_model [S]`` int64 (index into ``vggt_ft.cameras.CAMERA_MODELS``),
    as :func:`~vggt_ft.data.transforms.camera_views_to_scene` returns them.
    """

    takes_frame_count = True  # items may be (index, num_frames): see SceneDataModule
    data_roots = {"root": "root"}  # filled by vggt-ft (vggt_ft.data.roots) unless roots lists the scenes
    own_folders = ("roots",)

    def __init__(
        self,
        roots: Sequence[str | os.PathLike] | None = None,
        num_frames: int = 8,
        out_hw: Sequence[int] | None = None,
        long_side: int = 518,
        seed: int = 0,
        centre_principal_point: bool = True,
        use_mvs_depth: bool = True,
        fisheye: Literal["refuse", "native"] = "refuse",
        root: str | os.PathLike | None = None,
        scenes: Sequence[str] | None = None,
    ) -> None:
        if roots is not None and root is not None:
            raise InputError("ColmapScenes: give roots (the scene folders) or root (a scene folder, or a folder of "
                             f"them), not both (root is {root})")
        if roots is None:
            roots = scene_folders(require_root(root, "ColmapScenes", "root"), scenes)
        elif scenes is not None:
            raise InputError("ColmapScenes scenes picks folders of root; with roots, list the scene folders in roots")
        if isinstance(roots, (str, os.PathLike)):
            roots = [roots]
        if not roots:
            raise InputError("ColmapScenes needs at least one scene folder")
        if fisheye not in ("refuse", "native"):
            raise InputError(f"ColmapScenes fisheye must be 'refuse' or 'native', got {fisheye!r}")
        self.roots = [Path(root) for root in roots]
        self.num_frames, self.out_hw, self.long_side = int(num_frames), out_hw, int(long_side)
        self.seed, self.epoch = int(seed), 0
        self.centre_principal_point, self.use_mvs_depth = centre_principal_point, use_mvs_depth
        self.native = fisheye == "native"
        self.models, self.frames = [], []
        for root in self.roots:
            model = read_model(find_sparse_dir(root))
            if not model.images:
                raise InputError(f"{model.path}: the model has no registered images")
            cameras_file = _model_file(model.path, "cameras")
            for camera_id in {image.camera_id for image in model.images.values()}:
                self._camera(model.cameras[camera_id], cameras_file)  # reject unsupported models up front
            self.models.append(model)
            self.frames.append(sorted(model.images, key=lambda i: model.images[i].name))

    def __len__(self) -> int:
        return len(self.roots)

    def set_epoch(self, epoch: int) -> None:
        """Draw different frames for the same item in a new epoch."""
        self.epoch = int(epoch)

    def _camera(self, camera: ColmapCamera, source: Path) -> tuple[int, np.ndarray, np.ndarray]:
        """``(camera_model, K, distortion)``: Kannala-Brandt k1..k4 for native fisheye frames, else OpenCV's
        ``k1 k2 p1 p2`` to undistort with (zeros for pinhole models)."""
        if self.native and camera.model in FISHEYE_MODELS:
            return (_KANNALA_BRANDT, *fisheye_camera(camera, source))
        return (_PINHOLE, *camera_intrinsics(camera, source))

    def load_view(self, scene: int, image_id: int) -> dict:
        """One frame at its own resolution: ``image [3, H, W]``, ``intrinsics``, ``extrinsics`` and either
        ``depth [H, W]`` (MVS) or ``sparse_points [N, 3]`` (camera frame); with ``fisheye="native"`` also
        ``camera_model`` and ``distortion [4]`` (Kannala-Brandt, zeros for pinhole frames)."""
        root, model = self.roots[scene], self.models[scene]
        info = model.images[image_id]
        camera = model.cameras[info.camera_id]
        camera_model, K, dist = self._camera(camera, _model_file(model.path, "cameras"))
        image = read_rgb(root / "images" / info.name)
        if image.shape[:2] != (camera.height, camera.width):
            raise InputError(
                f"{root / 'images' / info.name}: image is {image.shape[1]}x{image.shape[0]}, but camera "
                f"{camera.id} in {model.path} is {camera.width}x{camera.height}"
            )
        depth_path = root / "stereo" / "depth_maps" / f"{info.name}.geometric.bin"
        depth = None
        if self.use_mvs_depth and depth_path.is_file():
            depth = read_depth_map(depth_path)
            if depth.shape != image.shape[:2]:
                # COLMAP may compute depth at a reduced size (max_image_size): same camera, scaled.
                depth = resize_nearest(torch.from_numpy(depth), image.shape[:2]).numpy()
        if camera_model == _PINHOLE and dist.any():
            image, depth = _undistort(image, depth, K, dist)
            dist = np.zeros(4)
        extrinsics = image_extrinsics(info)
        view = {
            "image": torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1),
            "intrinsics": torch.from_numpy(K),
            "extrinsics": torch.from_numpy(extrinsics),
        }
        if self.native:
            view["camera_model"], view["distortion"] = camera_model, torch.from_numpy(dist)
        if depth is not None:
            view["depth"] = torch.from_numpy(depth)
        else:
            ids, xyz = model.points3d
            order = np.argsort(ids)
            observed = np.unique(info.point3d_ids[info.point3d_ids >= 0])
            rows = np.searchsorted(ids[order], observed)
            rows = rows[(rows < len(ids)) & (ids[order][np.minimum(rows, len(ids) - 1)] == observed)]
            world = xyz[order][rows]
            view["sparse_points"] = torch.from_numpy(world @ extrinsics[:, :3].T + extrinsics[:, 3])
        return view

    def __getitem__(self, item) -> dict[str, torch.Tensor]:
        index, num_frames = scene_item(item, self.num_frames)
        if not 0 <= index < len(self):
            raise IndexError(f"scene index {index} out of range for {len(self)} COLMAP scenes")
        rng = np.random.default_rng([self.seed, self.epoch, index, num_frames])
        frames = self.frames[index]
        views = [self.load_view(index, frames[i]) for i in sample_frames(len(frames), num_frames, rng)]
        out_hw = self.out_hw
        if out_hw is None:
            out_hw = reference_target_hw(*views[0]["image"].shape[1:], long_side=self.long_side)
        if self.native:
            return camera_views_to_scene(views, out_hw, self.centre_principal_point)
        return views_to_scene(views, out_hw, self.centre_principal_point)
