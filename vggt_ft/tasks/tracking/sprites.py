"""A second video generator with exact tracks: 2D sprites over a textured background under a panning camera.

It shares nothing with :class:`~vggt_ft.tasks.tracking.SyntheticTracks` (3D objects and a pinhole renderer): its
images are affine warps (OpenCV) of procedural textures, so a tracker trained on one and scored on the other is
scored on footage it has not seen the like of.

A scene: a background canvas larger than the frame, textured (value noise at two scales, some scenes with
stripes), seen through a window that pans by a velocity with a little jitter; ``num_sprites`` shapes (ellipses,
rectangles, triangles), each flat-coloured or textured, moving across it by their own velocity, rotation and
scale change, stacked in a fixed order (a later sprite covers an earlier one). Points are sampled on the
background and on the sprites (``background_fraction`` of them on the background) at frame 0 and tracked
exactly: a background point at canvas position ``p`` is at ``p - o_t`` in frame ``t`` (``o_t`` the window's
offset), a sprite point at ``A_t q - o_t`` (``A_t`` its affine pose, ``q`` its sprite coordinates). A point is
visible where it is inside the frame and no sprite above its own covers it.

``motion``:

- ``"sprites"``: the above (the default); a scene's window pans with probability ``pan_probability``, else the
  background stands still and only the sprites move;
- ``"identical"``: every frame the same image (no pan, no sprite motion): every track stays at its query;
- ``"shift"``: the whole picture translates by ``shift`` pixels per frame (the window pans, sprites are still on
  the canvas): every track moves by exactly ``shift`` a frame.

Pixel convention as everywhere in vggt-ft: integer coordinates at pixel centres, ``(x, y)``.
Samples are those of the other tracking datasets (:mod:`vggt_ft.tasks.tracking.data`); each query at its point's
first visible frame (a background point sampled under a sprite at frame 0 is queried where it first shows).
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from .data import _sample_of_seen_points

__all__ = ["SpriteTracks"]

MOTIONS = ("sprites", "identical", "shift")
_SHAPES = ("ellipse", "rectangle", "triangle")


def _value_noise(rng: np.random.Generator, h: int, w: int, cells: int) -> np.ndarray:
    """``[h, w, 3]`` float32 in [0, 1]: uniform noise on a ``cells``-wide grid, upsampled bicubically."""
    grid = rng.random((max(cells * h // max(h, w), 2), max(cells * w // max(h, w), 2), 3)).astype(np.float32)
    return np.clip(cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC), 0.0, 1.0)


def _texture(rng: np.random.Generator, h: int, w: int, flat: bool) -> np.ndarray:
    """A surface: one colour (``flat``), or coarse and fine value noise around a base colour, some with stripes."""
    base = rng.uniform(0.15, 0.9, size=3).astype(np.float32)
    if flat:
        return np.broadcast_to(base, (h, w, 3)).copy()
    tex = 0.55 * base + 0.3 * _value_noise(rng, h, w, int(rng.integers(4, 9))) \
        + 0.15 * _value_noise(rng, h, w, int(rng.integers(16, 33)))
    if rng.random() < 0.4:
        period = rng.uniform(5.0, 12.0)
        angle = rng.uniform(0, np.pi)
        y, x = np.mgrid[0:h, 0:w].astype(np.float32)
        stripes = (np.sin((x * np.cos(angle) + y * np.sin(angle)) * 2 * np.pi / period) > 0).astype(np.float32)
        tex = tex * (0.75 + 0.25 * stripes[..., None])
    return np.clip(tex, 0.0, 1.0).astype(np.float32)


def _shape_mask(rng: np.random.Generator, size: int) -> np.ndarray:
    """``[size, size]`` float32 mask of a random shape centred in its square."""
    shape = _SHAPES[int(rng.integers(len(_SHAPES)))]
    mask = np.zeros((size, size), np.uint8)
    c, r = size / 2.0, size / 2.0
    if shape == "ellipse":
        axes = (int(r * rng.uniform(0.6, 0.95)), int(r * rng.uniform(0.6, 0.95)))
        cv2.ellipse(mask, (int(c), int(c)), axes, 0, 0, 360, 1, -1)
    elif shape == "rectangle":
        a, b = r * rng.uniform(0.55, 0.9), r * rng.uniform(0.55, 0.9)
        cv2.rectangle(mask, (int(c - a), int(c - b)), (int(c + a), int(c + b)), 1, -1)
    else:
        angles = rng.uniform(0, 2 * np.pi) + np.array([0, 2 * np.pi / 3, 4 * np.pi / 3])
        points = np.stack([c + 0.9 * r * np.cos(angles), c + 0.9 * r * np.sin(angles)], 1)
        cv2.fillPoly(mask, [points.round().astype(np.int32)], 1)
    return mask.astype(np.float32)


def _pose(centre: np.ndarray, angle: float, scale: float, size: int) -> np.ndarray:
    """``[2, 3]`` affine from sprite pixels (its square, centre at ``(size - 1) / 2``) to canvas pixels."""
    cos, sin = np.cos(angle) * scale, np.sin(angle) * scale
    rot = np.array([[cos, -sin], [sin, cos]])
    half = (size - 1) / 2.0
    return np.concatenate([rot, (centre - rot @ np.array([half, half]))[:, None]], axis=1)


class SpriteTracks(Dataset):
    """Videos of sprites over a panning textured background, with exact tracks (module docstring).

    Args:
        num_scenes: dataset length; scene ``i`` uses seed ``seed + i``.
        num_frames, height, width: ``T`` and the frame size in pixels.
        num_tracks: ``N`` points per video, sampled at frame 0; one never visible is ``valid=False``.
        num_sprites: sprites per scene.
        motion: ``"sprites"``, ``"identical"`` or ``"shift"`` (module docstring).
        shift: ``(dx, dy)`` pixels per frame for ``motion="shift"``.
        max_pan: the largest pan speed of ``motion="sprites"``, pixels per frame; sprites move up to twice that
            relative to the canvas.
        pan_probability: the share of ``motion="sprites"`` scenes whose window pans (the others: a still
            background, moving sprites).
        background_fraction: the share of points sampled on the background (the rest on sprites, by area).
        point_labels: add each point's ``on_background`` and ``textured`` to the sample (for diagnostics; a
            batch mixing these samples with other datasets' would not collate).
        seed: first scene's seed.

    Samples: ``video [T, 3, H, W]`` in [0, 1], ``tracks [T, N, 2]`` pixels ``(x, y)``, ``visibility [T, N]``,
    ``valid [T, N]`` (False only for a point never visible), ``queries [N, 3]`` ``(t, x, y)``, ``name``,
    ``query_mode`` ``"first"``; with ``point_labels`` also ``on_background [N]`` bool and ``textured [N]`` bool
    (the point's surface has texture, not one colour).
    """

    def __init__(self, num_scenes: int, num_frames: int = 24, height: int = 112, width: int = 112,
                 num_tracks: int = 64, num_sprites: int = 3, motion: str = "sprites",
                 shift: tuple[float, float] = (1.5, 0.5), max_pan: float = 1.5, pan_probability: float = 0.5,
                 background_fraction: float = 0.5, point_labels: bool = False, seed: int = 0) -> None:
        if motion not in MOTIONS:
            raise ValueError(f"motion must be one of {MOTIONS}, got {motion!r}")
        if num_scenes < 0 or num_frames < 1 or num_tracks < 1 or num_sprites < 0:
            raise ValueError(f"num_scenes >= 0, num_frames >= 1, num_tracks >= 1 and num_sprites >= 0 expected, got "
                             f"{num_scenes}, {num_frames}, {num_tracks}, {num_sprites}")
        if min(height, width) < 16:
            raise ValueError(f"frames must be at least 16 x 16 pixels, got {height} x {width}")
        for name, value in (("background_fraction", background_fraction), ("pan_probability", pan_probability)):
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {value}")
        self.num_scenes, self.num_frames = int(num_scenes), int(num_frames)
        self.height, self.width, self.num_tracks = int(height), int(width), int(num_tracks)
        self.num_sprites, self.motion = int(num_sprites), motion
        self.shift = (float(shift[0]), float(shift[1]))
        self.max_pan, self.pan_probability = float(max_pan), float(pan_probability)
        self.background_fraction, self.point_labels = float(background_fraction), bool(point_labels)
        self.seed = int(seed)

    def __len__(self) -> int:
        return self.num_scenes

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not 0 <= index < self.num_scenes:
            raise IndexError(f"scene index {index} out of range for {self.num_scenes} scenes")
        return self.render(self.seed + index)

    # ------------------------------------------------------------------------------------------------
    def _window_offsets(self, rng: np.random.Generator) -> np.ndarray:
        """``[T, 2]`` canvas position of the frame's top-left pixel centre, frame by frame."""
        T = self.num_frames
        if self.motion == "identical":
            return np.zeros((T, 2))
        if self.motion == "shift":
            return -np.arange(T)[:, None] * np.array(self.shift)[None]  # the window moves against the picture
        pans = rng.random() < self.pan_probability
        velocity = rng.uniform(-self.max_pan, self.max_pan, size=2) * pans
        jitter = rng.normal(0.0, 0.15 * self.max_pan, size=(T, 2)) * pans
        jitter[0] = 0.0
        return np.cumsum(np.concatenate([np.zeros((1, 2)), velocity + jitter[1:]]), axis=0)

    def render(self, seed: int) -> dict[str, Any]:
        """Scene ``seed`` as a sample (see the class docstring)."""
        rng = np.random.default_rng([seed, 77])
        T, H, W, N = self.num_frames, self.height, self.width, self.num_tracks
        offsets = self._window_offsets(rng)
        # The canvas holds every window: its origin is the smallest offset, minus a margin for interpolation.
        low = np.floor(offsets.min(0)) - 2
        span = np.ceil(offsets.max(0) - offsets.min(0)) + 4
        canvas_hw = (int(H + span[1]), int(W + span[0]))
        background = _texture(rng, *canvas_hw, flat=False)

        sprites = []
        for _ in range(self.num_sprites):
            size = int(rng.integers(max(8, min(H, W) // 5), max(9, min(H, W) // 2)))
            mask = _shape_mask(rng, size)
            flat = bool(rng.random() < 0.3)
            start = np.array([rng.uniform(0.15, 0.85) * W, rng.uniform(0.15, 0.85) * H]) + offsets[0] - low
            if self.motion == "sprites":
                velocity = rng.uniform(-2 * self.max_pan, 2 * self.max_pan, size=2)
                spin, growth = rng.uniform(-0.05, 0.05), rng.uniform(-0.01, 0.01)
            else:
                velocity, spin, growth = np.zeros(2), 0.0, 0.0
            angle0 = rng.uniform(0, 2 * np.pi) if self.motion == "sprites" else 0.0
            poses = [_pose(start + t * velocity, angle0 + t * spin, 1.0 + t * growth, size) for t in range(T)]
            sprites.append({"mask": mask, "texture": _texture(rng, size, size, flat), "flat": flat, "poses": poses})

        # Frames: the canvas through the window, then each sprite warped on top in order.
        frames = np.empty((T, H, W, 3), np.float32)
        covers = np.zeros((T, len(sprites), H, W), np.float32)  # each sprite's coverage per frame
        for t in range(T):
            to_frame = np.array([[1.0, 0.0, -(offsets[t, 0] - low[0])], [0.0, 1.0, -(offsets[t, 1] - low[1])]])
            image = cv2.warpAffine(background, to_frame, (W, H), flags=cv2.INTER_LINEAR,
                                   borderMode=cv2.BORDER_REFLECT)
            for k, sprite in enumerate(sprites):
                pose = np.concatenate([sprite["poses"][t], [[0, 0, 1]]])
                affine = (np.concatenate([to_frame, [[0, 0, 1]]]) @ pose)[:2]
                alpha = cv2.warpAffine(sprite["mask"], affine, (W, H), flags=cv2.INTER_LINEAR)
                colour = cv2.warpAffine(sprite["texture"], affine, (W, H), flags=cv2.INTER_LINEAR)
                image = image * (1 - alpha[..., None]) + colour * alpha[..., None]
                covers[t, k] = alpha
            frames[t] = image

        # Points at frame 0: on the background (anywhere in the frame) and inside sprites (their own pixels).
        n_background = N if not sprites else int(round(self.background_fraction * N))
        points_canvas = np.zeros((N, 2))
        owner = np.full(N, -1)  # -1: background, k: sprite k
        points_canvas[:n_background] = np.stack([rng.uniform(0, W - 1, n_background),
                                                 rng.uniform(0, H - 1, n_background)], 1) + offsets[0] - low
        if sprites and N > n_background:
            areas = np.array([s["mask"].sum() for s in sprites])
            owner[n_background:] = rng.choice(len(sprites), size=N - n_background, p=areas / areas.sum())
        local = np.zeros((N, 2))
        for i in range(n_background, N):
            sprite = sprites[owner[i]]
            inside = np.argwhere(sprite["mask"] > 0.5)  # (row, col)
            r, c = inside[int(rng.integers(len(inside)))]
            local[i] = (c, r)

        tracks = np.zeros((T, N, 2))
        visible = np.zeros((T, N), bool)
        for t in range(T):
            window = offsets[t] - low
            for i in range(N):
                if owner[i] < 0:
                    tracks[t, i] = points_canvas[i] - window
                else:
                    pose = sprites[owner[i]]["poses"][t]
                    tracks[t, i] = pose[:, :2] @ local[i] + pose[:, 2] - window
            x, y = tracks[t, :, 0], tracks[t, :, 1]
            inside = (x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1)
            xi, yi = np.clip(np.round(x).astype(int), 0, W - 1), np.clip(np.round(y).astype(int), 0, H - 1)
            above = np.zeros(N, bool)  # covered by a sprite stacked above the point's own surface
            for k in range(len(sprites)):
                covered = covers[t, k, yi, xi] > 0.5
                above |= covered & (owner < k)
            visible[t] = inside & ~above
        sample = _sample_of_seen_points(torch.from_numpy(frames).permute(0, 3, 1, 2).contiguous(), tracks, visible,
                                        f"sprites_{self.motion}_{seed}")
        if self.point_labels:
            textured = np.array([True if o < 0 else not sprites[o]["flat"] for o in owner])
            sample.update(on_background=torch.from_numpy(owner < 0), textured=torch.from_numpy(textured))
        return sample
