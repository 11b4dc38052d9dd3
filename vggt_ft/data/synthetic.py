"""Procedural synthetic scenes: textured spheres/ellipsoids and boxes ray-cast analytically in torch.

The embedded default data of vggt-ft (no downloads). Every scene is deterministic by its seed (a private
``torch.Generator``; the global RNG is never touched) and comes with exact ground truth: depth, ray depth,
point maps, cameras, fisheye distortion and 2D tracks with visibility.

World frame: z is up. Cameras follow the toolkit's conventions (OpenCV camera-from-world ``[R | t]``,
pixels ``(x, y)`` with integer values at pixel centres, principal point ``(W / 2, H / 2)`` as
:func:`vggt_ft.cameras.pose_encoding_to_extri_intri` builds it).

Rendering runs in float64 and returns float32 tensors.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix
from torch.utils.data import Dataset

from vggt_ft.cameras import (
    Equirectangular,
    KannalaBrandt,
    camera_model_id,
    camera_to_world,
    closed_form_inverse_se3,
    project_points,
    world_to_camera,
)

__all__ = ["SceneConfig", "SyntheticScenes", "render_scene"]

_MOTIONS = ("static", "rigid", "deform")
_CAMERAS = ("pinhole", "fisheye", "panorama")
_CAMERA_MODEL = {"pinhole": "pinhole", "fisheye": "kannala_brandt", "panorama": "equirectangular"}
_BACKGROUNDS = ("room", "white")
_EPS = 1e-9
_LIGHT = (0.35, 0.25, 1.0)  # fixed world-frame light direction (from above)
_ROOM_CENTER = (0.0, 0.0, 1.0)
_ROOM_HALF = (5.0, 5.0, 2.5)
_TRACK_DEPTH_TOL = 0.02  # relative tolerance of the occlusion depth test


@dataclass(frozen=True)
class SceneConfig:
    """What one synthetic scene looks like.

    Attributes:
        num_frames: ``S`` frames (>= 1).
        height, width: image size in pixels, multiples of 14.
        num_objects: primitives (spheres/ellipsoids and boxes) in the scene (>= 1).
        motion: ``"static"`` (only the camera moves), ``"rigid"`` (objects translate and rotate) or
            ``"deform"`` (rigid motion plus time-varying anisotropic radii / box extents).
        camera: ``"pinhole"``, ``"fisheye"`` (Kannala-Brandt, k1..k4 drawn per scene near the equidistant lens,
            kept monotone past the image circle) or ``"panorama"`` (equirectangular over the full sphere; give
            ``width = 2 * height``).
        background: ``"room"`` (a textured box around the scene: every ray hits something) or ``"white"``
            (objects on white, cameras on a sphere looking at the origin).
        num_tracks: ``N`` surface points tracked over the frames (>= 0).
        fov_deg: horizontal field of view in degrees (edge to edge through the principal point): in (0, 170) for
            pinhole cameras, (0, 2 * max_ray_deg] for fisheye ones; unused for panoramas.
        fov_deg_max: if set, each scene draws its field of view uniformly in ``[fov_deg, fov_deg_max]`` (from a
            generator of its own, so the rest of the scene is the one ``fov_deg`` alone gives).
        max_ray_deg: fisheye only: the image circle. Pixels whose ray is further than this from the optical axis
            see nothing (black, invalid), as on a circular fisheye lens; at most 135.
        camera_motion: how far the camera travels, as a share of its usual path (1: the arc and the small
            per-frame shake; 0: a camera that stands still, so only objects move; the scene's draws are the same
            for any value).
        texture_noise: standard deviation (albedo units, per colour channel) of a band-limited colour noise added
            to every surface: wavelengths of 0.12..0.5 world units on objects (3..13 pixels at the default
            112-pixel 60-degree view), 3x longer on the room's walls, attached to the surface (it moves and
            deforms with it). It gives every surface point a neighbourhood unlike its neighbours', which point
            tracking needs (the smooth checkers, stripes and waves alone leave whole regions that look the
            same). 0 (default): none, and the scene is exactly the one without this field; its draws come
            from a generator of its own.
        seed: seed of the scene's private generator.
    """

    num_frames: int = 4
    height: int = 112
    width: int = 112
    num_objects: int = 4
    motion: str = "static"
    camera: str = "pinhole"
    background: str = "room"
    num_tracks: int = 64
    fov_deg: float = 60.0
    fov_deg_max: float | None = None
    max_ray_deg: float = 120.0
    texture_noise: float = 0.0
    camera_motion: float = 1.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("height", "width"):
            value = getattr(self, name)
            if not isinstance(value, int) or value <= 0 or value % 14:
                raise ValueError(f"{name} must be a positive multiple of 14, got {value!r}")
        if self.num_frames < 1:
            raise ValueError(f"num_frames must be >= 1, got {self.num_frames}")
        if self.num_objects < 1:
            raise ValueError(f"num_objects must be >= 1, got {self.num_objects}")
        if self.num_tracks < 0:
            raise ValueError(f"num_tracks must be >= 0, got {self.num_tracks}")
        if self.motion not in _MOTIONS:
            raise ValueError(f"motion must be one of {_MOTIONS}, got {self.motion!r}")
        if self.camera not in _CAMERAS:
            raise ValueError(f"camera must be one of {_CAMERAS}, got {self.camera!r}")
        if self.background not in _BACKGROUNDS:
            raise ValueError(f"background must be one of {_BACKGROUNDS}, got {self.background!r}")
        if not 0.0 <= float(self.camera_motion) <= 1.0:
            raise ValueError(f"camera_motion must be in [0, 1] (a share of the usual camera path), got "
                             f"{self.camera_motion}")
        if not 0.0 <= float(self.texture_noise) <= 1.0:
            raise ValueError(f"texture_noise must be in [0, 1] (albedo units), got {self.texture_noise}")
        if not 0.0 < float(self.max_ray_deg) <= 135.0:
            raise ValueError(f"max_ray_deg must be in (0, 135], got {self.max_ray_deg}")
        widest = 2 * float(self.max_ray_deg) if self.camera == "fisheye" else 170.0
        for name in ("fov_deg", "fov_deg_max"):
            value = getattr(self, name)
            if value is None:
                continue
            inside = 0.0 < float(value) <= widest if self.camera == "fisheye" else 0.0 < float(value) < widest
            if not inside:
                raise ValueError(f"{name} must be in (0, {widest:g}{']' if self.camera == 'fisheye' else ')'} for a "
                                 f"{self.camera} camera, got {value}")
        if self.fov_deg_max is not None and self.fov_deg_max < self.fov_deg:
            raise ValueError(f"fov_deg_max ({self.fov_deg_max}) must be >= fov_deg ({self.fov_deg})")


# --------------------------------------------------------------------------------------------------------------
# Scene sampling
# --------------------------------------------------------------------------------------------------------------


def _uniform(gen: torch.Generator, shape, low: float, high: float) -> torch.Tensor:
    return low + (high - low) * torch.rand(shape, generator=gen, dtype=torch.float64)


def _unit(gen: torch.Generator, shape) -> torch.Tensor:
    v = torch.randn(*shape, 3, generator=gen, dtype=torch.float64)
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def _rodrigues(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``[..., 3, 3]`` of unit ``axis [..., 3]`` by ``angle [...]`` radians."""
    axis_angle = (axis * angle[..., None]).reshape(-1, 3)
    return axis_angle_to_rotation_matrix(axis_angle).reshape(*axis.shape[:-1], 3, 3)


