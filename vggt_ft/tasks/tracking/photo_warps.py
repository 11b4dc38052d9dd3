"""A third video generator with exact tracks: real photos seen by a moving virtual camera, with a real-texture
occluder.

Neither :class:`~vggt_ft.tasks.tracking.SyntheticTracks` (procedural 3D scenes) nor
:class:`~vggt_ft.tasks.tracking.SpriteTracks` (procedural 2D textures, affine motion) sees a photograph or a
perspective warp, so a tracker trained on those two and scored here meets texture and motion it has not seen.

A scene: one photo (the user's files, e.g. ``../shared/images``) is a plane; the camera looks at it through a
homography that changes smoothly over the clip: a pan, a zoom, a roll and a tilt (perspective), each by a random
rate, or none of them (``motion="still"``: every frame identical). A patch cut from another photo, with a
random shape (ellipse, rectangle, triangle), slides across the frame in front of it and covers what lies behind.
Points are sampled at frame 0, ``occluder_fraction`` of them on the patch. A point of the photo at frame-0 pixel
``p`` is at ``M_t^-1 M_0 p`` in frame ``t`` (``M_t``: frame pixels to photo pixels, homogeneous); a point of the
patch moves with the patch. A point is visible where it is inside the frame and, for a photo point, not under
the patch.

Frames are rendered with OpenCV's ``warpPerspective`` (bilinear) from the photo resized so its shorter side is
``photo_scale`` times the frame's longer side; the camera stays inside the photo (its corners are kept there), so
no pixel is invented. Pixel convention as everywhere in vggt-ft: integer coordinates at pixel centres, ``(x, y)``.
Samples are those of the other tracking datasets (:mod:`vggt_ft.tasks.tracking.data`); each query at its point's
first visible frame.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from .data import _sample_of_seen_points
from .sprites import _shape_mask

__all__ = ["PhotoWarpTracks"]

PHOTO_MOTIONS = ("camera", "still")
_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")


def _photo_paths(images: str | Path | Sequence[str | Path]) -> list[Path]:
    """The image files of ``images``: one folder (searched recursively, sorted) or a list of files."""
    if isinstance(images, (str, Path)):
        root = Path(images)
        if not root.exists():
            raise FileNotFoundError(f"PhotoWarpTracks images: {root} does not exist (a folder of photos or a list "
                                    f"of image files expected)")
        paths = sorted(p for p in root.rglob("*") if p.suffix.lower() in _IMAGE_SUFFIXES) if root.is_dir() \
            else [root]
    else:
        paths = [Path(p) for p in images]
    if not paths:
        raise FileNotFoundError(f"PhotoWarpTracks images: no image files ({', '.join(_IMAGE_SUFFIXES)}) in {images}")
    return paths


def _read_rgb(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"PhotoWarpTracks: {path} is not an image OpenCV can read")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0


def _camera(centre: np.ndarray, scale: float, roll: float, tilt: np.ndarray, frame_hw: tuple[int, int]) -> np.ndarray:
    """``[3, 3]`` frame pixels -> photo pixels: the frame centred on ``centre`` (photo pixels), ``scale`` photo
    pixels per frame pixel, rolled by ``roll`` radians and tilted by the projective terms ``tilt`` (per pixel)."""
    h, w = frame_hw
    to_centre = np.array([[1.0, 0.0, -(w - 1) / 2.0], [0.0, 1.0, -(h - 1) / 2.0], [0.0, 0.0, 1.0]])
    projective = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [tilt[0], tilt[1], 1.0]])
    c, s = np.cos(roll) * scale, np.sin(roll) * scale
    similarity = np.array([[c, -s, centre[0]], [s, c, centre[1]], [0.0, 0.0, 1.0]])
    return similarity @ projective @ to_centre


def _apply(m: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``[N, 2]`` points through the homography ``m``."""
    out = np.concatenate([points, np.ones((len(points), 1))], 1) @ m.T
    return out[:, :2] / out[:, 2:]


