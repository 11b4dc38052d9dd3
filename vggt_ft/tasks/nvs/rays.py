"""Plücker ray maps of target cameras and the camera normalisation that defines their frame.

Pixel-centre convention (read this before feeding intrinsics from elsewhere):

- vggt-ft's intrinsics put integer pixel coordinates at pixel centres (see :mod:`vggt_ft.backbone`), so the ray of
  pixel index ``(u, v)`` (column ``u``, row ``v``) goes through the image point ``(u, v)``: ``d_cam = K^-1 [u, v, 1]``.
  This is the point :func:`vggt_ft.cameras.project_points` maps the ray's 3D points back to.
- LVSM (``utils/data_utils.py``, ``compute_rays``) writes ``(u + 0.5 - cx) / fx``: its ``cx, cy`` are measured
  from the image *corner* (the top-left pixel spans ``[0, 1)``), where pixel ``u``'s centre is at ``u + 0.5``.
  Both describe the same ray when ``cx_lvsm = cx_ours + 0.5`` (likewise ``cy``); focal lengths are equal.
- So: with vggt-ft intrinsics use the default ``pixel_offset=0``; with corner-origin intrinsics (LVSM /
  RealEstate10K / GS-LRM JSONs, as read raw) pass ``pixel_offset=0.5`` to reproduce LVSM's rays exactly. The
  datasets of :mod:`vggt_ft.tasks.nvs.data` convert such intrinsics to vggt-ft's convention on loading.
"""

from __future__ import annotations

import torch
from kornia.geometry import create_meshgrid
from kornia.geometry.camera import unproject_points

from vggt_ft.cameras import closed_form_inverse_se3

__all__ = ["SCALE_MODES", "camera_centers", "normalize_cameras", "plucker_rays"]

SCALE_MODES = ("mean", "max", "lvsm", "none")
_LVSM_SCENE_SCALE_FACTOR = 1.35  # LVSM configs: training.scene_scale_factor
_EPS = 1e-8


def _check_cameras(extrinsics: torch.Tensor, intrinsics: torch.Tensor | None = None) -> None:
    if extrinsics.ndim < 2 or tuple(extrinsics.shape[-2:]) != (3, 4):
        raise ValueError(
            f"extrinsics must have shape [..., 3, 4] (OpenCV camera-from-world), got {list(extrinsics.shape)}"
        )
    if intrinsics is not None:
        if intrinsics.ndim < 2 or tuple(intrinsics.shape[-2:]) != (3, 3):
            raise ValueError(f"intrinsics must have shape [..., 3, 3] (pixels), got {list(intrinsics.shape)}")
        if intrinsics.shape[:-2] != extrinsics.shape[:-2]:
            raise ValueError(
                f"intrinsics {list(intrinsics.shape)} must have the batch dims of extrinsics {list(extrinsics.shape)}"
            )


def camera_centers(extrinsics: torch.Tensor) -> torch.Tensor:
    """World positions ``[..., 3]`` of cameras ``extrinsics [..., 3, 4]`` (OpenCV camera-from-world): ``-R^T t``."""
    _check_cameras(extrinsics)
    return closed_form_inverse_se3(extrinsics)[..., :3, 3]


def plucker_rays(
    extrinsics: torch.Tensor,
    intrinsics: torch.Tensor,
    height: int,
    width: int,
    *,
    pixel_offset: float = 0.0,
) -> torch.Tensor:
    """Per-pixel Plücker coordinates ``[o x d, d]`` of pinhole cameras.

    Args:
        extrinsics: ``[..., 3, 4]`` OpenCV camera-from-world ``[R | t]``.
        intrinsics: ``[..., 3, 3]`` in pixels, same batch dims, in vggt-ft's convention (integer pixel coordinates
            at pixel centres) unless ``pixel_offset`` says otherwise.
        height, width: ray map size ``H, W`` in pixels (that of the image the intrinsics describe).
        pixel_offset: added to the integer pixel index before unprojecting; ``0`` for vggt-ft intrinsics, ``0.5``
            for intrinsics measured from the image corner (LVSM). See the module docstring.

    Returns:
        ``[..., 6, H, W]`` in the extrinsics' dtype: channels 0-2 the moment ``o x d``, channels 3-5 the unit world
        direction ``d`` of the ray through pixel ``(u, v)`` = ``[..., :, v, u]``; ``o`` is the camera centre
        ``-R^T t`` (world units). ``|o x d|`` is the line's distance to the world origin.
    """
    _check_cameras(extrinsics, intrinsics)
    if height <= 0 or width <= 0:
        raise ValueError(f"height and width must be positive, got height={height}, width={width}")
    batch = extrinsics.shape[:-2]
    flat_k = intrinsics.reshape(-1, 3, 3)
    n = flat_k.shape[0]
    grid = create_meshgrid(height, width, normalized_coordinates=False, device=extrinsics.device,
                           dtype=extrinsics.dtype)  # [1, H, W, 2] as (x, y)
    pixels = (grid.reshape(1, -1, 2) + pixel_offset).expand(n, -1, -1)
    unit_depth = torch.ones_like(pixels[..., :1])
    # normalize=True reads the depth as the ray length, so this returns unit camera-frame directions.
    dirs_cam = unproject_points(pixels, unit_depth, flat_k.to(extrinsics.dtype)[:, None], normalize=True)
    world_from_cam = closed_form_inverse_se3(extrinsics.reshape(-1, 3, 4))
    dirs = dirs_cam @ world_from_cam[:, :, :3].transpose(-1, -2)  # [N, HW, 3] = R^T d_cam per row
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)  # re-normalise against rounding in the rotation
    origins = world_from_cam[:, None, :, 3].expand_as(dirs)
    moments = torch.linalg.cross(origins, dirs, dim=-1)
    rays = torch.cat([moments, dirs], dim=-1)  # [N, HW, 6]
    return rays.transpose(1, 2).reshape(*batch, 6, height, width)