def _look_at(position: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """OpenCV camera-from-world ``[S, 3, 4]`` for cameras at ``position [S, 3]`` looking at ``target [S, 3]`` (z up)."""
    forward = target - position
    forward = forward / forward.norm(dim=-1, keepdim=True)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=position.dtype).expand_as(forward)
    right = torch.linalg.cross(forward, up)
    right = right / right.norm(dim=-1, keepdim=True)
    down = torch.linalg.cross(forward, right)
    world_from_cam = torch.cat([torch.stack([right, down, forward], dim=-1), position[..., None]], dim=-1)
    return closed_form_inverse_se3(world_from_cam)


def _sample_cameras(cfg: SceneConfig, gen: torch.Generator, times: torch.Tensor) -> torch.Tensor:
    """Smooth orbit/arc trajectory looking at the scene centre: extrinsics ``[S, 3, 4]``."""
    S = times.shape[0]
    radius = _uniform(gen, (), 3.0, 3.6)
    az0 = _uniform(gen, (), 0.0, 2 * math.pi)
    sign = 1.0 if torch.rand((), generator=gen).item() < 0.5 else -1.0
    travel = float(cfg.camera_motion)  # scales what moves, after the draws: the scene is the same otherwise
    if cfg.background == "room":
        arc = sign * _uniform(gen, (), 0.35, 0.8)
        height = _uniform(gen, (), 0.3, 1.2)
        az = az0 + travel * arc * times
        position = torch.stack([radius * torch.cos(az), radius * torch.sin(az), height.expand(S)], dim=-1)
        shake = 0.02 * torch.randn(S, 3, generator=gen, dtype=torch.float64)
        position = position + travel * shake  # x 1.0 is exact: the default scene is unchanged
        target = 0.05 * torch.randn(3, generator=gen, dtype=torch.float64) * torch.tensor([1.0, 1.0, 0.5])
        aim = 0.01 * torch.randn(S, 3, generator=gen, dtype=torch.float64)
        target = target + travel * aim
    else:  # cameras on a sphere looking at the origin
        arc = sign * _uniform(gen, (), 0.6, 1.5)
        el0, el1 = _uniform(gen, (2,), 0.15, 0.8).unbind()
        az = az0 + travel * arc * times
        el = el0 + travel * (el1 - el0) * times
        position = radius * torch.stack(
            [torch.cos(el) * torch.cos(az), torch.cos(el) * torch.sin(az), torch.sin(el)], dim=-1
        )
        target = torch.zeros(S, 3, dtype=torch.float64)
    return _look_at(position, target.expand(S, 3))


