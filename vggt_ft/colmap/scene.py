"""A scene of predictions read for export: cameras and depth at the model's working size, and the way back to
each photo's own pixels.

Conventions: ``extrinsics [S, 3, 4]`` OpenCV camera-from-world; ``intrinsics [S, 3, 3]`` at the working size,
integer coordinates at pixel centres (the toolkit's); ``depth [S, H, W]``: for pinhole frames z along the
optical axis, for Kannala-Brandt frames (``distortion [S, 4]``, k1..k4, as ``vggt-ft predict fisheye`` writes)
range along the pixel's ray. COLMAP's principal points are these plus 0.5 (:data:`COLMAP_PIXEL_SHIFT`).

Read: an ``.npz`` of ``vggt-ft infer`` (``images``, ``depth``, ``depth_conf``, and the photos it came from:
``image_paths``, ``pixel_maps``), of ``vggt-ft predict geometry`` (``colors``, ``depth``, ``depth_conf``) or of
``vggt-ft predict fisheye`` (``colors``, ``ray_depth``, ``ray_depth_conf``, ``distortion``, ``ray_valid``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
import torch

from vggt_ft.backbone.images import PixelMap
from vggt_ft.cameras import KannalaBrandt, Pinhole
from vggt_ft.errors import InputError
from vggt_ft.images import IMAGE_EXTENSIONS, read_rgb
from vggt_ft.scene_outputs import drop_channel, images_to_uint8

if TYPE_CHECKING:
    from .head_tracks import HeadTracks

__all__ = ["COLMAP_PIXEL_SHIFT", "PredictedScene", "read_predictions"]

# COLMAP puts the top-left pixel's centre at (0.5, 0.5); the toolkit at (0, 0).
COLMAP_PIXEL_SHIFT = 0.5
# Rays within this cosine of 90 degrees are left out: COLMAP's OPENCV_FISHEYE projects through x / z, whose
# derivatives blow up as z -> 0 (bundle adjustment's normal equations become singular there).
FORWARD_COS = float(np.cos(np.radians(85.0)))


@dataclass
class PredictedScene:
    """One scene: ``names`` (the image names the model gets), ``photos`` (the files they come from, or ``None``
    where the predictions kept none: the working-size images are written instead), ``images [S, H, W, 3]`` uint8
    (the model's input), ``extrinsics``, ``intrinsics``, ``depth``, ``conf [S, H, W]`` and ``maps`` (each photo's
    pixels -> the input's)."""

    source: Path
    names: list[str]
    photos: list[Path] | None
    images: np.ndarray
    extrinsics: np.ndarray
    intrinsics: np.ndarray
    depth: np.ndarray
    conf: np.ndarray
    maps: list[PixelMap]
    distortion: np.ndarray | None = None
    valid: np.ndarray | None = None
    # OpenCV's k1 k2 p1 p2 of pinhole frames (COLMAP's OPENCV / SIMPLE_RADIAL after --refine-distortion).
    radial: np.ndarray | None = None
    # VGGT's track head's tracks, where `vggt-ft infer --tracks head` wrote them (vggt_ft.colmap.head_tracks).
    head_tracks: HeadTracks | None = None

    @property
    def fisheye(self) -> bool:
        return self.distortion is not None

    def lens(self, frame: int):
        """Frame ``frame``'s camera model in its photo's pixels (toolkit convention), float64."""
        K = torch.from_numpy(self.photo_intrinsics(frame))
        if self.distortion is None:
            return Pinhole.from_matrix(K)
        return KannalaBrandt.from_matrix(K, torch.from_numpy(self.distortion[frame].astype(np.float64)))

    def world_points(self, frame: int, photo_xy: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Photo pixels ``[N, 2]`` at ``depth [N]`` (z, or range for fisheye frames) -> world points ``[N, 3]``."""
        photo_xy = np.asarray(photo_xy, np.float64)
        if self.radial is not None and self.distortion is None:
            # OpenCV's radial-tangential model is COLMAP's OPENCV (and SIMPLE_RADIAL's k1): undistortPoints inverts it.
            normalised = cv2.undistortPoints(photo_xy.reshape(-1, 1, 2), self.photo_intrinsics(frame),
                                             self.radial[frame]).reshape(-1, 2)
            rays = np.concatenate([normalised, np.ones((len(normalised), 1))], 1)
        else:
            rays = self.lens(frame).unproject(torch.from_numpy(photo_xy)).numpy()
        if self.distortion is None:
            rays = rays / rays[:, 2:3]  # z = 1: depth is z
        camera = rays * np.asarray(depth, np.float64)[:, None]
        R, t = self.extrinsics[frame, :, :3], self.extrinsics[frame, :, 3]
        return (camera - t) @ R  # camera -> world: R^T (camera - t)

    def project(self, frame: int, world: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World points ``[N, 3]`` -> photo pixels ``[N, 2]``, their depth ``[N]`` (z, or range) and whether the
        frame sees them: less than 85 degrees from its axis (:data:`FORWARD_COS`; COLMAP's OPENCV_FISHEYE needs
        ``z > 0``) and inside the lens's one-to-one range."""
        R, t = self.extrinsics[frame, :, :3], self.extrinsics[frame, :, 3]
        camera = np.asarray(world, np.float64) @ R.T + t
        pixels, valid = self.lens(frame).project(torch.from_numpy(camera), return_valid=True)
        depth = camera[:, 2] if self.distortion is None else np.linalg.norm(camera, axis=1)
        return pixels.numpy(), depth, valid.numpy() & (camera[:, 2] > FORWARD_COS * np.linalg.norm(camera, axis=1))

    def in_front(self) -> np.ndarray:
        """``[S, H, W]`` bool: input pixels whose ray is below 85 degrees from the axis (:data:`FORWARD_COS`): all
        of a pinhole frame's; a fisheye frame's pixels at or past 90 degrees are outside what COLMAP's
        OPENCV_FISHEYE represents, and those within 5 degrees of it are ill-conditioned there."""
        S, H, W = self.depth.shape
        if self.distortion is None:
            return np.ones((S, H, W), bool)
        ys, xs = np.mgrid[0:H, 0:W]
        grid = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
        out = np.zeros((S, H, W), bool)
        for s in range(S):
            rays, ok = self.lens(s).unproject(torch.from_numpy(self.to_photo_pixels(s, grid)), return_valid=True)
            out[s] = ((rays[:, 2] > FORWARD_COS) & ok).numpy().reshape(H, W)
        return out

    @property
    def num_frames(self) -> int:
        return len(self.names)

    def photo_intrinsics(self, frame: int) -> np.ndarray:
        """``[3, 3]`` float64: frame ``frame``'s intrinsics in its photo's pixels (toolkit convention)."""
        return np.linalg.inv(self.maps[frame].matrix) @ self.intrinsics[frame]

    def photo_hw(self, frame: int) -> tuple[int, int]:
        return self.maps[frame].original_hw

    def inside_photo(self) -> np.ndarray:
        """``[S, H, W]`` bool: input pixels whose centre lies on the photo (not on ``pad`` mode's white border)."""
        S, H, W = self.depth.shape
        keep = np.zeros((S, H, W), bool)
        for s, m in enumerate(self.maps):
            h, w = m.original_hw
            x = (np.arange(W) - m.offset_x) / m.scale_x
            y = (np.arange(H) - m.offset_y) / m.scale_y
            keep[s] = ((y > -0.5) & (y < h - 0.5))[:, None] & ((x > -0.5) & (x < w - 0.5))[None, :]
        return keep

    def to_photo_pixels(self, frame: int, xy: np.ndarray) -> np.ndarray:
        """Input pixels ``[N, 2]`` (x, y) -> the photo's pixels, both at pixel centres."""
        m = self.maps[frame]
        return np.stack([(xy[:, 0] - m.offset_x) / m.scale_x, (xy[:, 1] - m.offset_y) / m.scale_y], axis=1)

    def to_input_pixels(self, frame: int, xy: np.ndarray) -> np.ndarray:
        m = self.maps[frame]
        return np.stack([xy[:, 0] * m.scale_x + m.offset_x, xy[:, 1] * m.scale_y + m.offset_y], axis=1)

    def photo(self, frame: int) -> np.ndarray:
        """``[h, w, 3]`` uint8: the photo at its own size (the input image where the predictions kept no file)."""
        if self.photos is None:
            return self.images[frame]
        rgb = read_rgb(self.photos[frame])
        if rgb.shape[:2] != self.photo_hw(frame):
            raise InputError(f"{self.photos[frame]}: the photo is {rgb.shape[1]}x{rgb.shape[0]} (WxH) but "
                             f"{self.source} was predicted from a {self.photo_hw(frame)[1]}x{self.photo_hw(frame)[0]} "
                             "one; was it replaced since?")
        return np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)


def _need(arrays, key: str, shape: str, source: Path, ndim: int | tuple[int, ...]) -> np.ndarray:
    if key not in arrays:
        raise InputError(f"{source}: no {key!r} array ({shape}); expected an .npz of `vggt-ft infer` (extrinsics, "
                         "intrinsics, depth, depth_conf, images) or of `vggt-ft predict geometry|fisheye`")
    value = np.asarray(arrays[key])
    if value.ndim not in ((ndim,) if isinstance(ndim, int) else ndim):
        raise InputError(f"{source}: {key!r} has shape {list(value.shape)}, expected {shape}")
    return value


def read_predictions(path: str | Path) -> PredictedScene:
    """An ``.npz`` of ``vggt-ft infer``: its cameras, depth and confidence, and, where it recorded them
    (``image_paths``, ``pixel_maps``), the photos and where their pixels went; checked as it is read."""
    source = Path(path)
    if not source.is_file():
        raise InputError(f"{source}: no such predictions file (expected the .npz of `vggt-ft infer`)")
    try:
        arrays = dict(np.load(source, allow_pickle=False))
    except (ValueError, OSError) as err:
        raise InputError(f"{source}: not a readable .npz of arrays ({err})") from None
    extrinsics = _need(arrays, "extrinsics", "[S, 3, 4]", source, 3).astype(np.float64)
    intrinsics = _need(arrays, "intrinsics", "[S, 3, 3]", source, 3).astype(np.float64)
    distortion = valid = None
    if "ray_depth" in arrays:  # vggt-ft predict fisheye: range along Kannala-Brandt rays
        depth = _need(arrays, "ray_depth", "[S, H, W]", source, 3)[..., None]
        conf_key = "ray_depth_conf"
        conf = _need(arrays, conf_key, "[S, H, W]", source, 3)
        distortion = _need(arrays, "distortion", "[S, 4] (Kannala-Brandt k1..k4)", source, 2).astype(np.float64)
        if "ray_valid" in arrays:
            valid = np.asarray(arrays["ray_valid"]).astype(bool)
    else:
        depth = _need(arrays, "depth", "[S, H, W, 1]", source, (3, 4))
        conf_key = "depth_conf"
        conf = _need(arrays, conf_key, "[S, H, W]", source, 3)
    if "images" in arrays:
        images = _need(arrays, "images", "[S, 3, H, W]", source, 4)
    elif "colors" in arrays:  # the predict writers: [S, H, W, 3] uint8
        images = np.ascontiguousarray(_need(arrays, "colors", "[S, H, W, 3]", source, 4).transpose(0, 3, 1, 2))
        images = images.astype(np.float32) / 255.0
    else:
        images = _need(arrays, "images", "[S, 3, H, W]", source, 4)
    depth = drop_channel(depth).astype(np.float32)
    S, H, W = depth.shape
    expected = {"extrinsics": (extrinsics, (S, 3, 4)), "intrinsics": (intrinsics, (S, 3, 3)),
                conf_key: (conf, (S, H, W)), "images": (images, (S, 3, H, W))}
    if distortion is not None:
        expected["distortion"] = (distortion, (S, 4))
    if valid is not None:
        expected["ray_valid"] = (valid, (S, H, W))
    for key, (value, shape) in expected.items():
        if value.shape != shape:
            raise InputError(f"{source}: {key!r} has shape {list(value.shape)}, expected {list(shape)} (depth is "
                             f"{[S, H, W]})")
    for key in ("extrinsics", "intrinsics") + (("distortion",) if distortion is not None else ()):
        bad = ~np.isfinite(expected[key][0]).reshape(S, -1).all(axis=1)
        if bad.any():
            raise InputError(f"{source}: {key!r} of frame {int(np.flatnonzero(bad)[0])} is not finite; a COLMAP "
                             "model needs every camera")
    if "pixel_maps" in arrays and "image_paths" in arrays:
        rows, paths = np.asarray(arrays["pixel_maps"]), np.asarray(arrays["image_paths"])
        if rows.shape != (S, 6) or paths.shape != (S,):
            raise InputError(f"{source}: 'pixel_maps' {list(rows.shape)} and 'image_paths' {list(paths.shape)} "
                             f"expected [{S}, 6] and [{S}]")
        maps = [PixelMap.from_array(row) for row in rows]
        photos = [Path(str(p)) for p in paths]
        # A stranger's npz is data: its paths may only name image files to read, never a component that climbs.
        odd = [str(p) for p in photos if p.suffix.lower() not in IMAGE_EXTENSIONS or ".." in p.parts]
        if odd:
            raise InputError(f"{source}: 'image_paths' must name image files ({', '.join(IMAGE_EXTENSIONS)}) "
                             f"without '..', got {odd[0]!r}")
        missing = [str(p) for p in photos if not p.is_file()]
        if missing:
            raise InputError(f"{source}: {len(missing)} of the photos it was predicted from are gone, first "
                             f"{missing[0]}; the export copies them at their own size")
        names = [p.name for p in photos]
        if len(set(names)) != len(names):
            # Photos from several folders with one name: keep the folder in the name, as COLMAP allows.
            names = [f"{p.parent.name}/{p.name}" for p in photos]
    else:
        maps = [PixelMap((H, W), 1.0, 1.0, 0.0, 0.0)] * S
        photos, names = None, [f"frame_{s:04d}.png" for s in range(S)]
    from .head_tracks import HeadTracks

    head_tracks = HeadTracks.from_arrays(arrays, S, source)
    return PredictedScene(source, names, photos, images_to_uint8(images), extrinsics, intrinsics, depth,
                          conf.astype(np.float32), maps, distortion, valid, head_tracks=head_tracks)
