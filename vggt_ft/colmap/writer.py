"""COLMAP sparse models written as COLMAP writes them: ``cameras``, ``images`` and ``points3D`` as ``.bin``
(little-endian) or ``.txt``, in COLMAP's conventions (``qw qx qy qz tx ty tz`` world-to-camera, the top-left
pixel's centre at ``(0.5, 0.5)``).

The format (COLMAP's ``src/colmap/scene/reconstruction_io.cc``, the documentation's "Output Format" page):

- ``cameras.bin``: ``uint64`` count; per camera ``int32 id, int32 model_id, uint64 width, uint64 height,
  float64 params[...]``;
- ``images.bin``: ``uint64`` count; per image ``int32 id, float64 qvec[4], float64 tvec[3], int32 camera_id``,
  the name NUL-terminated, ``uint64`` number of observations, per observation ``float64 x, y, int64 point3D_id``
  (``-1``: unmatched);
- ``points3D.bin``: ``uint64`` count; per point ``uint64 id, float64 xyz[3], uint8 rgb[3], float64 error, uint64``
  track length, per element ``int32 image_id, int32 point2D_idx``.

The text files carry the same fields, one line per camera and point, two per image, floats written with
``repr`` so a value reads back bit for bit. :func:`vggt_ft.data.colmap.read_model` and pycolmap read both
(tests/test_colmap_export.py). Written here rather than through pycolmap so that an export needs no optional
dependency; pycolmap is needed only for bundle adjustment.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vggt_ft.data.colmap import CAMERA_MODELS, ColmapCamera, ColmapImage
from vggt_ft.io import atomic_write

__all__ = ["Points3D", "write_model"]

_MODEL_IDS = {name: (model_id, count) for model_id, (name, count) in CAMERA_MODELS.items()}


@dataclass
class Points3D:
    """``ids [P]`` int64, ``xyz [P, 3]`` float64, ``rgb [P, 3]`` uint8, ``error [P]`` float64 (mean reprojection
    error, pixels) and ``tracks``: per point an ``[L, 2]`` int array of ``(image_id, point2D_idx)``."""

    ids: np.ndarray
    xyz: np.ndarray
    rgb: np.ndarray
    error: np.ndarray
    tracks: list[np.ndarray] = field(default_factory=list)

    def __post_init__(self) -> None:
        P = len(self.ids)
        if self.xyz.shape != (P, 3) or self.rgb.shape != (P, 3) or self.error.shape != (P,) or len(self.tracks) != P:
            raise ValueError(f"Points3D: ids [{P}] needs xyz [{P}, 3], rgb [{P}, 3], error [{P}] and {P} tracks; got "
                             f"{self.xyz.shape}, {self.rgb.shape}, {self.error.shape}, {len(self.tracks)}")


def _check(cameras: list[ColmapCamera], images: list[ColmapImage]) -> None:
    for camera in cameras:
        if camera.model not in _MODEL_IDS:
            raise ValueError(f"camera {camera.id}: unknown COLMAP model {camera.model!r}")
        if len(camera.params) != _MODEL_IDS[camera.model][1]:
            raise ValueError(f"camera {camera.id} ({camera.model}) needs {_MODEL_IDS[camera.model][1]} parameters, "
                             f"got {len(camera.params)}")
    known = {camera.id for camera in cameras}
    for image in images:
        if image.camera_id not in known:
            raise ValueError(f"image {image.id} ({image.name}) names camera {image.camera_id}, which is not written")
        if "\0" in image.name or "\n" in image.name:
            raise ValueError(f"image {image.id}: a COLMAP name holds no NUL or newline, got {image.name!r}")


def _cameras_bin(cameras: list[ColmapCamera]) -> bytes:
    parts = [struct.pack("<Q", len(cameras))]
    for c in cameras:
        parts.append(struct.pack("<iiQQ", c.id, _MODEL_IDS[c.model][0], c.width, c.height))
        parts.append(np.asarray(c.params, dtype="<f8").tobytes())
    return b"".join(parts)


def _images_bin(images: list[ColmapImage]) -> bytes:
    parts = [struct.pack("<Q", len(images))]
    for im in images:
        parts.append(struct.pack("<i4d3di", im.id, *map(float, im.qvec), *map(float, im.tvec), im.camera_id))
        parts.append(im.name.encode("utf-8") + b"\0")
        observations = np.zeros(len(im.xys), dtype=[("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
        observations["x"], observations["y"], observations["id"] = im.xys[:, 0], im.xys[:, 1], im.point3d_ids
        parts.append(struct.pack("<Q", len(im.xys)) + observations.tobytes())
    return b"".join(parts)


def _points_bin(points: Points3D) -> bytes:
    parts = [struct.pack("<Q", len(points.ids))]
    for i in range(len(points.ids)):
        track = np.asarray(points.tracks[i], dtype="<i4").reshape(-1, 2)
        parts.append(struct.pack("<Q3d3Bd", int(points.ids[i]), *map(float, points.xyz[i]),
                                 *map(int, points.rgb[i]), float(points.error[i])))
        parts.append(struct.pack("<Q", len(track)) + track.tobytes())
    return b"".join(parts)


def _floats(values) -> str:
    return " ".join(repr(float(v)) for v in values)


def _cameras_txt(cameras: list[ColmapCamera]) -> str:
    lines = ["# Camera list with one line of data per camera:", "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
             f"# Number of cameras: {len(cameras)}"]
    lines += [f"{c.id} {c.model} {c.width} {c.height} {_floats(c.params)}" for c in cameras]
    return "\n".join(lines) + "\n"


def _images_txt(images: list[ColmapImage]) -> str:
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)", f"# Number of images: {len(images)}"]
    for im in images:
        if " " in im.name:
            # COLMAP's text reader splits the first line on spaces: such a name only survives in binary.
            raise ValueError(f"image {im.id}: {im.name!r} holds a space, which COLMAP's text format cannot carry; "
                             "write the binary model")
        lines.append(f"{im.id} {_floats(im.qvec)} {_floats(im.tvec)} {im.camera_id} {im.name}")
        lines.append(" ".join(f"{float(x)!r} {float(y)!r} {int(p)}" for (x, y), p in zip(im.xys, im.point3d_ids)))
    return "\n".join(lines) + "\n"


def _points_txt(points: Points3D) -> str:
    lines = ["# 3D point list with one line of data per point:",
             "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
             f"# Number of points: {len(points.ids)}"]
    for i in range(len(points.ids)):
        track = " ".join(f"{int(a)} {int(b)}" for a, b in np.asarray(points.tracks[i]).reshape(-1, 2))
        rgb = " ".join(str(int(v)) for v in points.rgb[i])
        lines.append(f"{int(points.ids[i])} {_floats(points.xyz[i])} {rgb} {float(points.error[i])!r} {track}")
    return "\n".join(lines) + "\n"


def write_model(sparse_dir: str | Path, cameras: list[ColmapCamera], images: list[ColmapImage], points: Points3D,
                text: bool = False) -> list[Path]:
    """Write ``cameras``, ``images`` and ``points3D`` (``.bin``, or ``.txt`` with ``text``) into ``sparse_dir``
    (created), each file atomically. Pixels (``params``' principal points, ``xys``) are COLMAP's."""
    _check(cameras, images)
    folder = Path(sparse_dir)
    folder.mkdir(parents=True, exist_ok=True)
    if text:
        contents = {"cameras.txt": _cameras_txt(cameras), "images.txt": _images_txt(images),
                    "points3D.txt": _points_txt(points)}
    else:
        contents = {"cameras.bin": _cameras_bin(cameras), "images.bin": _images_bin(images),
                    "points3D.bin": _points_bin(points)}
    written = []
    for name, data in contents.items():
        payload = data.encode("utf-8") if isinstance(data, str) else data
        written.append(atomic_write(folder / name, lambda tmp, payload=payload: Path(tmp).write_bytes(payload)))
    return written
