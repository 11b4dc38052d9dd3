"""What a person opens after a prediction: coloured point clouds, camera frusta, colour-mapped depth and
confidence maps, shared by ``vggt-ft infer`` and the geometry, fisheye and dynamic prediction writers.

Every file goes through :func:`vggt_ft.io.atomic_write`. Coordinates are those of the predictions: frame 0's
camera, OpenCV axes (x right, y down, z forward), in the model's units (VGGT: unit mean point distance), except
in the GLB, whose axes are glTF's (y up, the camera looks along -z): ``(x, -y, -z)``, a rotation (not a mirror)
so glTF viewers show the scene upright.

Which viewers open what (by the formats they read: the tests read every file back with plyfile and trimesh, not
with these programs):

- ``<name>.ply``: binary little-endian coloured point cloud: MeshLab, CloudCompare, Open3D, Blender, and the
  browser viewer ``vggt-ft view``.
- ``<name>_cameras.ply``: one small pyramid (frustum) mesh per camera, coloured from blue (frame 0) to red
  (the last frame): MeshLab, CloudCompare, Blender; open it together with the point cloud.
- ``<name>.glb``: points and frusta in one glTF binary file: any glTF viewer (Blender, Windows 3D Viewer, the
  online glTF viewers, three.js).
- ``<name>/depth_<s:04d>.png``, ``<name>/depth_conf_<s:04d>.png``: depth (turbo, near blue, far red, one
  range for the whole scene: its 2nd-98th percentile) and confidence (same colour map, 2nd-98th percentile of
  the scene's confidence), invalid pixels black; any image viewer.
"""

from __future__ import annotations

import hashlib
import os
import re
import string
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from vggt_ft.io import atomic_write, save_npz_atomic, save_ply_atomic, write_png

__all__ = ["MAX_NAME_LENGTH", "OutputNames", "SCENE_STEMS", "SceneOutputs", "ScenePredictionWriter", "safe_name",
           "scene_names", "as_numpy", "images_to_uint8", "drop_channel", "check_percentile", "check_max_points",
           "confident_mask", "subsample", "depth_points", "camera_centres", "scene_range", "colorize_scene",
           "write_maps", "frustum_size", "frustum_colors", "frustum_mesh", "save_cameras_ply_atomic", "save_glb_atomic"]

# Frusta are this fraction of the scene's size (the median distance of its points to the cameras' mean centre):
# visible beside the points without hiding them.
FRUSTUM_FRACTION = 0.1
MAP_PERCENTILES = (2.0, 98.0)
# OpenCV camera axes -> glTF's (y up, looking along -z): a half turn about x.
OPENCV_TO_GLTF = np.diag([1.0, -1.0, -1.0])
# Kept as they are in file names; every other character is escaped (safe_name).
_NAME_KEPT = frozenset(string.ascii_letters + string.digits + "_-")
# Longer escaped names are cut (safe_name): the longest file beside the name ("_cameras.ply") and atomic_write's
# temporary (the file name plus host (<= 64), pid and a tag, about 130 characters more) stay under 255 bytes.
MAX_NAME_LENGTH = 100
# What the scene writers (and `vggt-ft infer`) append to a scene's file name before a suffix: <name>.npz,
# <name>_cameras.ply (OutputNames).
SCENE_STEMS = ("", "_cameras")


# ---------------------------------------------------------------------------------------------------------
# Names
def safe_name(name) -> str:
    """A scene name as a file and folder name, one to one: letters, digits, ``_`` and ``-`` stay, every other
    character (``.``, ``/``, ``%``, spaces, non-ASCII) becomes ``%XX`` per UTF-8 byte (``day1/cam0`` ->
    ``day1%2Fcam0``, ``take.1`` -> ``take%2E1``; ``urllib.parse.unquote`` reads it back). So the result has no
    separator and no dot (never ``.``, ``..`` or hidden, and a writer's suffix is all that follows it), and two
    different names never give the same file name. The empty name is ``%``. A name longer than
    :data:`MAX_NAME_LENGTH` once escaped is cut and ends in ``~`` and 16 hex digits of its SHA-256 (``~`` is
    escaped everywhere else, so a cut name never equals an uncut one)."""
    text = str(name)
    if not text:
        return "%"
    # surrogatepass: a file name that is not UTF-8 arrives with lone surrogates (os.fsdecode); keep it distinct.
    escaped = "".join(c if c in _NAME_KEPT else "".join(f"%{b:02X}" for b in c.encode("utf-8", "surrogatepass"))
                      for c in text)
    if len(escaped) <= MAX_NAME_LENGTH:
        return escaped
    digest = hashlib.sha256(text.encode("utf-8", "surrogatepass")).hexdigest()[:16]
    head = re.sub(r"%[0-9A-F]?$", "", escaped[:MAX_NAME_LENGTH - len(digest) - 1])  # no escape cut in two
    return f"{head}~{digest}"