def _scene_fov_deg(cfg: SceneConfig) -> float:
    if cfg.fov_deg_max is None:
        return float(cfg.fov_deg)
    # A generator of its own: drawing from the scene's would change every later draw of the scene.
    gen = torch.Generator().manual_seed(int(cfg.seed) * 7919 + 104729)
    return float(_uniform(gen, (), float(cfg.fov_deg), float(cfg.fov_deg_max)))


def _sample_intrinsics(cfg: SceneConfig, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Intrinsics ``[3, 3]`` (square pixels, principal point ``(W / 2, H / 2)``) and k1..k4 ``[4]``.

    Panoramas get the angular intrinsics of the equirectangular grid (``fx = fy = W / (2 pi)`` pixels per radian,
    centre ``(W / 2, H / 2)``), which no computation reads but a reader of the data can.
    """
    half_fov = math.radians(_scene_fov_deg(cfg)) / 2
    # Drawn for every camera kind so a seed gives the same scene through any camera.
    dist = torch.cat([_uniform(gen, (1,), -0.05, 0.05), _uniform(gen, (1,), -0.01, 0.01),
                      _uniform(gen, (1,), -0.002, 0.002), _uniform(gen, (1,), -0.0005, 0.0005)])
    if cfg.camera == "fisheye":
        # The lens must stay one-to-one past the image circle: shrink the drawn coefficients towards the
        # equidistant lens (k = 0, monotone up to 180 degrees) until it is.
        circle = math.radians(cfg.max_ray_deg) + 0.05
        for _ in range(30):
            if float(KannalaBrandt(torch.cat([torch.ones(4, dtype=torch.float64), dist])).max_angle()) >= circle:
                break
            dist = dist / 2
        focal = (cfg.width / 2) / KannalaBrandt.distort(torch.tensor(half_fov, dtype=torch.float64), dist)
    elif cfg.camera == "panorama":
        dist = torch.zeros(4, dtype=torch.float64)
        focal = torch.tensor(cfg.width / (2 * math.pi), dtype=torch.float64)
    else:
        dist = torch.zeros(4, dtype=torch.float64)
        focal = torch.tensor((cfg.width / 2) / math.tan(half_fov), dtype=torch.float64)
    K = torch.zeros(3, 3, dtype=torch.float64)
    K[0, 0] = K[1, 1] = focal
    K[0, 2], K[1, 2], K[2, 2] = cfg.width / 2, cfg.height / 2, 1.0
    return K, dist


@dataclass
class _Entities:
    """Per-frame poses of E entities (objects, then the room if any): world-from-object ``R [S, E, 3, 3]``,
    centre ``c [S, E, 3]``, half-size / radii ``scale [S, E, 3]``; ``is_box [E]``; ``is_room [E]``; textures."""

    R: torch.Tensor
    c: torch.Tensor
    scale: torch.Tensor
    is_box: torch.Tensor
    is_room: torch.Tensor
    tex: dict


def _sample_entities(cfg: SceneConfig, gen: torch.Generator, times: torch.Tensor) -> _Entities:
    S, M = times.shape[0], cfg.num_objects
    spread = 1.0 if cfg.background == "room" else 0.7
    r_xy = spread * torch.sqrt(torch.rand(M, generator=gen, dtype=torch.float64))
    ang = _uniform(gen, (M,), 0.0, 2 * math.pi)
    centre0 = torch.stack([r_xy * torch.cos(ang), r_xy * torch.sin(ang), _uniform(gen, (M,), -0.4, 0.4)], dim=-1)
    is_box = torch.rand(M, generator=gen) < 0.5
    sphere_size = _uniform(gen, (M, 1), 0.3, 0.55) * _uniform(gen, (M, 3), 0.85, 1.15)
    box_size = _uniform(gen, (M, 3), 0.2, 0.45)
    size0 = torch.where(is_box[:, None], box_size, sphere_size)
    R0 = _rodrigues(_unit(gen, (M,)), _uniform(gen, (M,), 0.0, 2 * math.pi))

    # Motion parameters are always drawn so that the static scene of a seed is the same scene, frozen.
    velocity = _unit(gen, (M,)) * _uniform(gen, (M, 1), 0.15, 0.4)
    spin_axis = _unit(gen, (M,))
    spin = _uniform(gen, (M,), 0.3, 1.2) * torch.where(torch.rand(M, generator=gen) < 0.5, -1.0, 1.0)
    amp = _uniform(gen, (M, 3), 0.1, 0.3)
    freq = _uniform(gen, (M, 3), 0.5, 1.5)
    phase = _uniform(gen, (M, 3), 0.0, 2 * math.pi)

    t = times[:, None]  # [S, 1]
    if cfg.motion == "static":
        centre = centre0.expand(S, M, 3)
        R = R0.expand(S, M, 3, 3)
    else:
        centre = centre0 + velocity * t[..., None]
        R = R0 @ _rodrigues(spin_axis.expand(S, M, 3), spin * t)
    if cfg.motion == "deform":
        size = size0 * (1 + amp * torch.sin(2 * math.pi * freq * t[..., None] + phase))
    else:
        size = size0.expand(S, M, 3)

    is_room = torch.zeros(M, dtype=torch.bool)
    if cfg.background == "room":
        eye = torch.eye(3, dtype=torch.float64).expand(S, 1, 3, 3)
        R = torch.cat([R, eye], dim=1)
        centre = torch.cat([centre, torch.tensor(_ROOM_CENTER, dtype=torch.float64).expand(S, 1, 3)], dim=1)
        size = torch.cat([size, torch.tensor(_ROOM_HALF, dtype=torch.float64).expand(S, 1, 3)], dim=1)
        is_box = torch.cat([is_box, torch.tensor([True])])
        is_room = torch.cat([is_room, torch.tensor([True])])
    E = is_box.shape[0]

    # Textures, a function of the entity's canonical (object-frame, size-normalised) surface coordinates.
    K = 4
    tex_freq = torch.where(is_room, _uniform(gen, (E,), 4.0, 7.0), _uniform(gen, (E,), 1.5, 3.5))
    tex = {
        "kind": torch.randint(0, 3, (E,), generator=gen),  # 0 checker, 1 stripes, 2 sinusoid mixture
        "freq": tex_freq,
        "offset": _uniform(gen, (E, 3), 0.0, 1.0),
        "c0": _uniform(gen, (E, 3), 0.05, 0.95),
        "c1": _uniform(gen, (E, 3), 0.05, 0.95),
        "dir": _unit(gen, (E,)),
        "phase": _uniform(gen, (E,), 0.0, 2 * math.pi),
        "waves": _unit(gen, (E, K)) * (math.pi * tex_freq[:, None, None] * _uniform(gen, (E, K, 1), 0.5, 1.5)),
        "wave_phase": _uniform(gen, (E, K), 0.0, 2 * math.pi),
    }
    if cfg.texture_noise > 0:
        tex.update(_noise_waves(cfg, size[0], is_room))
    return _Entities(R=R.contiguous(), c=centre.contiguous(), scale=size.contiguous(), is_box=is_box,
                     is_room=is_room, tex=tex)


_NOISE_WAVES = 8  # plane waves per colour channel
_NOISE_WAVELENGTH = (0.12, 0.5)  # world units, on objects
_NOISE_ROOM_SCALE = 3.0  # the room's walls are 2-3x further away than the objects: the same size in pixels


def _noise_waves(cfg: SceneConfig, rest_size: torch.Tensor, is_room: torch.Tensor) -> dict:
    """The random plane waves of ``texture_noise`` for ``E`` entities of rest half-sizes ``rest_size [E, 3]``.

    Each colour channel is a sum of ``_NOISE_WAVES`` plane waves in the entity's metric frame (canonical
    coordinates times the rest size, so a deforming surface carries its texture), log-uniform wavelengths,
    random directions and phases: band-limited noise of unit variance. The room's waves are longer, so that
    its far walls do not alias (one ray per pixel).
    """
    # A generator of its own: drawing from the scene's would change every later draw of the scene.
    gen = torch.Generator().manual_seed(int(cfg.seed) * 15485863 + 32452843)
    E, K = rest_size.shape[0], _NOISE_WAVES
    lo, hi = (math.log(v) for v in _NOISE_WAVELENGTH)
    wavelength = torch.exp(_uniform(gen, (E, 3, K, 1), lo, hi))
    wavelength = wavelength * torch.where(is_room, _NOISE_ROOM_SCALE, 1.0).to(wavelength)[:, None, None, None]
    return {"noise_waves": _unit(gen, (E, 3, K)) * (2 * math.pi / wavelength),  # [E, 3, K, 3] rad per world unit
            "noise_phase": _uniform(gen, (E, 3, K), 0.0, 2 * math.pi),
            "noise_rest_size": rest_size.clone(),
            "noise_std": torch.full((E,), float(cfg.texture_noise), dtype=torch.float64)}


# --------------------------------------------------------------------------------------------------------------
# Ray casting and shading
# --------------------------------------------------------------------------------------------------------------


def _cast(origin: torch.Tensor, dirs: torch.Tensor, R: torch.Tensor, c: torch.Tensor, scale: torch.Tensor,
          is_box: torch.Tensor, is_room: torch.Tensor):
    """Intersect ``P`` rays (``origin [3]``, unit ``dirs [P, 3]``, world) with ``E`` entities of one frame.

    Returns hit distance ``t [P]`` (inf on a miss), entity index ``idx [P]`` (-1 on a miss), canonical surface
    coordinates ``q [P, 3]`` and unit world normals ``n [P, 3]`` facing the ray.
    """
    P = dirs.shape[0]
    o_obj = ((origin - c)[:, None, :] @ R).squeeze(1)  # [E, 3] = R^T (o - c)
    d_obj = dirs[None] @ R  # [E, P, 3]
    on = o_obj / scale  # canonical (unit sphere / unit cube) coordinates
    dn = d_obj / scale[:, None, :]
    # Ellipsoids: |on + t dn|^2 = 1.
    a = (dn * dn).sum(-1)
    b = (on[:, None, :] * dn).sum(-1)
    cc = (on * on).sum(-1)[:, None] - 1
    disc = b * b - a * cc
    t_sphere = (-b - torch.sqrt(disc.clamp_min(0))) / a
    hit_sphere = (disc > 0) & (t_sphere > _EPS)
    # Boxes: slabs of the unit cube; the room is seen from inside (exit distance).
    dn_safe = torch.where(dn.abs() < 1e-12, torch.full_like(dn, 1e-12), dn)
    t1 = (-1 - on[:, None, :]) / dn_safe
    t2 = (1 - on[:, None, :]) / dn_safe
    t_near = torch.minimum(t1, t2).amax(-1)
    t_far = torch.maximum(t1, t2).amin(-1)
    hit_box = (t_near <= t_far) & (t_near > _EPS)
    hit_room = t_far > _EPS
    room, box = is_room[:, None], is_box[:, None]
    t_all = torch.where(room, t_far, torch.where(box, t_near, t_sphere))
    hit = torch.where(room, hit_room, torch.where(box, hit_box, hit_sphere))
    t_all = torch.where(hit, t_all, torch.full_like(t_all, math.inf))
    t, idx = t_all.min(dim=0)  # [P]
    miss = ~torch.isfinite(t)
    idx = torch.where(miss, torch.full_like(idx, -1), idx)

    sel = idx.clamp_min(0)
    pix = torch.arange(P)
    t_safe = torch.where(miss, torch.zeros_like(t), t)
    q = on[sel] + t_safe[:, None] * dn[sel, pix]
    # Canonical-space gradient: q for ellipsoids, the face's axis for boxes; object-frame normal = grad / scale.
    axis = q.abs().argmax(-1)
    face = torch.nn.functional.one_hot(axis, 3).to(q.dtype) * torch.sign(q)
    grad = torch.where(is_box[sel][:, None], face, q)
    n = (R[sel] @ (grad / scale[sel])[..., None]).squeeze(-1)
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    n = torch.where(is_room[sel][:, None], -n, n)  # the room's surfaces face inwards
    return t, idx, q, n


def _texture(q: torch.Tensor, idx: torch.Tensor, tex: dict) -> torch.Tensor:
    """Albedo ``[P, 3]`` at canonical coordinates ``q [P, 3]`` of entities ``idx [P]`` (>= 0)."""
    g = {k: v[idx] for k, v in tex.items()}
    checker = torch.remainder(torch.floor(q * g["freq"][:, None] + g["offset"]).sum(-1), 2.0)
    stripes = 0.5 + 0.5 * torch.sin(math.pi * g["freq"] * (q * g["dir"]).sum(-1) + g["phase"])
    waves = torch.sin((g["waves"] @ q[..., None]).squeeze(-1) + g["wave_phase"]).mean(-1)
    mixture = (0.5 + 0.8 * waves).clamp(0.0, 1.0)
    kind = g["kind"]
    pattern = torch.where(kind == 0, checker, torch.where(kind == 1, stripes, mixture))
    albedo = g["c0"] + (g["c1"] - g["c0"]) * pattern[:, None]
    if "noise_waves" in g:
        x = q * g["noise_rest_size"]  # [P, 3] metric surface coordinates at rest
        phase = (g["noise_waves"] @ x[:, None, :, None]).squeeze(-1) + g["noise_phase"]  # [P, 3, K]
        noise = torch.sin(phase).sum(-1) * math.sqrt(2.0 / phase.shape[-1])  # unit variance per channel
        albedo = (albedo + g["noise_std"][:, None] * noise).clamp(0.0, 1.0)
    return albedo


# --------------------------------------------------------------------------------------------------------------
# Public entry points
# --------------------------------------------------------------------------------------------------------------


def _lens(cfg: SceneConfig, K: torch.Tensor, dist: torch.Tensor):
    """The scene's wide-angle camera model, or None for a pinhole camera (rendered with the pinhole formula)."""
    if cfg.camera == "fisheye":
        return KannalaBrandt.from_matrix(K, dist)
    if cfg.camera == "panorama":
        return Equirectangular(cfg.width, cfg.height, dtype=K.dtype)
    return None


