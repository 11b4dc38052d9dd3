"""Frame windows, track selection and scene assembly shared by the video datasets.

Training loaders (PointOdyssey, Dynamic Replica): :func:`sample_window` / :func:`parse_strides` draw a temporal
window, :func:`dynamic_views_to_scene` brings its frames to one size and stacks them, :func:`select_tracks` adds the
track keys. Evaluation loaders (Sintel, TUM RGB-D, Bonn): :func:`frame_windows` / :func:`pick_frames` choose
deterministic frames, :func:`eval_item` reads an item.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from ..cameras import camera_to_world, depth_to_camera_points
from .transforms import crop_to_centre_principal_point, resize_crop, scene_item

__all__ = [
    "dynamic_views_to_scene", "eval_item", "frame_windows", "parse_strides", "pick_frames", "sample_window",
    "select_tracks",
]


# --------------------------------------------------------------------------------------------------------------
# Temporal windows and scenes of the training loaders (PointOdyssey, Dynamic Replica)
# --------------------------------------------------------------------------------------------------------------


def sample_window(num_available: int, num_frames: int, stride: int, rng: np.random.Generator) -> list[int]:
    """Indices of a temporal window: ``num_frames`` frames ``stride`` apart from a random start.

    When the sequence is too short for ``stride`` the largest stride that fits is used; with fewer frames than
    ``num_frames`` frames repeat (in order), as the reference trainer repeats frames of short sequences.
    """
    if num_available < 1:
        raise ValueError("cannot sample frames from a sequence with no frames")
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    if num_frames == 1:
        return [int(rng.integers(num_available))]
    if num_available < num_frames:
        return [int(i) for i in np.arange(num_frames) * num_available // num_frames]
    stride = min(stride, (num_available - 1) // (num_frames - 1))
    start = int(rng.integers(num_available - (num_frames - 1) * stride))
    return [start + i * stride for i in range(num_frames)]


def parse_strides(stride: int | Sequence[int]) -> tuple[int, ...]:
    """A ``stride`` argument (an int or a list of them) as a tuple of strides >= 1."""
    strides = (stride,) if isinstance(stride, int) else tuple(int(s) for s in stride)
    if not strides or min(strides) < 1:
        raise ValueError(f"stride must be an integer >= 1 or a non-empty list of them, got {stride!r}")
    return strides


def dynamic_views_to_scene(views: Sequence[dict], out_hw: Sequence[int],
                           centre_principal_point: bool = True) -> dict[str, torch.Tensor]:
    """Bring loaded frames of a dynamic scene to one size and stack them.

    Args:
        views: per frame ``image [3, H, W]`` float in [0, 1], ``intrinsics [3, 3]`` pixels, ``extrinsics [3, 4]``
            OpenCV camera-from-world, ``depth [H, W]`` z-depth (0 = unknown) or ``None``, optionally
            ``dynamic_mask [H, W]`` bool with ``dynamic_mask_valid`` (bool), and optionally ``tracks [N, 2]`` pixels
            of this frame (every view or none).
        out_hw: ``(H', W')``.
        centre_principal_point: :func:`~vggt_ft.data.transforms.crop_to_centre_principal_point` (the reference's
            processing) rather than :func:`~vggt_ft.data.transforms.resize_crop`.

    Returns float32 ``images [S, 3, H', W']``, ``depth [S, H', W']``, ``world_points`` / ``cam_points
    [S, H', W', 3]`` (0 where invalid), ``valid [S, H', W']`` bool, ``extrinsics [S, 3, 4]``, ``intrinsics
    [S, 3, 3]``, ``dynamic_mask [S, H', W']`` / ``dynamic_mask_valid [S]`` bool (all False without masks) and, with
    tracks, ``tracks [S, N, 2]`` in output pixels and ``tracks_inside [S, N]`` bool (inside the output image).

    Every per-pixel map is resampled with one nearest-neighbour gather (the source pixel index goes through the
    transform as a float64 "depth", exact), so depth, validity and the mask stay aligned; track pixels follow the
    same affine map as the intrinsics, ``x' = (x - cx) fx' / fx + cx'``.
    """
    transform = crop_to_centre_principal_point if centre_principal_point else resize_crop
    keys = ("images", "depth", "valid", "intrinsics", "extrinsics", "dynamic_mask", "dynamic_mask_valid")
    out: dict[str, list] = {key: [] for key in keys}
    with_tracks = views[0].get("tracks") is not None
    tracks_out, inside_out = [], []
    for view in views:
        image = view["image"].float()
        h, w = image.shape[1:]
        intrinsics = view["intrinsics"].double()
        index = torch.arange(h * w, dtype=torch.float64).reshape(h, w)
        image, k, index, _ = transform(image, intrinsics, out_hw, depth=index,
                                       valid=torch.ones(h, w, dtype=torch.bool))
        source = index.long()
        out_h, out_w = image.shape[1:]
        depth = view.get("depth")
        if depth is None:
            depth = torch.zeros(out_h, out_w, dtype=torch.float64)
        else:
            depth = torch.nan_to_num(depth.double(), nan=0.0, posinf=0.0, neginf=0.0).reshape(-1)[source]
        valid = depth > 0
        mask = view.get("dynamic_mask")
        mask_valid = mask is not None and bool(view.get("dynamic_mask_valid", True))
        mask = mask.bool().reshape(-1)[source] if mask_valid else torch.zeros(out_h, out_w, dtype=torch.bool)
        out["images"].append(image)
        out["depth"].append(torch.where(valid, depth, 0.0))
        out["valid"].append(valid)
        out["intrinsics"].append(k)
        out["extrinsics"].append(view["extrinsics"].double())
        out["dynamic_mask"].append(mask)
        out["dynamic_mask_valid"].append(torch.tensor(mask_valid))
        if with_tracks:
            xy = view["tracks"].double()
            scale = torch.stack([k[0, 0] / intrinsics[0, 0], k[1, 1] / intrinsics[1, 1]])
            xy = (xy - intrinsics[:2, 2]) * scale + k[:2, 2]
            x, y = xy.unbind(-1)
            tracks_out.append(xy)
            inside_out.append((x >= -0.5) & (x < out_w - 0.5) & (y >= -0.5) & (y < out_h - 0.5))
    scene = {key: torch.stack(value) for key, value in out.items()}
    # Unprojected in float64 so far-away points keep their precision until the final cast.
    cam_points = depth_to_camera_points(scene["depth"], scene["intrinsics"])
    world_points = camera_to_world(cam_points, scene["extrinsics"])
    invalid = ~scene["valid"][..., None]
    scene["cam_points"] = cam_points.masked_fill(invalid, 0.0)
    scene["world_points"] = world_points.masked_fill(invalid, 0.0)
    if with_tracks:
        scene["tracks"] = torch.nan_to_num(torch.stack(tracks_out))
        scene["tracks_inside"] = torch.stack(inside_out)
    return {key: value if value.dtype == torch.bool else value.float().contiguous() for key, value in scene.items()}


def select_tracks(scene: dict, points_world: np.ndarray, valid: np.ndarray, visible: np.ndarray,
                  num_tracks: int | None, rng: np.random.Generator) -> dict:
    """Add the track keys to ``scene`` (from :func:`dynamic_views_to_scene` with tracks).

    ``points_world [S, N, 3]``, ``valid`` / ``visible [S, N]`` bool at the source frames. A track is valid where it
    is also in front of the camera (it has a pixel). Tracks valid and visible (inside the output image) in at least
    one frame are kept, ``num_tracks`` of them drawn with ``rng`` and padded with invalid zero tracks (``None``: all
    of them, unpadded). Invalid entries are 0 in every key.
    """
    tracks = scene.pop("tracks")
    inside = scene.pop("tracks_inside")
    extrinsics = scene["extrinsics"].double().numpy()
    with np.errstate(invalid="ignore", over="ignore"):
        z = np.einsum("sj,snj->sn", extrinsics[:, 2, :3], points_world) + extrinsics[:, 2, 3:]
    valid = valid & (np.nan_to_num(z) > 1e-6)
    valid_t = torch.from_numpy(valid)
    visible_t = torch.from_numpy(visible) & valid_t & inside
    candidates = np.flatnonzero(visible_t.any(0).numpy())
    if num_tracks is not None:
        candidates = rng.permutation(candidates)[:num_tracks]
    pick = torch.from_numpy(candidates).long()
    count = len(candidates) if num_tracks is None else num_tracks
    S = tracks.shape[0]
    points = torch.from_numpy(np.where(valid[..., None], points_world, 0.0))

    def take(x: torch.Tensor, trailing: tuple[int, ...], dtype) -> torch.Tensor:
        full = torch.zeros(S, count, *trailing, dtype=dtype)
        full[:, : len(pick)] = x[:, pick].to(dtype)
        return full

    track_valid = take(valid_t, (), torch.bool)
    scene["track_valid"] = track_valid
    scene["track_visibility"] = take(visible_t, (), torch.bool)
    scene["tracks"] = torch.where(track_valid[..., None], take(tracks, (2,), torch.float32), 0.0)
    scene["track_points_world"] = take(points, (3,), torch.float32)
    return scene


# --------------------------------------------------------------------------------------------------------------
# Frame selection of the evaluation datasets (Sintel, TUM RGB-D, Bonn)
# --------------------------------------------------------------------------------------------------------------


def frame_windows(num_available: int, start: int = 0, num_frames: int | None = None, stride: int = 1,
                  chunk: int | None = None, where: str = "sequence") -> list[list[int]]:
    """Deterministic frame positions of one sequence: ``start, start + stride, ...`` (``num_frames`` of them, or
    all to the end when ``None``), split into consecutive chunks of ``chunk`` frames (the last may be shorter).

    A window that does not fit the sequence is a ``ValueError`` naming ``where``, never silently shortened.
    """
    for name, value, low in (("start", start, 0), ("stride", stride, 1)):
        if int(value) != value or value < low:
            raise ValueError(f"{where}: {name} must be an integer >= {low}, got {value!r}")
    for name, value in (("num_frames", num_frames), ("chunk", chunk)):
        if value is not None and (int(value) != value or value < 1):
            raise ValueError(f"{where}: {name} must be an integer >= 1 or None, got {value!r}")
    if start >= num_available:
        raise ValueError(f"{where}: start={start}, but the sequence has {num_available} frames")
    if num_frames is None:
        positions = list(range(start, num_available, stride))
    else:
        positions = [start + i * stride for i in range(num_frames)]
        if positions[-1] >= num_available:
            raise ValueError(f"{where}: the window start={start}, num_frames={num_frames}, stride={stride} needs "
                             f"{positions[-1] + 1} frames, the sequence has {num_available}")
    if chunk is None:
        return [positions]
    return [positions[i:i + chunk] for i in range(0, len(positions), chunk)]


def pick_frames(frames: Sequence[int], num_frames: int | None) -> list[int]:
    """``num_frames`` of an item's ``frames``, evenly spaced from the first to the last (all when ``None`` or
    equal); asking for more than the item has is a ``ValueError`` (evaluation frames are never repeated)."""
    frames = list(frames)
    if num_frames is None or num_frames == len(frames):
        return frames
    if num_frames > len(frames):
        raise ValueError(f"{num_frames} frames asked of an evaluation item with {len(frames)} "
                         f"(frames {frames[0]}..{frames[-1]})")
    return [frames[i] for i in np.linspace(0, len(frames) - 1, num_frames).round().astype(int)]


def eval_item(item) -> tuple[int, int | None]:
    """``(index, num_frames or None)`` of an evaluation dataset's item: an index or ``(index, num_frames)``."""
    if isinstance(item, (tuple, list)):
        return scene_item(item, 1)
    return int(item), None