def scene_names(paths) -> list[str]:
    """Names for scenes read from ``paths`` (folders or files), relative to the folder that holds them all, files
    without their last suffix: ``a/cam0, a/cam1`` -> ``cam0, cam1``; ``day1/cam0, day2/cam0`` -> ``day1/cam0,
    day2/cam0``; one path -> its own name (``.`` -> the current folder's)."""
    absolute = [Path(os.path.abspath(p)) for p in paths]
    if not absolute:
        return []
    root = Path(os.path.commonpath([p.parent for p in absolute]))
    names = []
    for path in absolute:
        relative = path.relative_to(root)
        if path.is_file() and path.suffix:
            relative = relative.with_name(path.stem)
        names.append(relative.as_posix())
    return names


class OutputNames:
    """The file names a prediction writer gave its scenes in one run, so that none overwrites another's.

    :meth:`claim` turns scene names into :func:`safe_name` file names and refuses one whose files another scene of
    this run already has: the same name twice, names that differ only in case (one file on macOS and Windows), or a
    name that is another's plus one of ``stems`` (``a_cameras`` and ``a``'s ``a_cameras.ply``).

    Args:
        stems: what the writer appends to a scene's file name before a suffix (``""``: ``<name>.npz``;
            ``"_cameras"``: ``<name>_cameras.ply``).
    """

    def __init__(self, stems: Iterable[str] = ("",)) -> None:
        self.stems = tuple(stems)
        self.owners: dict[str, str] = {}  # a claimed file stem, case-folded -> the scene's name

    def claim(self, names: Iterable, folder: str | Path | None = None) -> list[str]:
        """The file names of ``names`` (in order), all checked before any is returned: an
        :class:`~vggt_ft.errors.OutputError` naming both scenes if one would reuse another's files (in ``folder``,
        named in the message)."""
        from vggt_ft.errors import OutputError

        files, claims = [], {}
        for name in names:
            file = safe_name(name)
            for stem in self.stems:
                key = (file + stem).casefold()
                other = claims.get(key, self.owners.get(key))
                if other is not None:
                    where = file + stem if folder is None else Path(folder) / (file + stem)
                    raise OutputError(
                        f"{where}.*: scenes {str(other)!r} and {str(name)!r} of this run would write the same files "
                        "(file names compared ignoring case, as macOS and Windows do); give the scenes different "
                        "names (their input folders or files)")
                claims[key] = name
            files.append(file)
        self.owners.update(claims)
        return files


# ---------------------------------------------------------------------------------------------------------
# Arrays
def as_numpy(x) -> np.ndarray:
    """float32 (or bool) numpy array from a tensor of any device and dtype, or from an array."""
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu()
        return x.numpy() if x.dtype == torch.bool else x.float().numpy()
    x = np.asarray(x)
    return x if x.dtype == np.bool_ else x.astype(np.float32)


def images_to_uint8(images) -> np.ndarray:
    """``[S, 3, H, W]`` float RGB in [0, 1] (or already ``[S, H, W, 3]`` uint8) -> ``[S, H, W, 3]`` uint8 RGB;
    non-finite values black."""
    if isinstance(images, np.ndarray) and images.dtype == np.uint8:
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"uint8 images must be [S, H, W, 3], got {list(images.shape)}")
        return images
    images = as_numpy(images)
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"images must be [S, 3, H, W] in [0, 1], got {list(images.shape)}")
    images = np.nan_to_num(images, nan=0.0, posinf=1.0, neginf=0.0)
    return (np.clip(images, 0.0, 1.0).transpose(0, 2, 3, 1) * 255 + 0.5).astype(np.uint8)


