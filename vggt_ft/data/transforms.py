"""Resizing and cropping one view (image, depth, validity) while keeping its intrinsics consistent.

Pixel convention (as everywhere in vggt-ft): integer coordinates are pixel centres, so a ``W`` pixel wide image
spans ``[-0.5, W - 0.5]`` in x. Resizing by ``s`` maps a pixel centre ``x`` to ``(x + 0.5) s - 0.5`` (which is also
how ``cv2.resize`` samples), and cropping at column ``x0`` maps ``x`` to ``x - x0``.

Images are torch tensors ``[3, H, W]`` float in [0, 1]; depth ``[H, W]`` float (0 = unknown); valid ``[H, W]`` bool;
intrinsics ``[3, 3]`` in pixels. Images are resized with ``cv2.INTER_AREA`` when shrinking (it antialiases) and
``cv2.INTER_CUBIC`` when enlarging (clamped back to [0, 1], cubic overshoots). Depth and validity use exact
nearest-neighbour sampling, so no depth is ever interpolated across an edge.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np
import torch

from ..cameras import CAMERA_MODELS, KannalaBrandt, Pinhole, camera_to_world, depth_to_camera_points

__all__ = [
    "REFERENCE_ASPECT_RANGE", "camera_views_to_scene", "crop_to_centre_principal_point", "reference_target_hw",
    "resize_crop", "resize_nearest", "sample_frames", "scene_item", "splat_depth", "views_to_scene",
]

# The reference trainer samples the short/long side ratio from this range (training/config/default_dataset.yaml).
REFERENCE_ASPECT_RANGE = (0.33, 1.0)

View = tuple[torch.Tensor, torch.Tensor, "torch.Tensor | None", "torch.Tensor | None"]


def _check_view(image: torch.Tensor, intrinsics: torch.Tensor, depth, valid) -> tuple[int, int]:
    if not isinstance(image, torch.Tensor) or image.ndim != 3 or image.shape[0] != 3:
        got = list(image.shape) if isinstance(image, torch.Tensor) else type(image).__name__
        raise ValueError(f"image must be a float tensor [3, H, W], got {got}")
    h, w = image.shape[1:]
    if tuple(intrinsics.shape) != (3, 3):
        raise ValueError(f"intrinsics must have shape [3, 3], got {list(intrinsics.shape)}")
    for name, value in (("depth", depth), ("valid", valid)):
        if value is not None and tuple(value.shape) != (h, w):
            raise ValueError(f"{name} must have shape [{h}, {w}] to match the image, got {list(value.shape)}")
    return h, w


def _out_hw(out_hw: Sequence[int]) -> tuple[int, int]:
    if len(out_hw) != 2 or min(out_hw) <= 0:
        raise ValueError(f"out_hw must be a positive (height, width), got {tuple(out_hw)}")
    return int(out_hw[0]), int(out_hw[1])


def _resize_image(image: torch.Tensor, new_h: int, new_w: int) -> torch.Tensor:
    h, w = image.shape[1:]
    if (new_h, new_w) == (h, w):
        return image
    array = image.permute(1, 2, 0).contiguous().numpy().astype(np.float32, copy=False)
    shrinking = new_h <= h and new_w <= w
    interpolation = cv2.INTER_AREA if shrinking else cv2.INTER_CUBIC
    resized = cv2.resize(array, (new_w, new_h), interpolation=interpolation)
    return torch.from_numpy(resized).permute(2, 0, 1).clamp_(0.0, 1.0).to(image.dtype).contiguous()


def _nearest_index(old: int, new: int) -> torch.Tensor:
    """Source index of each destination pixel: the source pixel containing the destination pixel's centre.

    Written out because ``cv2.INTER_NEAREST`` uses ``floor(x * old / new)``, half a pixel off the centre mapping.
    """
    centres = (torch.arange(new, dtype=torch.float64) + 0.5) * (old / new)
    return centres.floor().long().clamp_(0, old - 1)


def _resize_nearest(grid: torch.Tensor | None, new_h: int, new_w: int) -> torch.Tensor | None:
    if grid is None or tuple(grid.shape) == (new_h, new_w):
        return grid
    rows, cols = _nearest_index(grid.shape[0], new_h), _nearest_index(grid.shape[1], new_w)
    return grid[rows[:, None], cols[None, :]].contiguous()


def resize_nearest(grid: torch.Tensor, out_hw: Sequence[int]) -> torch.Tensor:
    """Resize an ``[H, W]`` map (depth, mask) to ``out_hw`` by exact nearest-neighbour sampling: each output pixel
    takes the input pixel that contains its centre."""
    return _resize_nearest(grid, *_out_hw(out_hw))


def _scale_intrinsics(intrinsics: torch.Tensor, sx: float, sy: float) -> torch.Tensor:
    k = intrinsics.clone()
    k[0, 0], k[0, 1], k[1, 1] = k[0, 0] * sx, k[0, 1] * sx, k[1, 1] * sy
    k[0, 2] = (k[0, 2] + 0.5) * sx - 0.5
    k[1, 2] = (k[1, 2] + 0.5) * sy - 0.5
    return k


def _resize(image, intrinsics, depth, valid, new_h: int, new_w: int) -> View:
    h, w = image.shape[1:]
    # Per-axis scales of the integer output size, exactly what cv2.resize applies.
    k = _scale_intrinsics(intrinsics, new_w / w, new_h / h)
    return (_resize_image(image, new_h, new_w), k, _resize_nearest(depth, new_h, new_w),
            _resize_nearest(valid, new_h, new_w))


def _crop(image, intrinsics, depth, valid, top: int, left: int, out_h: int, out_w: int) -> View:
    k = intrinsics.clone()
    k[0, 2] -= left
    k[1, 2] -= top
    rows, cols = slice(top, top + out_h), slice(left, left + out_w)
    crop = lambda x: None if x is None else x[..., rows, cols].contiguous()  # noqa: E731
    return crop(image), k, crop(depth), crop(valid)


def _cover_size(h: int, w: int, out_h: int, out_w: int) -> tuple[int, int]:
    """The smallest aspect-preserving size (rounded to integers) at least ``out_h x out_w``."""
    scale = max(out_h / h, out_w / w)
    return max(out_h, round(h * scale)), max(out_w, round(w * scale))


def resize_crop(
    image: torch.Tensor,
    intrinsics: torch.Tensor,
    out_hw: Sequence[int],
    *,
    depth: torch.Tensor | None = None,
    valid: torch.Tensor | None = None,
) -> View:
    """Scale a view so it covers ``out_hw`` (aspect ratio kept), then centre-crop it to exactly ``out_hw``.

    Args:
        image: ``[3, H, W]`` float in [0, 1].
        intrinsics: ``[3, 3]`` pixels.
        out_hw: ``(H', W')`` output size in pixels.
        depth: optional ``[H, W]`` depth (0 = unknown), resized nearest-neighbour.
        valid: optional ``[H, W]`` bool, resized nearest-neighbour.

    Returns:
        ``(image [3, H', W'], intrinsics [3, 3], depth [H', W'] or None, valid [H', W'] or None)``. Where ``depth``
        is given and ``valid`` is not, ``valid`` is returned as ``depth > 0``.
    """
    h, w = _check_view(image, intrinsics, depth, valid)
    out_h, out_w = _out_hw(out_hw)
    if valid is None and depth is not None:
        valid = depth > 0
    new_h, new_w = _cover_size(h, w, out_h, out_w)
    view = _resize(image, intrinsics.to(torch.float64), depth, valid, new_h, new_w)
    image, k, depth, valid = _crop(*view, (new_h - out_h) // 2, (new_w - out_w) // 2, out_h, out_w)
    return image, k.to(intrinsics.dtype), depth, valid


def reference_target_hw(
    h: int,
    w: int,
    long_side: int = 518,
    patch: int = 14,
    aspect_range: Sequence[float] = REFERENCE_ASPECT_RANGE,
) -> tuple[int, int]:
    """Output size for an ``h x w`` image under the reference trainer's size rule.

    The reference makes the long side ``long_side`` and the short side ``int(long_side * aspect)`` floored to a
    multiple of ``patch``, with ``aspect`` (short / long) in ``aspect_range`` (it samples the aspect per batch and
    always outputs landscape). Here ``aspect`` is the image's own short / long ratio clamped into ``aspect_range``
    and the image's orientation is kept. Both returned sides are positive multiples of ``patch``.
    """
    if h <= 0 or w <= 0:
        raise ValueError(f"image size must be positive, got h={h}, w={w}")
    if long_side <= 0 or long_side % patch:
        raise ValueError(f"long_side must be a positive multiple of patch={patch}, got {long_side}")
    low, high = float(aspect_range[0]), float(aspect_range[1])
    if not 0 < low <= high <= 1:
        raise ValueError(f"aspect_range must satisfy 0 < min <= max <= 1, got {tuple(aspect_range)}")
    aspect = min(max(min(h, w) / max(h, w), low), high)
    short = max(patch, int(long_side * aspect) // patch * patch)
    return (long_side, short) if h > w else (short, long_side)


def _window_around(centre: float, size: int) -> tuple[int, int]:
    """``(start, length)`` of the largest pixel window of ``[0, size)`` whose midpoint (``start + length / 2``, the
    VGGT principal-point convention) is within half a pixel of ``centre``."""
    # A length fits when the starts that put its midpoint within half a pixel, [centre - length / 2 - 0.5,
    # centre - length / 2 + 0.5] (an integer among them), meet [0, size - length]: when length <= 2 * half + 1.
    half = min(centre, size - centre)
    if not half >= 0:
        raise ValueError(f"principal point {centre:.2f} lies outside the image (size {size})")
    length = min(size, math.floor(2 * half + 1))
    start = min(max(round(centre - length / 2), 0), size - length)
    return start, length


def crop_to_centre_principal_point(
    image: torch.Tensor,
    intrinsics: torch.Tensor,
    out_hw: Sequence[int],
    *,
    depth: torch.Tensor | None = None,
    valid: torch.Tensor | None = None,
) -> View:
    """The reference trainer's crop-around-principal-point + resize: the output has its principal point near the
    image centre ``(W' / 2, H' / 2)``, as VGGT's decoded cameras assume.

    Steps (as the reference's ``process_one_image`` without augmentation): crop the largest window centred on the
    principal point (to half a pixel), scale it to cover ``out_hw`` (aspect kept), then crop ``out_hw`` placed so
    the principal point lands at the centre. Arguments and returns as :func:`resize_crop`.

    Along an axis scaled by ``s`` (``fx' / fx``, ``fy' / fy``) the principal point is within ``max(0.5, s - 0.5)``
    px of the centre, and that bound is reached: half a pixel when shrinking, but an enlarged window's half-pixel
    offset grows with it, and along the axis that fills ``out_hw`` the final crop has no room to take it out (a
    principal point near an edge leaves a small window and a large ``s``).
    """
    h, w = _check_view(image, intrinsics, depth, valid)
    out_h, out_w = _out_hw(out_hw)
    if valid is None and depth is not None:
        valid = depth > 0
    k = intrinsics.to(torch.float64)
    left, crop_w = _window_around(float(k[0, 2]), w)
    top, crop_h = _window_around(float(k[1, 2]), h)
    view = _crop(image, k, depth, valid, top, left, crop_h, crop_w)
    new_h, new_w = _cover_size(crop_h, crop_w, out_h, out_w)
    image, k, depth, valid = _resize(*view, new_h, new_w)
    # Place the final window by the principal point, not the image centre: rounding in the steps above can leave
    # the principal point a fraction of a pixel off-centre, and this step takes that back out where the resized
    # view is larger than out_hw along that axis.
    left = min(max(round(float(k[0, 2]) - out_w / 2), 0), new_w - out_w)
    top = min(max(round(float(k[1, 2]) - out_h / 2), 0), new_h - out_h)
    image, k, depth, valid = _crop(image, k, depth, valid, top, left, out_h, out_w)
    return image, k.to(intrinsics.dtype), depth, valid


# --------------------------------------------------------------------------------------------------------------
# Loaded views -> one scene dict (shared by the real-data loaders)
# --------------------------------------------------------------------------------------------------------------


def scene_item(item, default_num_frames: int) -> tuple[int, int]:
    """``(scene_index, num_frames)`` of a dataset item: an ``index`` or the batch sampler's ``(index, num_frames)``
    (any further tuple entries, such as the reference sampler's aspect ratio, are ignored)."""
    if isinstance(item, (tuple, list)):
        if len(item) < 2:
            raise ValueError(f"a dataset item must be an index or (index, num_frames), got {item!r}")
        index, num_frames = int(item[0]), int(item[1])
    else:
        index, num_frames = int(item), int(default_num_frames)
    if num_frames < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames} (item {item!r})")
    return index, num_frames


def sample_frames(num_available: int, num_frames: int, rng: np.random.Generator) -> list[int]:
    """``num_frames`` frame indices in random order, distinct when ``num_available`` allows (else with repeats,
    as the reference does for short sequences)."""
    if num_available < 1:
        raise ValueError("cannot sample frames from a scene with no frames")
    replace = num_available < num_frames
    return [int(i) for i in rng.choice(num_available, size=num_frames, replace=replace)]


def splat_depth(points_cam: torch.Tensor, intrinsics: torch.Tensor, hw: Sequence[int]) -> torch.Tensor:
    """Sparse depth ``[H, W]`` float32 from camera-frame points ``[N, 3]``: each point in front of the camera
    writes its z at its rounded pixel, the nearest point winning; 0 elsewhere."""
    h, w = _out_hw(hw)
    points = points_cam.double().reshape(-1, 3)
    z = points[:, 2]
    front = z > 1e-9
    points, z = points[front], z[front]
    pixels = (intrinsics.double() @ (points / z[:, None]).T).T
    x, y = pixels[:, 0].round().long(), pixels[:, 1].round().long()
    inside = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    flat = torch.full((h * w,), torch.inf, dtype=torch.float64)
    flat.scatter_reduce_(0, (y * w + x)[inside], z[inside], reduce="amin")
    return torch.where(torch.isfinite(flat), flat, 0.0).reshape(h, w).float()


def views_to_scene(
    views: Sequence[dict],
    out_hw: Sequence[int],
    centre_principal_point: bool = True,
) -> dict[str, torch.Tensor]:
    """Bring loaded views to one size and stack them into a scene dict like ``render_scene``'s.

    Args:
        views: per frame a dict with ``image [3, H, W]`` float in [0, 1], ``intrinsics [3, 3]`` pixels,
            ``extrinsics [3, 4]`` OpenCV camera-from-world, and ``depth [H, W]`` z-depth (0 = unknown) or
            ``sparse_points [N, 3]`` camera-frame points (splatted into the output frame with
            :func:`splat_depth`) or neither (no depth). Sizes may differ between views.
        out_hw: ``(H', W')`` of every output frame.
        centre_principal_point: use :func:`crop_to_centre_principal_point` (the reference's processing) rather
            than :func:`resize_crop`.

    Returns:
        float32 ``images [S, 3, H', W']``, ``depth [S, H', W']``, ``world_points`` / ``cam_points [S, H', W', 3]``
        (0 where invalid), ``valid [S, H', W']`` bool (depth known and > 0), ``extrinsics [S, 3, 4]``,
        ``intrinsics [S, 3, 3]``.
    """
    transform = crop_to_centre_principal_point if centre_principal_point else resize_crop
    out: dict[str, list] = {key: [] for key in ("images", "depth", "valid", "intrinsics", "extrinsics")}
    for view in views:
        image = view["image"].float()
        depth = view.get("depth")
        if depth is not None:
            depth = torch.nan_to_num(depth.float(), nan=0.0, posinf=0.0, neginf=0.0)
        image, k, depth, valid = transform(image, view["intrinsics"].double(), out_hw, depth=depth)
        if view.get("sparse_points") is not None:
            # Splatted after the resize: nearest-neighbour shrinking would drop most isolated sparse pixels.
            depth = splat_depth(view["sparse_points"], k, image.shape[1:])
            valid = depth > 0
        elif depth is None:
            depth = torch.zeros(image.shape[1:], dtype=torch.float32)
            valid = torch.zeros(image.shape[1:], dtype=torch.bool)
        out["images"].append(image)
        out["depth"].append(torch.where(valid, depth, torch.zeros_like(depth)))
        out["valid"].append(valid)
        out["intrinsics"].append(k)
        out["extrinsics"].append(view["extrinsics"].double())
    scene = {key: torch.stack(value) for key, value in out.items()}
    # Unproject in float64 so far-away points do not lose precision before the final cast.
    cam_points = depth_to_camera_points(scene["depth"].double(), scene["intrinsics"])
    world_points = camera_to_world(cam_points, scene["extrinsics"])
    invalid = ~scene["valid"][..., None]
    scene["cam_points"] = cam_points.masked_fill(invalid, 0.0)
    scene["world_points"] = world_points.masked_fill(invalid, 0.0)
    return {key: value if value.dtype == torch.bool else value.float().contiguous() for key, value in scene.items()}


# --------------------------------------------------------------------------------------------------------------
# Views of any camera model (pinhole, Kannala-Brandt fisheye) -> one scene dict with ray depth
# --------------------------------------------------------------------------------------------------------------

# Below this ray z (cos of the ray's angle, about 89.94 degrees) a z-depth no longer gives a usable range.
_MIN_RAY_Z = 1e-3


def _camera(model: int, intrinsics: torch.Tensor, distortion: torch.Tensor):
    if model == CAMERA_MODELS.index("pinhole"):
        return Pinhole.from_matrix(intrinsics)
    if model == CAMERA_MODELS.index("kannala_brandt"):
        return KannalaBrandt.from_matrix(intrinsics, distortion)
    raise ValueError(f"camera_model {model} ({CAMERA_MODELS[model] if 0 <= model < len(CAMERA_MODELS) else '?'}) "
                     "is not supported for loaded views: expected pinhole (0) or kannala_brandt (1)")


def _splat_range(points_cam: torch.Tensor, camera, hw: tuple[int, int]) -> torch.Tensor:
    """Sparse range ``[H, W]`` float64 from camera-frame points ``[N, 3]``: each projectable point writes its distance
    at its rounded pixel, the nearest point winning; 0 elsewhere."""
    h, w = hw
    points = points_cam.double().reshape(-1, 3)
    pixels, ok = camera.project(points, return_valid=True)
    distance = torch.linalg.vector_norm(points, dim=-1)
    x, y = pixels[:, 0].round().long(), pixels[:, 1].round().long()
    inside = ok & (distance > 1e-9) & (x >= 0) & (x < w) & (y >= 0) & (y < h)
    flat = torch.full((h * w,), torch.inf, dtype=torch.float64)
    flat.scatter_reduce_(0, (y * w + x)[inside], distance[inside], reduce="amin")
    return torch.where(torch.isfinite(flat), flat, 0.0).reshape(h, w)


def camera_views_to_scene(
    views: Sequence[dict],
    out_hw: Sequence[int],
    centre_principal_point: bool = True,
) -> dict[str, torch.Tensor]:
    """Bring loaded views of pinhole or Kannala-Brandt cameras to one size and stack them into a scene dict whose
    depth is range along each pixel's ray (``ray_depth``), as wide-angle tasks need.

    Args:
        views: per frame a dict with ``image [3, H, W]`` float in [0, 1], ``intrinsics [3, 3]`` pixels,
            ``extrinsics [3, 4]`` OpenCV camera-from-world, ``camera_model`` (int, index into ``CAMERA_MODELS``:
            0 pinhole, 1 Kannala-Brandt), ``distortion [4]`` k1..k4 (ignored for pinhole; default zeros), and
            optionally:

            - ``depth [H, W]`` z-depth (0 = unknown), converted to range along the ray of its pixel,
              ``z / ray_z``, only where ``ray_z > 0.001``: a z-depth cannot describe a ray at or past 90 degrees,
              so such pixels have no depth. ``depth_intrinsics [3, 3]`` names the camera whose pixel grid the
              depth map follows when it is not the image's (a renderer half a pixel off, for example);
            - ``sparse_points [N, 3]`` camera-frame points (used when there is no ``depth``), splatted into the
              output frame at their rounded pixels, nearest first;
            - ``mask [H, W]`` bool: pixels to use (False: excluded from ``valid``, e.g. anonymised regions).
        out_hw: ``(H', W')`` of every output frame.
        centre_principal_point: use :func:`crop_to_centre_principal_point` rather than :func:`resize_crop`. Both
            scale and shift ``fx, fy, cx, cy`` as for a pinhole camera, which is exact for Kannala-Brandt too (its
            pixel is ``f * theta_d(theta) * direction + c``); ``k1..k4`` are unit-free and stay.

    Returns:
        float32 ``images [S, 3, H', W']``, ``ray_depth [S, H', W']`` (range), ``depth [S, H', W']`` (z; 0 where
        invalid or at or past 90 degrees), ``cam_points`` / ``world_points [S, H', W', 3]`` (``ray_depth * ray``;
        0 where invalid), ``valid [S, H', W']`` bool (the pixel has a ray, a depth and is not masked),
        ``extrinsics [S, 3, 4]``, ``intrinsics [S, 3, 3]``, ``distortion [S, 4]`` (zeros for pinhole frames),
        ``camera_model [S]`` int64.

    Depth is resampled nearest-neighbour: each output pixel takes the range of the source pixel containing its
    centre and puts it along its own ray, so points move by less than a source pixel sideways, never in range.
    """
    transform = crop_to_centre_principal_point if centre_principal_point else resize_crop
    out: dict[str, list] = {key: [] for key in ("images", "ray_depth", "valid", "intrinsics", "extrinsics",
                                                "distortion", "camera_model", "cam_points")}
    # Frames of one scene usually share a camera and a size: their rays are computed once.
    ray_cache: dict[tuple, tuple] = {}
    for view in views:
        image = view["image"].float()
        h, w = image.shape[1:]
        model = int(view["camera_model"])
        intrinsics = view["intrinsics"].double()
        distortion = torch.as_tensor(view.get("distortion", torch.zeros(4)), dtype=torch.float64).reshape(4)
        if model == CAMERA_MODELS.index("pinhole"):
            distortion = torch.zeros(4, dtype=torch.float64)
        depth = view.get("depth")
        mask = view.get("mask")
        keep = torch.ones(h, w, dtype=torch.bool) if mask is None else mask.bool()
        if depth is not None:
            depth = torch.nan_to_num(depth.double(), nan=0.0, posinf=0.0, neginf=0.0)
            keep = keep & (depth > 0)
        # Resampling as a gather: the source pixel index goes through the nearest-neighbour resize as a "depth"
        # map (float64 holds every index exactly), so the depth can be converted with its own source pixel's ray.
        index = torch.arange(h * w, dtype=torch.float64).reshape(h, w)
        image, k, index, keep = transform(image, intrinsics, out_hw, depth=index, valid=keep)
        out_h, out_w = image.shape[1:]
        depth_k = view.get("depth_intrinsics", intrinsics).double()
        key = (model, intrinsics.numpy().tobytes(), depth_k.numpy().tobytes(), distortion.numpy().tobytes(), h, w,
               out_h, out_w, depth is not None)
        if key not in ray_cache:
            camera = _camera(model, k, distortion)
            rays, has_ray = camera.rays(out_h, out_w)
            source_ray_z = None
            if depth is not None:
                source = index.long().reshape(-1)
                pixels = torch.stack([source % w, source // w], dim=-1).double()
                source_rays, source_ok = _camera(model, depth_k, distortion).unproject(pixels, return_valid=True)
                source_ray_z = torch.where(source_ok, source_rays[:, 2], 0.0).reshape(out_h, out_w)
            ray_cache[key] = (camera, rays, has_ray, source_ray_z)
        camera, rays, has_ray, source_ray_z = ray_cache[key]
        if depth is not None:
            z = depth.reshape(-1)[index.long()]
            usable = keep & (source_ray_z > _MIN_RAY_Z)
            distance = torch.where(usable, z / torch.where(usable, source_ray_z, 1.0), 0.0)
        elif view.get("sparse_points") is not None:
            # Splatted after the resize: nearest-neighbour shrinking would drop most isolated sparse pixels.
            distance = torch.where(keep, _splat_range(view["sparse_points"], camera, (out_h, out_w)), 0.0)
        else:
            distance = torch.zeros(out_h, out_w, dtype=torch.float64)
        valid = has_ray & (distance > 0)
        distance = torch.where(valid, distance, 0.0)
        out["images"].append(image)
        out["ray_depth"].append(distance)
        out["valid"].append(valid)
        out["cam_points"].append(distance[..., None] * rays)
        out["intrinsics"].append(k)
        out["extrinsics"].append(view["extrinsics"].double())
        out["distortion"].append(distortion)
        out["camera_model"].append(torch.tensor(model, dtype=torch.int64))
    scene = {key: torch.stack(value) for key, value in out.items()}
    z = scene["cam_points"][..., 2]
    scene["depth"] = torch.where(scene["valid"] & (z > 0), z, 0.0)
    world_points = camera_to_world(scene["cam_points"], scene["extrinsics"])
    scene["world_points"] = world_points.masked_fill(~scene["valid"][..., None], 0.0)
    return {key: value if value.dtype in (torch.bool, torch.int64) else value.float().contiguous()
            for key, value in scene.items()}