class PhotoWarpTracks(Dataset):
    """Videos of photos under a moving virtual camera, with a sliding real-texture occluder (module docstring).

    Args:
        num_scenes, num_frames, height, width, num_tracks: as :class:`~vggt_ft.tasks.tracking.SpriteTracks`.
        images: a folder of photos (recursive) or a list of image files; each scene draws its photo.
        motion: ``"camera"`` (pan, zoom, roll and tilt) or ``"still"`` (every frame identical, no occluder
            motion: every track stays at its query).
        max_pan: the largest pan, frame pixels per frame; zoom, roll and tilt rates scale with it.
        occluder: whether a patch of another photo slides in front (its points tracked too).
        occluder_fraction: the share of points sampled on the occluder.
        photo_scale: the photo is resized so its shorter side is this times the frame's longer side.
        seed: first scene's seed.

    Photos are read at construction (a clear error names a file OpenCV cannot read). Samples: ``video [T, 3, H,
    W]`` in [0, 1], ``tracks [T, N, 2]`` pixels ``(x, y)``, ``visibility``, ``valid`` ``[T, N]``, ``queries [N, 3]``
    ``(t, x, y)``, ``name``, ``query_mode`` ``"first"``.
    """

    def __init__(self, num_scenes: int, images: str | Path | Sequence[str | Path], num_frames: int = 24,
                 height: int = 112, width: int = 112, num_tracks: int = 64, motion: str = "camera",
                 max_pan: float = 1.5, occluder: bool = True, occluder_fraction: float = 0.25,
                 photo_scale: float = 2.0, seed: int = 0) -> None:
        if motion not in PHOTO_MOTIONS:
            raise ValueError(f"motion must be one of {PHOTO_MOTIONS}, got {motion!r}")
        if num_scenes < 0 or num_frames < 1 or num_tracks < 1:
            raise ValueError(f"num_scenes >= 0, num_frames >= 1 and num_tracks >= 1 expected, got {num_scenes}, "
                             f"{num_frames}, {num_tracks}")
        if min(height, width) < 16:
            raise ValueError(f"frames must be at least 16 x 16 pixels, got {height} x {width}")
        if not 0.0 <= occluder_fraction < 1.0:
            raise ValueError(f"occluder_fraction must be in [0, 1), got {occluder_fraction}")
        if photo_scale < 1.5:
            raise ValueError(f"photo_scale must be at least 1.5 (room for the camera to move), got {photo_scale}")
        self.paths = _photo_paths(images)
        self.num_scenes, self.num_frames = int(num_scenes), int(num_frames)
        self.height, self.width, self.num_tracks = int(height), int(width), int(num_tracks)
        self.motion, self.max_pan = motion, float(max_pan)
        self.occluder, self.occluder_fraction = bool(occluder), float(occluder_fraction)
        self.photo_scale, self.seed = float(photo_scale), int(seed)
        side = self.photo_scale * max(self.height, self.width)
        self.photos = []
        for path in self.paths:
            photo = _read_rgb(path)
            factor = side / min(photo.shape[:2])
            self.photos.append(cv2.resize(photo, (round(photo.shape[1] * factor), round(photo.shape[0] * factor)),
                                          interpolation=cv2.INTER_AREA if factor < 1 else cv2.INTER_CUBIC))

    def __len__(self) -> int:
        return self.num_scenes

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not 0 <= index < self.num_scenes:
            raise IndexError(f"scene index {index} out of range for {self.num_scenes} scenes")
        return self.render(index)

    # ------------------------------------------------------------------------------------------------
    def _cameras(self, rng: np.random.Generator, photo_hw: tuple[int, int]) -> list[np.ndarray]:
        """``T`` homographies frame -> photo whose frame corners all stay inside the photo."""
        T, H, W = self.num_frames, self.height, self.width
        ph, pw = photo_hw
        corners = np.array([[0, 0], [W - 1, 0], [0, H - 1], [W - 1, H - 1]], np.float64)
        for _ in range(100):  # rejection: a draw whose camera leaves the photo is drawn again
            centre = np.array([rng.uniform(0.35, 0.65) * pw, rng.uniform(0.35, 0.65) * ph])
            scale0 = rng.uniform(0.8, 1.2)
            if self.motion == "still":
                rates = np.zeros(5)
            else:
                pan = rng.uniform(-self.max_pan, self.max_pan, size=2)
                zoom = rng.uniform(-0.01, 0.01) * self.max_pan / 1.5
                roll = rng.uniform(-0.01, 0.01) * self.max_pan / 1.5
                tilt = rng.uniform(-4e-5, 4e-5) * self.max_pan / 1.5
                rates = np.array([*pan, zoom, roll, tilt])
            axis = rng.uniform(0, 2 * np.pi)
            cameras = []
            for t in range(T):
                c = centre + t * rates[:2] * scale0
                tilt_t = t * rates[4] * np.array([np.cos(axis), np.sin(axis)])
                cameras.append(_camera(c, scale0 * (1.0 + t * rates[2]), t * rates[3], tilt_t, (H, W)))
            inside = all(((p := _apply(m, corners))[:, 0] >= 0).all() and (p[:, 0] <= pw - 1).all()
                         and (p[:, 1] >= 0).all() and (p[:, 1] <= ph - 1).all() for m in cameras)
            if inside:
                return cameras
        raise ValueError(f"PhotoWarpTracks: no camera path of {T} frames stays inside a {pw} x {ph} photo; raise "
                         f"photo_scale or lower max_pan")

    def render(self, index: int) -> dict[str, Any]:
        """Scene ``index`` as a sample (see the class docstring)."""
        rng = np.random.default_rng([self.seed + index, 91])
        T, H, W, N = self.num_frames, self.height, self.width, self.num_tracks
        photo = self.photos[int(rng.integers(len(self.photos)))]
        cameras = self._cameras(rng, photo.shape[:2])
        frames = np.stack([cv2.warpPerspective(photo, m, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                               borderMode=cv2.BORDER_REFLECT) for m in cameras])

        n_patch = int(round(self.occluder_fraction * N)) if self.occluder else 0
        cover = np.zeros((T, H, W), np.float32)
        patch_tracks = np.zeros((T, n_patch, 2))
        if self.occluder:
            size = int(rng.integers(max(8, min(H, W) // 4), max(9, min(H, W) // 2)))
            mask = _shape_mask(rng, size)
            source = self.photos[int(rng.integers(len(self.photos)))]
            y0, x0 = int(rng.integers(source.shape[0] - size)), int(rng.integers(source.shape[1] - size))
            texture = source[y0:y0 + size, x0:x0 + size]
            start = np.array([rng.uniform(0.2, 0.8) * W, rng.uniform(0.2, 0.8) * H]) - (size - 1) / 2.0
            velocity = np.zeros(2) if self.motion == "still" else rng.uniform(-2 * self.max_pan, 2 * self.max_pan, 2)
            pixels = np.argwhere(mask > 0.5)  # (row, col) inside the shape
            inside = pixels[rng.integers(len(pixels), size=n_patch)][:, ::-1]
            for t in range(T):
                offset = start + t * velocity
                affine = np.array([[1.0, 0.0, offset[0]], [0.0, 1.0, offset[1]]])
                alpha = cv2.warpAffine(mask, affine, (W, H), flags=cv2.INTER_LINEAR)
                colour = cv2.warpAffine(texture, affine, (W, H), flags=cv2.INTER_LINEAR)
                frames[t] = frames[t] * (1 - alpha[..., None]) + colour * alpha[..., None]
                cover[t] = alpha
                patch_tracks[t] = inside + offset

        # Photo points: sampled in frame 0 (anywhere), then carried through the photo plane.
        first = np.stack([rng.uniform(0, W - 1, N - n_patch), rng.uniform(0, H - 1, N - n_patch)], 1)
        on_photo = _apply(cameras[0], first)
        photo_tracks = np.stack([_apply(np.linalg.inv(m), on_photo) for m in cameras])
        tracks = np.concatenate([photo_tracks, patch_tracks], axis=1)
        x, y = tracks[..., 0], tracks[..., 1]
        visible = (x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1)
        xi, yi = np.clip(np.round(x).astype(int), 0, W - 1), np.clip(np.round(y).astype(int), 0, H - 1)
        covered = cover[np.arange(T)[:, None], yi, xi] > 0.5
        visible[:, : N - n_patch] &= ~covered[:, : N - n_patch]
        return _sample_of_seen_points(torch.from_numpy(frames).permute(0, 3, 1, 2).contiguous(), tracks, visible,
                                      f"photo_{self.motion}_{self.seed + index}")