def drop_channel(x: np.ndarray) -> np.ndarray:
    """A head's trailing channel ``[S, H, W, 1]`` -> ``[S, H, W]``; other shapes unchanged."""
    return x[..., 0] if x.ndim == 4 and x.shape[-1] == 1 else x


def check_percentile(value: float, name: str = "conf_percentile") -> float:
    if not 0 <= value < 100:
        raise ValueError(f"{name} must be in [0, 100), got {value}")
    return float(value)


def check_max_points(value: int | None, name: str = "max_ply_points") -> int | None:
    if value is not None and value < 1:
        raise ValueError(f"{name} must be >= 1 or None, got {value}")
    return None if value is None else int(value)


def confident_mask(conf: np.ndarray, valid: np.ndarray, percentile: float) -> np.ndarray:
    """``valid`` pixels (``[S, H, W]`` bool, finite ``conf`` only) whose confidence is above the ``percentile``-th
    percentile of those pixels' confidences, all frames together (one threshold per scene, so a frame the model
    is unsure of keeps fewer points); ``percentile = 0`` keeps every valid pixel."""
    keep = np.asarray(valid, bool) & np.isfinite(conf)
    if percentile > 0 and keep.any():
        keep &= conf > np.percentile(conf[keep], percentile)
    return keep


def subsample(index: np.ndarray, max_points: int | None, seed: int = 0) -> np.ndarray:
    """At most ``max_points`` of ``index``, drawn uniformly (not the most confident: the cloud's density stays
    even) with a fixed seed, kept in their original (frame, row) order."""
    if max_points is None or len(index) <= max_points:
        return index
    return np.sort(np.random.default_rng(seed).choice(index, max_points, replace=False))


