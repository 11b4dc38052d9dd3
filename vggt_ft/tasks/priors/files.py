"""A user's prior files for ``vggt-ft infer --intrinsics / --poses / --depth``, read per image of a scene.

Each reader takes the scene's image files and returns ``{index: value}`` for the images the file covers (an image
it does not cover gets no prior of that kind: priors are optional per frame). An entry is matched to an image by
its file name (``0001.jpg``) or stem (``0001``); list forms go in the images' order and must have one entry per
image. Values are in the *photo's* pixels, OpenCV's convention (pixel centres at integer coordinates, as
``cv2.calibrateCamera`` gives them); :mod:`vggt_ft.tasks.priors.inference` maps them to the model's input.

Formats:

- intrinsics: a COLMAP sparse model folder (``cameras`` + ``images``, ``.bin`` or ``.txt``; pinhole models without
  distortion, and ``OPENCV_FISHEYE`` as Kannala-Brandt); a JSON file: one ``3x3`` matrix for every image, a list of
  them, or an object from image name to a ``3x3`` matrix or to ``{"K": 3x3, "model": "pinhole" |
  "kannala_brandt" | "equirectangular", "distortion": [k1, k2, k3, k4]}``; a text file of 3 rows (every image) or
  3 rows per image.
- poses: a COLMAP sparse model folder; a TUM trajectory (``.txt``: ``name tx ty tz qx qy qz qw`` per line,
  world-from-camera, ``#`` comments; the first field is the image's stem, as TUM's timestamps name its frames);
  a JSON object from image name to a ``3x4`` or ``4x4`` OpenCV camera-from-world matrix, or a list of them.
- depth: a folder with one file per image, by stem: ``.npy`` (float z-depth, times ``depth_scale``, default 1)
  or a 16-bit ``.png`` (times ``depth_scale``, which must be given: 0.001 for millimetres, 0.0002 for TUM's
  5000 per metre). 0 and non-finite values are missing pixels. Any resolution of the photo's aspect ratio.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vggt_ft.cameras.models import CAMERA_MODELS, camera_model_id
from vggt_ft.errors import InputError


@dataclass(frozen=True)
class Lens:
    """One image's known camera: ``model`` an index into :data:`~vggt_ft.cameras.models.CAMERA_MODELS`, ``K
    [3, 3]`` float64 in the photo's pixels (OpenCV convention), ``distortion [4]`` (Kannala-Brandt's k1..k4; zeros
    otherwise)."""

    model: int
    K: np.ndarray
    distortion: np.ndarray


def _index(files: list[Path]) -> dict[str, int]:
    """Image name and stem -> position in the scene (a name two images share is left out)."""
    index: dict[str, int] = {}
    seen: dict[str, int] = {}
    for i, f in enumerate(files):
        for key in {f.name, f.stem}:
            seen[key] = seen.get(key, 0) + 1
            index[key] = i
    return {k: v for k, v in index.items() if seen[k] == 1}


def _match(source: Path, keys: list[str], files: list[Path]) -> list[int]:
    """Each key's image position; an error naming the keys that match no image."""
    index = _index(files)
    unknown = [k for k in keys if Path(k).name not in index and k not in index]
    if unknown:
        raise InputError(f"{source}: {len(unknown)} entries name no image of this scene (first: {unknown[:3]}); "
                         f"its images are {[f.name for f in files[:5]]}{' ...' if len(files) > 5 else ''}")
    positions = [index.get(k, index.get(Path(k).name)) for k in keys]
    if len(set(positions)) != len(positions):
        raise InputError(f"{source}: two entries name the same image")
    return positions


def _matrix(source: Path, value, shapes: tuple[tuple[int, int], ...], what: str) -> np.ndarray:
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{source}: {what} is not a matrix of numbers") from None
    if m.shape not in shapes:
        raise InputError(f"{source}: {what} has shape {list(m.shape)}, expected "
                         f"{' or '.join(str(list(s)) for s in shapes)}")
    if not np.isfinite(m).all():
        raise InputError(f"{source}: {what} has non-finite values")
    return m


def _pinhole(source: Path, K: np.ndarray, what: str) -> np.ndarray:
    if K[0, 0] <= 0 or K[1, 1] <= 0 or K[0, 1] != 0 or K[1, 0] != 0 or not np.allclose(K[2], [0, 0, 1]):
        raise InputError(f"{source}: {what} is not an intrinsics matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with "
                         f"fx, fy > 0: {K.tolist()}")
    return K


def _colmap_images(path: Path, files: list[Path]):
    """The COLMAP model in ``path`` (the model folder, or a scene folder holding ``sparse/``) and its images that
    are images of this scene, with their positions."""
    from vggt_ft.data.colmap import find_sparse_dir, read_model

    has_model = any((path / f"cameras{ext}").is_file() for ext in (".bin", ".txt"))
    model = read_model(path if has_model else find_sparse_dir(path), with_points=False)
    index = _index(files)
    covered = [im for im in model.images.values() if Path(im.name).name in index]
    if not covered:
        raise InputError(f"{model.path}: none of its {len(model.images)} images is an image of this scene "
                         f"({[f.name for f in files[:5]]})")
    return model, [(index[Path(im.name).name], im) for im in covered]