def _within_circle(cfg: SceneConfig, directions: torch.Tensor) -> torch.Tensor:
    """Whether camera-frame directions ``[..., 3]`` lie inside the fisheye's image circle (``max_ray_deg``)."""
    angle = torch.atan2(directions[..., :2].norm(dim=-1), directions[..., 2])
    return angle <= math.radians(cfg.max_ray_deg)


def render_scene(cfg: SceneConfig) -> dict[str, torch.Tensor]:
    """Render one scene.

    Returns a dict of float32 tensors (``S`` frames, ``N`` tracks) unless noted:

    - ``images [S, 3, H, W]`` in [0, 1] (Lambertian shading of procedural textures; exactly 1.0 on white background);
    - ``depth [S, H, W]`` camera z, ``ray_depth [S, H, W]`` distance along the ray (both 0 where invalid);
    - ``world_points [S, H, W, 3]``, ``cam_points [S, H, W, 3]`` (0 where invalid);
    - ``valid [S, H, W]`` bool: the pixel's ray hit a surface (fisheye: and lies inside the image circle, outside
      which images are black);
    - ``extrinsics [S, 3, 4]`` OpenCV camera-from-world, ``intrinsics [S, 3, 3]`` pixels,
      ``distortion [S, 4]`` Kannala-Brandt k1..k4 (zeros for pinhole and panorama),
      ``camera_model [S]`` int64 index into :data:`vggt_ft.cameras.CAMERA_MODELS`;
    - ``dynamic_mask [S, H, W]`` bool: the pixel sees an object of a moving scene (``rigid`` / ``deform``), the
      room and everything of a ``static`` scene being static; ``motion [S, H, W]`` the largest distance, over all
      frames, of the pixel's surface point from where it is at this frame (world units, 0 for static surfaces);
    - ``tracks [S, N, 2]`` pixels ``(x, y)`` of surface points attached to objects / the room (meaningless where the
      point is behind the camera), ``track_visibility [S, N]`` bool (in the image, in front of the camera and
      passing a depth test against the rendered depth at the nearest pixel, 2 % relative tolerance),
      ``track_points_world [S, N, 3]``.
    """
    gen = torch.Generator().manual_seed(int(cfg.seed))
    S, H, W, N = cfg.num_frames, cfg.height, cfg.width, cfg.num_tracks
    f64 = torch.float64
    times = torch.linspace(0.0, 1.0, S, dtype=f64) if S > 1 else torch.zeros(1, dtype=f64)
    K, dist = _sample_intrinsics(cfg, gen)
    extrinsics = _sample_cameras(cfg, gen, times)
    ent = _sample_entities(cfg, gen, times)
    E = ent.is_box.shape[0]

    # Tracks: an owner entity and canonical surface coordinates (unit sphere / unit cube surface).
    if cfg.background == "room":
        owner = torch.where(torch.rand(N, generator=gen) < 0.3, torch.full((N,), E - 1),
                            torch.randint(0, cfg.num_objects, (N,), generator=gen))
    else:
        owner = torch.randint(0, cfg.num_objects, (N,), generator=gen)
    on_sphere = _unit(gen, (N,))
    on_cube = _uniform(gen, (N, 3), -1.0, 1.0)
    face_axis = torch.randint(0, 3, (N,), generator=gen)
    face_sign = torch.where(torch.rand(N, generator=gen) < 0.5, -1.0, 1.0).to(f64)
    on_cube = torch.where(torch.nn.functional.one_hot(face_axis, 3).bool(), face_sign[:, None], on_cube)
    canon = torch.where(ent.is_box[owner][:, None], on_cube, on_sphere)
    local = ent.scale[:, owner] * canon  # [S, N, 3]
    track_world = ent.c[:, owner] + (ent.R[:, owner] @ local[..., None]).squeeze(-1)

    # Per-pixel camera-frame unit rays (the same intrinsics for every frame).
    ys, xs = torch.meshgrid(torch.arange(H, dtype=f64), torch.arange(W, dtype=f64), indexing="ij")
    pixels = torch.stack([xs, ys], dim=-1).reshape(-1, 2)
    lens = _lens(cfg, K, dist)
    if lens is None:
        rays_cam = torch.stack([(pixels[:, 0] - K[0, 2]) / K[0, 0], (pixels[:, 1] - K[1, 2]) / K[1, 1],
                                torch.ones(H * W, dtype=f64)], dim=-1)
        rays_cam = rays_cam / rays_cam.norm(dim=-1, keepdim=True)
        in_circle = torch.ones(H * W, dtype=torch.bool)
    else:
        rays_cam, in_circle = lens.unproject(pixels, return_valid=True)
        if cfg.camera == "fisheye":
            in_circle &= _within_circle(cfg, rays_cam)
        # Pixels outside the image circle see nothing; cast them along the axis and mask them afterwards.
        rays_cam = torch.where(in_circle[:, None], rays_cam, torch.tensor([0.0, 0.0, 1.0], dtype=f64))

    world_from_cam = closed_form_inverse_se3(extrinsics)
    light = torch.tensor(_LIGHT, dtype=f64)
    light = light / light.norm()
    images, ray_depths, valids, dynamic, motion = [], [], [], [], []
    for s in range(S):
        origin = world_from_cam[s, :, 3]
        dirs = rays_cam @ world_from_cam[s, :, :3].T
        t, idx, q, n = _cast(origin, dirs, ent.R[s], ent.c[s], ent.scale[s], ent.is_box, ent.is_room)
        valid = (idx >= 0) & in_circle
        albedo = _texture(q, idx.clamp_min(0), ent.tex)
        ambient = torch.where(ent.is_room[idx.clamp_min(0)], 0.55, 0.35)[:, None]
        shade = ambient + (1 - ambient) * (n @ light).clamp_min(0)[:, None]
        rgb = torch.where(valid[:, None], (albedo * shade).clamp(0.0, 1.0), torch.ones_like(albedo))
        rgb = torch.where(in_circle[:, None], rgb, torch.zeros_like(rgb))  # black outside the image circle
        images.append(rgb.T.reshape(3, H, W))
        ray_depths.append(torch.where(valid, t, torch.zeros_like(t)).reshape(H, W))
        valids.append(valid.reshape(H, W))
        # What moves: pixels on an object of a moving scene; how far: the largest distance the pixel's surface point
        # (fixed canonical coordinates on its entity) is from where it is now, over all frames.
        e = idx.clamp_min(0)
        on_object = valid & ~ent.is_room[e]
        dynamic.append((on_object & (cfg.motion != "static")).reshape(H, W))
        if cfg.motion == "static":
            motion.append(torch.zeros(H, W, dtype=f64))
            continue
        local = ent.scale[:, e] * q  # [S, P, 3] the point in its entity's frame, at every frame
        trajectory = ent.c[:, e] + (ent.R[:, e] @ local[..., None]).squeeze(-1)
        moved = (trajectory - trajectory[s]).norm(dim=-1).amax(0)
        motion.append(torch.where(on_object, moved, torch.zeros_like(moved)).reshape(H, W))
    images = torch.stack(images)
    ray_depth = torch.stack(ray_depths)
    valid = torch.stack(valids)
    cam_points = ray_depth[..., None] * rays_cam.reshape(H, W, 3)
    depth = cam_points[..., 2]
    world_points = camera_to_world(cam_points, extrinsics)
    world_points = torch.where(valid[..., None], world_points, torch.zeros_like(world_points))

    intrinsics = K.expand(S, 3, 3)
    distortion = dist.expand(S, 4)
    if lens is None:
        tracks, track_depth = project_points(track_world, extrinsics, intrinsics)
        in_view, sampled_depth = track_depth > _EPS, depth
    else:
        # Wide-angle views test occlusion on range: z-depth is negative past 90 degrees.
        track_cam = world_to_camera(track_world, extrinsics)
        tracks, in_view = lens.project(track_cam, return_valid=True)
        if cfg.camera == "fisheye":
            in_view &= _within_circle(cfg, track_cam)
        track_depth, sampled_depth = track_cam.norm(dim=-1), ray_depth
    x, y = tracks.unbind(-1)
    inside = (x > -0.5) & (x < W - 0.5) & (y > -0.5) & (y < H - 0.5) & in_view
    xi = torch.round(x).clamp(0, W - 1).long()
    yi = torch.round(y).clamp(0, H - 1).long()
    frame = torch.arange(S)[:, None].expand_as(xi)
    sampled = sampled_depth[frame, yi, xi]
    visible = inside & valid[frame, yi, xi] & ((sampled - track_depth).abs() <= _TRACK_DEPTH_TOL * track_depth.abs())

    f32 = torch.float32
    return {
        "images": images.to(f32).contiguous(),
        "depth": depth.to(f32).contiguous(),
        "ray_depth": ray_depth.to(f32).contiguous(),
        "world_points": world_points.to(f32).contiguous(),
        "cam_points": cam_points.to(f32).contiguous(),
        "valid": valid.contiguous(),
        "extrinsics": extrinsics.to(f32).contiguous(),
        "intrinsics": intrinsics.to(f32).contiguous(),
        "distortion": distortion.to(f32).contiguous(),
        "dynamic_mask": torch.stack(dynamic).contiguous(),
        "motion": torch.stack(motion).to(f32).contiguous(),
        "camera_model": torch.full((S,), camera_model_id(_CAMERA_MODEL[cfg.camera]), dtype=torch.int64),
        "tracks": tracks.to(f32).contiguous(),
        "track_visibility": visible.contiguous(),
        "track_points_world": track_world.to(f32).contiguous(),
    }