def depth_points(depth: np.ndarray, extrinsics: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """Pinhole depth ``[S, H, W]`` (z, along the optical axis) -> world points ``[S, H, W, 3]`` float32 through
    ``extrinsics [S, 3, 4]`` (OpenCV camera-from-world) and ``intrinsics [S, 3, 3]`` (pixels, integer coordinates
    at pixel centres), :func:`vggt_ft.cameras.depth_to_world_points`."""
    from vggt_ft.cameras import depth_to_world_points

    depth = drop_channel(np.asarray(depth))
    return depth_to_world_points(torch.from_numpy(np.ascontiguousarray(depth, np.float32)),
                                 torch.from_numpy(np.asarray(extrinsics, np.float32)),
                                 torch.from_numpy(np.asarray(intrinsics, np.float32))).numpy()


def camera_centres(extrinsics: np.ndarray) -> np.ndarray:
    """``[S, 3, 4]`` OpenCV camera-from-world ``[R | t]`` -> camera centres ``-R^T t`` ``[S, 3]``."""
    E = np.asarray(extrinsics, np.float64)
    return -np.einsum("sji,sj->si", E[:, :, :3], E[:, :, 3])


# ---------------------------------------------------------------------------------------------------------
# Colour maps
def scene_range(values: np.ndarray, valid: np.ndarray | None = None) -> tuple[float, float]:
    """The 2nd and 98th percentiles of the finite (and ``valid``) values, all frames together; ``(0, 1)`` if none."""
    mask = np.isfinite(values) if valid is None else (np.asarray(valid, bool) & np.isfinite(values))
    if not mask.any():
        return 0.0, 1.0
    lo, hi = np.percentile(values[mask], MAP_PERCENTILES)
    return float(lo), float(hi)


def colorize_scene(values: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """``[S, H, W]`` scalar maps -> ``[S, H, W, 3]`` uint8 turbo over one range (:func:`scene_range`), so frames
    compare; invalid or non-finite pixels black."""
    from vggt_ft.loggers import colorize

    values = np.asarray(values, np.float32)
    mask = np.isfinite(values) if valid is None else (np.asarray(valid, bool) & np.isfinite(values))
    lo, hi = scene_range(values, mask)
    values = np.where(mask, values, lo)  # NaN would warn in colorize's uint8 cast; the mask blackens these
    return np.stack([colorize(v, m, lo, hi) for v, m in zip(values, mask)]) if len(values) else \
        np.zeros((*values.shape, 3), np.uint8)


def write_maps(folder: str | Path, prefix: str, values: np.ndarray, valid: np.ndarray | None = None) -> list[Path]:
    """``folder/<prefix>_<s:04d>.png`` for each frame of ``values [S, H, W]`` (:func:`colorize_scene`)."""
    return [write_png(Path(folder) / f"{prefix}_{s:04d}.png", image)
            for s, image in enumerate(colorize_scene(values, valid))]


# ---------------------------------------------------------------------------------------------------------
# Cameras
def frustum_size(points: np.ndarray, extrinsics: np.ndarray) -> float:
    """A frustum depth for this scene: :data:`FRUSTUM_FRACTION` of the median distance from the cameras' mean
    centre to ``points [N, 3]``; 0.1 when there are no finite points."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    points = points[np.isfinite(points).all(-1)]
    if not len(points):
        return 0.1
    distance = float(np.median(np.linalg.norm(points - camera_centres(extrinsics).mean(0), axis=-1)))
    return FRUSTUM_FRACTION * distance if np.isfinite(distance) and distance > 0 else 0.1


def frustum_colors(count: int) -> np.ndarray:
    """``[count, 3]`` uint8: blue (frame 0) to red (the last frame), so the camera order shows."""
    t = np.linspace(0.0, 1.0, count)[:, None] if count > 1 else np.zeros((count, 1))
    return (np.array([40.0, 90.0, 255.0]) * (1 - t) + np.array([255.0, 40.0, 40.0]) * t + 0.5).astype(np.uint8)


def frustum_mesh(extrinsics: np.ndarray, intrinsics: np.ndarray, height: int, width: int,
                 size: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One pyramid per camera: its apex at the camera centre, its base the image's outline at depth ``size``.

    Args:
        extrinsics: ``[S, 3, 4]`` OpenCV camera-from-world.
        intrinsics: ``[S, 3, 3]`` pinhole, pixels (integer coordinates at pixel centres, so the image's outer
            edges are at -0.5 and ``W - 0.5``).
        height, width: the image size in pixels.
        size: the base's depth along the optical axis, world units.

    Returns:
        ``vertices [5 S, 3]`` float64 (apex, then the corners top-left, top-right, bottom-right, bottom-left),
        ``faces [6 S, 3]`` int32 (four sides and the base's two triangles, wound outwards) and ``colors
        [5 S, 3]`` uint8 (:func:`frustum_colors`, per vertex: each camera's vertices are its own).
    """
    E = np.asarray(extrinsics, np.float64)
    K = np.asarray(intrinsics, np.float64)
    if E.ndim != 3 or E.shape[1:] != (3, 4) or K.shape != (len(E), 3, 3):
        raise ValueError(f"cameras must be extrinsics [S, 3, 4] and intrinsics [S, 3, 3], got {list(E.shape)} and "
                         f"{list(K.shape)}")
    corners = np.array([[-0.5, -0.5, 1.0], [width - 0.5, -0.5, 1.0], [width - 0.5, height - 0.5, 1.0],
                        [-0.5, height - 0.5, 1.0]])
    rays = np.einsum("sij,cj->sci", np.linalg.inv(K), corners)  # z = 1: [S, 4, 3]
    camera = np.concatenate([np.zeros((len(E), 1, 3)), size * rays], axis=1)  # [S, 5, 3]
    R, t = E[:, :, :3], E[:, :, 3]
    world = np.einsum("sji,scj->sci", R, camera - t[:, None, :])  # R^T (p - t)
    # The camera looks along +z with y down: these windings face outwards (checked in the tests by normals).
    one = np.array([[0, 2, 1], [0, 3, 2], [0, 4, 3], [0, 1, 4], [1, 2, 3], [1, 3, 4]])
    faces = (one[None] + 5 * np.arange(len(E))[:, None, None]).reshape(-1, 3).astype(np.int32)
    colors = np.repeat(frustum_colors(len(E)), 5, axis=0)
    return world.reshape(-1, 3), faces, colors


def save_cameras_ply_atomic(path: str | Path, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray) -> Path:
    """A binary little-endian mesh PLY (plyfile): ``vertex`` (float32 x, y, z; uint8 red, green, blue) and
    ``face`` (``vertex_indices``, uint8 count + int32 indices), as :func:`frustum_mesh` makes them."""
    from plyfile import PlyData, PlyElement

    vertex = np.empty(len(vertices), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"),
                                            ("green", "u1"), ("blue", "u1")])
    for i, axis in enumerate("xyz"):
        vertex[axis] = vertices[:, i]
    for i, channel in enumerate(("red", "green", "blue")):
        vertex[channel] = colors[:, i]
    face = np.empty(len(faces), dtype=[("vertex_indices", "i4", (3,))])
    face["vertex_indices"] = faces
    ply = PlyData([PlyElement.describe(vertex, "vertex"),
                   PlyElement.describe(face, "face", len_types={"vertex_indices": "u1"},
                                       val_types={"vertex_indices": "i4"})], text=False, byte_order="<")
    return atomic_write(path, lambda tmp: ply.write(tmp))


def save_glb_atomic(path: str | Path, points: np.ndarray, colors: np.ndarray,
                    cameras: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> Path:
    """Points ``[N, 3]`` with uint8 ``colors [N, 3]`` and optionally :func:`frustum_mesh`'s cameras as one glTF
    binary (trimesh), OpenCV coordinates turned to glTF's (``(x, -y, -z)``): nodes ``points`` and ``cameras``."""
    import trimesh

    scene = trimesh.Scene()
    alpha = np.full((len(points), 1), 255, np.uint8)
    scene.add_geometry(trimesh.PointCloud(np.asarray(points, np.float64) @ OPENCV_TO_GLTF,
                                          colors=np.concatenate([colors, alpha], 1)),
                       geom_name="points", node_name="points")
    if cameras is not None:
        vertices, faces, vertex_colors = cameras
        alpha = np.full((len(vertices), 1), 255, np.uint8)
        # process=False: trimesh would merge the frusta's shared-position vertices and reorder them otherwise.
        mesh = trimesh.Trimesh(vertices @ OPENCV_TO_GLTF, faces,
                               vertex_colors=np.concatenate([vertex_colors, alpha], 1), process=False)
        scene.add_geometry(mesh, geom_name="cameras", node_name="cameras")
    return atomic_write(path, lambda tmp: scene.export(tmp, file_type="glb"), suffix=".tmp.glb")


# ---------------------------------------------------------------------------------------------------------
# One scene's files
@dataclass
class SceneOutputs:
    """Which files a scene gets beside its ``.npz`` and how its point cloud is chosen.

    Args:
        ply: ``<name>.ply``, the coloured point cloud.
        cameras: ``<name>_cameras.ply``, camera frusta (pinhole cameras only).
        glb: ``<name>.glb``, points and frusta in one glTF file.
        maps: ``<name>/depth_<s>.png`` and ``<name>/depth_conf_<s>.png`` (or the ``map_names`` given to
            :meth:`write`).
        conf_percentile: points whose confidence is at or below this percentile of the scene's (all frames
            together) are dropped, in [0, 100); 0 keeps all.
        max_points: cap on the cloud's points, drawn uniformly with a fixed seed (``None``: no cap).
    """

    ply: bool = True
    cameras: bool = True
    glb: bool = True
    maps: bool = True
    conf_percentile: float = 50.0
    max_points: int | None = 2_000_000

    def __post_init__(self) -> None:
        self.conf_percentile = check_percentile(self.conf_percentile)
        self.max_points = check_max_points(self.max_points, "max_points")

    def select(self, points: np.ndarray, conf: np.ndarray, colors: np.ndarray,
               valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The cloud: ``points [S, H, W, 3]`` with ``colors [S, H, W, 3]`` uint8 where finite, ``valid`` and
        confident (:func:`confident_mask`), then :func:`subsample`: ``[N, 3]`` float32 and ``[N, 3]`` uint8."""
        if points.shape[:-1] != conf.shape or colors.shape != points.shape:
            raise ValueError(f"points {list(points.shape)}, confidence {list(conf.shape)} and colours "
                             f"{list(colors.shape)} must be [S, H, W, 3], [S, H, W] and [S, H, W, 3]")
        finite = np.isfinite(points).all(-1)
        keep = confident_mask(conf, finite if valid is None else finite & valid, self.conf_percentile)
        index = subsample(np.flatnonzero(keep), self.max_points)
        return points.reshape(-1, 3)[index].astype(np.float32), colors.reshape(-1, 3)[index]

    def write(self, folder: str | Path, name: str, arrays: dict[str, np.ndarray], *, points: np.ndarray,
              conf: np.ndarray, colors: np.ndarray, valid: np.ndarray | None = None,
              pinhole: tuple[np.ndarray, np.ndarray] | None = None,
              map_names: Iterable[tuple[str, str]] = (("depth", "depth"), ("depth_conf", "depth_conf"))
              ) -> list[Path]:
        """Write ``folder/name.npz`` (``arrays``) and the files chosen above; returns the paths in order.

        Args:
            arrays: what goes into the npz; ``map_names`` entries ``(key, prefix)`` pick its ``[S, H, W]`` maps
                for the PNGs.
            points, conf, colors, valid: the cloud's candidates (see :meth:`select`).
            pinhole: ``(extrinsics [S, 3, 4], intrinsics [S, 3, 3])`` for the frusta; ``None``: no frusta.
        """
        folder = Path(folder)
        written = [save_npz_atomic(folder / f"{name}.npz", arrays)]
        cloud = self.select(points, conf, colors, valid) if (self.ply or self.glb) else None
        mesh = None
        if pinhole is not None and (self.cameras or self.glb):
            extrinsics, intrinsics = pinhole
            size = frustum_size(cloud[0] if cloud is not None else points, extrinsics)
            mesh = frustum_mesh(extrinsics, intrinsics, points.shape[1], points.shape[2], size)
        if self.ply:
            written.append(save_ply_atomic(folder / f"{name}.ply", *cloud))
        if self.cameras and mesh is not None:
            written.append(save_cameras_ply_atomic(folder / f"{name}_cameras.ply", *mesh))
        if self.glb:
            written.append(save_glb_atomic(folder / f"{name}.glb", *cloud, cameras=mesh))
        if self.maps:
            for key, prefix in map_names:
                written += write_maps(folder / name, prefix, drop_channel(arrays[key]), valid)
        return written


# ---------------------------------------------------------------------------------------------------------
# Prediction writers
class ScenePredictionWriter:
    """The part the prediction writers share: ``write_on_batch_end`` splits ``predict_step``'s batch (a dict of
    ``[B, ...]`` arrays and ``names``) into scenes and hands each to ``write_scene(folder, file name, scene)``, which
    returns the paths it wrote (``written`` lists them all, in order). File names are :func:`safe_name`'s, claimed
    in :class:`OutputNames` before a batch is written: two scenes of one run that would write the same files are an
    :class:`~vggt_ft.errors.OutputError` naming both. Mixed in before Lightning's ``BasePredictionWriter``;
    ``output_dir=None`` is ``<run folder>/predictions``."""

    output_dir: str | None
    written: list[Path]
    STEMS = SCENE_STEMS

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.output_names = OutputNames(self.STEMS)

    def on_predict_start(self, trainer, pl_module) -> None:
        self.output_names = OutputNames(self.STEMS)  # a new run may write its scenes again
        super().on_predict_start(trainer, pl_module)

    def write_scene(self, folder: str | Path, name: str, scene: dict) -> list[Path]:
        raise NotImplementedError

    def write_on_batch_end(self, trainer, pl_module, prediction: dict, batch_indices, batch, batch_idx: int,
                           dataloader_idx: int = 0) -> None:
        from vggt_ft.io import predictions_dir

        # Every rank writes the scenes of its own batches (the predict loader splits them across ranks).
        folder = predictions_dir(self.output_dir, trainer)
        names = prediction["names"]
        names = [names] if isinstance(names, str) else list(names)
        for b, file in enumerate(self.output_names.claim(names, folder)):
            scene = {k: v[b] for k, v in prediction.items() if k != "names"}
            self.written.extend(self.write_scene(folder, file, scene))