def read_intrinsics(path: str | Path, files: list[Path]) -> dict[int, Lens]:
    """Known cameras of ``files`` from ``path`` (the formats in the module docstring), by image position."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"--intrinsics {path}: no such file or folder")
    if path.is_dir():
        from vggt_ft.data.colmap import FISHEYE_MODELS, camera_intrinsics, fisheye_camera

        model, images = _colmap_images(path, files)
        folder = model.path
        out = {}
        for i, im in images:
            camera = model.cameras[im.camera_id]
            if camera.model == "OPENCV_FISHEYE":
                K, k = fisheye_camera(camera, folder)
                out[i] = Lens(camera_model_id("kannala_brandt"), K, k)
                continue
            if camera.model in FISHEYE_MODELS:
                raise InputError(f"{folder}: camera {camera.id} is {camera.model}; of COLMAP's fisheye models only "
                                 "OPENCV_FISHEYE is read as a prior (Kannala-Brandt)")
            K, distortion = camera_intrinsics(camera, folder)
            if np.any(distortion != 0):
                raise InputError(f"{folder}: camera {camera.id} ({camera.model}) has radial / tangential distortion "
                                 f"{distortion.tolist()}, which the pinhole prior cannot carry: undistort the images "
                                 "first (colmap image_undistorter) and give that model")
            out[i] = Lens(camera_model_id("pinhole"), K, np.zeros(4))
        return out
    if path.suffix.lower() == ".json":
        data = _read_json(path)
        one = (isinstance(data, dict) and "K" in data and set(data) <= {"K", "model", "distortion"}) or (
            isinstance(data, list) and len(data) == 3
            and all(isinstance(r, list) and all(isinstance(x, (int, float)) for x in r) for r in data))
        if one:  # one camera for every image
            return dict.fromkeys(range(len(files)), _lens(path, data, "the camera"))
        if isinstance(data, dict):
            positions = _match(path, list(data), files)
            return {i: _lens(path, v, f"entry {k!r}") for i, (k, v) in zip(positions, data.items())}
        if not isinstance(data, list):
            raise InputError(f"{path}: expected a 3x3 matrix, a list of them or an object by image name")
        return _in_order(path, [_lens(path, v, f"entry {n}") for n, v in enumerate(data)], files)
    table = _read_table(path, 3)
    if table.shape[0] == 3:
        return dict.fromkeys(range(len(files)), Lens(0, _pinhole(path, table, "the matrix"), np.zeros(4)))
    if table.shape[0] % 3:
        raise InputError(f"{path}: {table.shape[0]} rows; expected 3 (one matrix for every image) or 3 per image")
    return _in_order(path, [Lens(0, _pinhole(path, table[3 * n:3 * n + 3], f"matrix {n}"), np.zeros(4))
                            for n in range(table.shape[0] // 3)], files)


def _lens(source: Path, value, what: str) -> Lens:
    if not isinstance(value, dict):
        return Lens(0, _pinhole(source, _matrix(source, value, ((3, 3),), what), what), np.zeros(4))
    unknown = set(value) - {"K", "model", "distortion"}
    if unknown or "K" not in value:
        raise InputError(f"{source}: {what} must have K (and optionally model, distortion), got keys {sorted(value)}")
    name = value.get("model", "pinhole")
    if name not in CAMERA_MODELS:
        raise InputError(f"{source}: {what}: model {name!r} is not one of {CAMERA_MODELS}")
    distortion = np.zeros(4)
    if "distortion" in value:
        distortion = _matrix(source, [value["distortion"]], ((1, 4),), f"{what}'s distortion")[0]
        if name != "kannala_brandt" and np.any(distortion != 0):
            raise InputError(f"{source}: {what}: distortion is Kannala-Brandt's k1..k4; a {name} camera has none")
    K = _matrix(source, value["K"], ((3, 3),), f"{what}'s K")
    return Lens(camera_model_id(name), K if name == "equirectangular" else _pinhole(source, K, what), distortion)


def _in_order(source: Path, values: list, files: list[Path]) -> dict:
    if len(values) != len(files):
        raise InputError(f"{source}: {len(values)} entries for {len(files)} images: a list goes in the images' "
                         "order, one entry each (name the images in a JSON object to give some of them)")
    return dict(enumerate(values))


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise InputError(f"{path}: not a readable JSON file ({err})") from None


def _read_table(path: Path, columns: int) -> np.ndarray:
    try:
        table = np.loadtxt(path, dtype=np.float64, ndmin=2, comments="#")
    except (OSError, ValueError) as err:
        raise InputError(f"{path}: not a text table of numbers ({err})") from None
    if table.shape[1] != columns or not np.isfinite(table).all():
        raise InputError(f"{path}: expected rows of {columns} finite numbers, got shape {list(table.shape)}")
    return table


def read_poses(path: str | Path, files: list[Path]) -> dict[int, np.ndarray]:
    """Known OpenCV camera-from-world ``[3, 4]`` float64 poses of ``files`` from ``path``, by image position."""
    from vggt_ft.data.colmap import image_extrinsics
    from vggt_ft.data.tum_dynamic import invert_pose, tum_pose_matrix

    path = Path(path)
    if not path.exists():
        raise InputError(f"--poses {path}: no such file or folder")
    if path.is_dir():
        _, images = _colmap_images(path, files)
        return {i: image_extrinsics(im) for i, im in images}
    if path.suffix.lower() == ".json":
        data = _read_json(path)
        if not isinstance(data, (dict, list)):
            raise InputError(f"{path}: expected an object from image name to a pose, or a list of poses")
        items = list(data.items()) if isinstance(data, dict) else list(enumerate(data))
        poses = [_pose(path, v, f"entry {k!r}") for k, v in items]
        if isinstance(data, dict):
            return dict(zip(_match(path, list(data), files), poses))
        return _in_order(path, poses, files)
    names, rows, numbers = [], [], []
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"{path}: not a readable text file ({err})") from None
    for number, line in enumerate(lines, 1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        try:
            values = [float(v) for v in fields[1:]]
        except ValueError:
            values = []
        if len(values) != 7 or not all(math.isfinite(v) for v in values):
            raise InputError(f"{path}:{number}: expected a TUM pose 'name tx ty tz qx qy qz qw', got {line.strip()!r}")
        names.append(fields[0])
        rows.append(values)
        numbers.append(number)
    if not rows:
        raise InputError(f"{path}: no poses in it")
    out = {}
    for i, (number, values) in zip(_match(path, names, files), zip(numbers, rows)):
        q = np.asarray(values[3:])
        if np.linalg.norm(q) < 1e-6:
            raise InputError(f"{path}:{number}: the quaternion is zero")
        # Any non-zero quaternion is taken, normalised (tum_pose_matrix itself wants one of unit norm).
        world_from_camera = tum_pose_matrix([*values[:3], *(q / np.linalg.norm(q))], f"{path}:{number}")
        out[i] = invert_pose(world_from_camera)
    return out


def _pose(source: Path, value, what: str) -> np.ndarray:
    m = _matrix(source, value, ((3, 4), (4, 4)), what)
    if m.shape == (4, 4) and not np.allclose(m[3], [0, 0, 0, 1]):
        raise InputError(f"{source}: {what}'s last row is {m[3].tolist()}, expected [0, 0, 0, 1]")
    R = m[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise InputError(f"{source}: {what}'s rotation is not a rotation matrix (R R^T = I, det 1)")
    return m[:3]


DEPTH_SUFFIXES = (".npy", ".png")


def read_depth(folder: str | Path, files: list[Path], depth_scale: float | None = None) -> dict[int, np.ndarray]:
    """Known z-depth ``[h, w]`` float32 (metres when ``depth_scale`` makes them so; 0 where missing) of ``files``
    from ``folder``'s files named by their stems, by image position."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"--depth {folder}: not a folder (expected one depth file per image, named by its stem)")
    if depth_scale is not None and not (math.isfinite(depth_scale) and depth_scale > 0):
        raise InputError(f"--depth-scale must be a positive number, got {depth_scale}")
    out = {}
    for i, image in enumerate(files):
        found = [folder / f"{image.stem}{s}" for s in DEPTH_SUFFIXES if (folder / f"{image.stem}{s}").is_file()]
        if not found:
            continue
        if len(found) > 1:
            raise InputError(f"{folder}: both {found[0].name} and {found[1].name} are depth for {image.name}")
        out[i] = _depth_file(found[0], depth_scale)
    if not out:
        raise InputError(f"--depth {folder}: no depth file for any image (expected <stem>.npy or <stem>.png, e.g. "
                         f"{files[0].stem}.npy)")
    return out


def _depth_file(path: Path, depth_scale: float | None) -> np.ndarray:
    if path.suffix == ".npy":
        try:
            depth = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as err:
            raise InputError(f"{path}: not a readable .npy file ({err})") from None
        if depth.ndim == 3 and depth.shape[-1] == 1:
            depth = depth[..., 0]
        if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
            raise InputError(f"{path}: expected a float [H, W] depth map, got {depth.dtype} {list(depth.shape)}")
        scale = 1.0 if depth_scale is None else depth_scale
    else:
        import cv2

        depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if depth is None or depth.ndim != 2 or depth.dtype != np.uint16:
            raise InputError(f"{path}: expected a single-channel 16-bit PNG depth map")
        if depth_scale is None:
            raise InputError(f"{path}: a 16-bit PNG's depth unit is not in the file: give --depth-scale (metres per "
                             "unit: 0.001 for millimetres, 0.0002 for TUM's 5000 per metre)")
        scale = depth_scale
    depth = depth.astype(np.float64) * scale
    depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    return depth.astype(np.float32)