class SyntheticScenes(Dataset):
    """``num_scenes`` procedural scenes; scene ``i`` is ``render_scene(replace(cfg_template, seed=seed + i))``.

    Items are rendered on demand, so any worker can re-create any scene deterministically.
    """

    takes_frame_count = True  # items may be (index, num_frames): see SceneDataModule

    def __init__(self, num_scenes: int, cfg_template: SceneConfig | None = None, seed: int = 0) -> None:
        if num_scenes < 0:
            raise ValueError(f"num_scenes must be >= 0, got {num_scenes}")
        self.num_scenes = int(num_scenes)
        self.cfg_template = cfg_template if cfg_template is not None else SceneConfig()
        self.seed = int(seed)

    def __len__(self) -> int:
        return self.num_scenes

    def config(self, index: int) -> SceneConfig:
        """The :class:`SceneConfig` of scene ``index`` (negative indices count from the end)."""
        if index < 0:
            index += self.num_scenes
        if not 0 <= index < self.num_scenes:
            raise IndexError(f"scene index {index} out of range for {self.num_scenes} scenes")
        return dataclasses.replace(self.cfg_template, seed=self.seed + index)

    def __getitem__(self, index: int | tuple[int, int]) -> dict[str, torch.Tensor]:
        """Scene ``index``, or ``(index, num_frames)`` as :class:`~vggt_ft.data.batching.FrameBudgetBatchSampler`
        asks: that seed rendered with ``num_frames`` frames (deterministic, but the frame count is part of the
        scene's draw, so the objects differ from those of the template's frame count)."""
        if isinstance(index, (tuple, list)):
            index, num_frames = index
            return render_scene(dataclasses.replace(self.config(int(index)), num_frames=int(num_frames)))
        return render_scene(self.config(index))