def normalize_cameras(
    extrinsics: torch.Tensor,
    ref_index: int = 0,
    scale_mode: str = "mean",
    scale_views: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Express cameras in the reference camera's frame and rescale the world.

    The new world frame is camera ``ref_index``'s OpenCV frame (its extrinsics become ``[I | 0]``), as VGGT predicts
    cameras in frame 0's coordinates. Lengths are then divided by a scale ``s`` computed from the camera centres
    ``c_i`` (in that frame) of the first ``scale_views`` cameras (default: all; pass the number of context views so
    target cameras never set the scale, as at test time only the inputs are known):

    - ``"mean"`` (default): ``s`` = mean distance of those cameras' centres to the reference centre (the reference
      itself excluded). The analogue, without depth, of VGGT's normalisation by the mean point distance; it makes
      the result invariant to any similarity transform of the world.
    - ``"max"``: the largest such distance.
    - ``"lvsm"``: ``s = 1.35 * max_i max_k |c_i[k]|``, LVSM's ``preprocess_poses`` rule (``scene_scale_factor``
      1.35) applied in the reference frame instead of LVSM's mean-camera frame.
    - ``"none"``: ``s = 1``.

    Where fewer than two cameras enter the scale, or they coincide (``s < 1e-8``), ``s = 1``.

    Args:
        extrinsics: ``[..., S, 3, 4]`` OpenCV camera-from-world.
        ref_index: index of the reference camera along ``S``.
        scale_mode: one of :data:`SCALE_MODES`.
        scale_views: how many leading cameras set the scale (``None``: all ``S``).

    Returns:
        ``(extrinsics [..., S, 3, 4], scale [...])``: new camera-from-world with translations ``t / s``, and ``s``
        in original world units per normalised unit (multiply normalised lengths by it to get world lengths).
    """
    _check_cameras(extrinsics)
    if extrinsics.ndim < 3:
        raise ValueError(f"extrinsics must have shape [..., S, 3, 4], got {list(extrinsics.shape)}")
    num = extrinsics.shape[-3]
    if not -num <= ref_index < num:
        raise ValueError(f"ref_index {ref_index} is out of range for {num} cameras")
    if scale_mode not in SCALE_MODES:
        raise ValueError(f"scale_mode must be one of {SCALE_MODES}, got {scale_mode!r}")
    count = num if scale_views is None else int(scale_views)
    if not 1 <= count <= num:
        raise ValueError(f"scale_views must be in [1, {num}], got {scale_views}")

    ref_from_world = extrinsics[..., ref_index, :, :].unsqueeze(-3)
    world_from_ref = closed_form_inverse_se3(ref_from_world)  # [..., 1, 3, 4]
    # cam_from_ref = cam_from_world @ world_from_ref, composed on the 3x4 blocks.
    rotation = extrinsics[..., :3, :3] @ world_from_ref[..., :3, :3]
    translation = extrinsics[..., :3, :3] @ world_from_ref[..., :3, 3:] + extrinsics[..., :3, 3:]
    centres = camera_centers(torch.cat([rotation, translation], dim=-1))[..., :count, :]  # ref centre at 0

    ref = ref_index % num
    others = [i for i in range(count) if i != ref]
    if scale_mode == "none" or not others:
        scale = torch.ones(extrinsics.shape[:-3], dtype=extrinsics.dtype, device=extrinsics.device)
    elif scale_mode == "lvsm":
        scale = _LVSM_SCENE_SCALE_FACTOR * centres.abs().amax(dim=(-1, -2))
    else:
        distances = centres[..., others, :].norm(dim=-1)
        scale = distances.mean(-1) if scale_mode == "mean" else distances.amax(-1)
    scale = torch.where(scale < _EPS, torch.ones_like(scale), scale)
    normalised = torch.cat([rotation, translation / scale[..., None, None, None]], dim=-1)
    return normalised, scale
