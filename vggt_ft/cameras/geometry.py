"""Rigid transforms, VGGT's pose encoding and pinhole depth unprojection (conventions: :mod:`vggt_ft.cameras`)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from kornia.geometry.camera import project_points as _kornia_project_points
from kornia.geometry.conversions import quaternion_to_rotation_matrix, rotation_matrix_to_quaternion
from kornia.geometry.depth import depth_to_3d_v2

__all__ = [
    "align_to_points",
    "camera_to_world",
    "closed_form_inverse_se3",
    "depth_to_camera_points",
    "depth_to_world_points",
    "extri_intri_to_pose_encoding",
    "mat_to_quat",
    "pose_encoding_to_extri_intri",
    "project_points",
    "quat_to_mat",
    "world_to_camera",
]


def _check_shape(name: str, x: torch.Tensor, expected: str, *trailing: int | None) -> None:
    """Raise ValueError unless ``x`` ends in the dims ``trailing`` (``None`` matches any size)."""
    shape, n = tuple(x.shape), len(trailing)
    if len(shape) < n or any(want is not None and got != want for got, want in zip(shape[len(shape) - n :], trailing)):
        raise ValueError(f"{name} must have shape {expected}, got {list(shape)}")


def _broadcast(name_a: str, shape_a: Sequence[int], name_b: str, shape_b: Sequence[int]) -> torch.Size:
    """Broadcast two batch shapes, raising ValueError that names both arguments."""
    try:
        return torch.broadcast_shapes(tuple(shape_a), tuple(shape_b))
    except RuntimeError:
        raise ValueError(
            f"batch dims of {name_a} {list(shape_a)} and {name_b} {list(shape_b)} do not broadcast"
        ) from None


def _image_hw(image_size_hw: Sequence[int]) -> tuple[int, int]:
    if len(image_size_hw) != 2 or min(image_size_hw) <= 0:
        raise ValueError(f"image_size_hw must be a positive (height, width), got {tuple(image_size_hw)}")
    return int(image_size_hw[0]), int(image_size_hw[1])


def align_to_points(name: str, matrix: torch.Tensor, points: torch.Tensor, tail: int = 2) -> torch.Tensor:
    """View ``matrix [*C, *T]`` (``T`` its last ``tail`` dims) as ``[*C, 1, ..., 1, *T]`` so ``C`` lines up with
    the leading dims of ``points [..., D]``.

    This lets one camera serve a whole grid of points, e.g. ``[B, S, 3, 4]`` against ``[B, S, H, W, 3]``.
    """
    batch, trailing = matrix.shape[: matrix.ndim - tail], matrix.shape[matrix.ndim - tail :]
    extra = points.ndim - 1 - len(batch)
    if extra < 0:
        raise ValueError(f"{name} has more batch dims {list(batch)} than the points {list(points.shape[:-1])}")
    aligned = matrix.reshape(*batch, *([1] * extra), *trailing)
    _broadcast(name, aligned.shape[: aligned.ndim - tail], "points", points.shape[:-1])
    return aligned


def _cam_to_world(points_cam: torch.Tensor, extrinsics: torch.Tensor) -> torch.Tensor:
    rotation, translation = extrinsics[..., :3, :3], extrinsics[..., :3, 3]
    # Row vector times R is R^T applied to the column vector, without materialising R^T.
    return ((points_cam - translation).unsqueeze(-2) @ rotation).squeeze(-2)


def _world_to_cam(points_world: torch.Tensor, extrinsics: torch.Tensor) -> torch.Tensor:
    rotation, translation = extrinsics[..., :3, :3], extrinsics[..., :3, 3]
    return (rotation @ points_world.unsqueeze(-1)).squeeze(-1) + translation


def quat_to_mat(quat_xyzw: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``[..., 3, 3]`` from quaternions ``[..., 4]`` xyzw.

    The quaternion need not be unit: it is normalised, as VGGT's ``quat_to_mat`` does by dividing by ``|q|^2``
    (the zero quaternion gives the identity here, NaN there).
    """
    _check_shape("quat_xyzw", quat_xyzw, "[..., 4]", 4)
    # kornia orders quaternions wxyz.
    return quaternion_to_rotation_matrix(quat_xyzw[..., [3, 0, 1, 2]])


def mat_to_quat(rotation: torch.Tensor) -> torch.Tensor:
    """Unit quaternions ``[..., 4]`` xyzw of rotation matrices ``[..., 3, 3]``, with the sign chosen so ``w >= 0``."""
    _check_shape("rotation", rotation, "[..., 3, 3]", 3, 3)
    quat = rotation_matrix_to_quaternion(rotation)[..., [1, 2, 3, 0]]
    # kornia leaves the double-cover sign free; VGGT's encoding keeps the scalar part non-negative.
    return torch.where(quat[..., 3:] < 0, -quat, quat)


def extri_intri_to_pose_encoding(
    extrinsics: torch.Tensor, intrinsics: torch.Tensor, image_size_hw: Sequence[int]
) -> torch.Tensor:
    """Encode cameras as VGGT's 9-d ``absT_quaR_FoV`` vectors.

    Args:
        extrinsics: ``[B, S, 3, 4]`` OpenCV camera-from-world (any leading dims).
        intrinsics: ``[B, S, 3, 3]`` in pixels, same leading dims.
        image_size_hw: ``(H, W)`` in pixels.

    Returns:
        ``[B, S, 9]`` float32: ``t``, quaternion xyzw of ``R``, ``fov_h = 2 atan(H / 2 / fy)``,
        ``fov_w = 2 atan(W / 2 / fx)`` in radians.
    """
    _check_shape("extrinsics", extrinsics, "[B, S, 3, 4]", 3, 4)
    _check_shape("intrinsics", intrinsics, "[B, S, 3, 3]", 3, 3)
    if extrinsics.shape[:-2] != intrinsics.shape[:-2]:
        raise ValueError(
            f"intrinsics must have shape {[*extrinsics.shape[:-2], 3, 3]} to match extrinsics, "
            f"got {list(intrinsics.shape)}"
        )
    height, width = _image_hw(image_size_hw)
    fov_h = 2 * torch.atan((height / 2) / intrinsics[..., 1, 1])
    fov_w = 2 * torch.atan((width / 2) / intrinsics[..., 0, 0])
    quat = mat_to_quat(extrinsics[..., :3, :3])
    return torch.cat([extrinsics[..., :3, 3], quat, fov_h[..., None], fov_w[..., None]], dim=-1).float()


def pose_encoding_to_extri_intri(
    pose_enc: torch.Tensor, image_size_hw: Sequence[int] | None = None, build_intrinsics: bool = True
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Decode VGGT's 9-d ``absT_quaR_FoV`` vectors into camera matrices.

    Args:
        pose_enc: ``[B, S, 9]`` (any leading dims), see :func:`extri_intri_to_pose_encoding`.
        image_size_hw: ``(H, W)`` in pixels; needed only when ``build_intrinsics``.
        build_intrinsics: whether to build the intrinsics.

    Returns:
        ``extrinsics [B, S, 3, 4]`` OpenCV camera-from-world and ``intrinsics [B, S, 3, 3]`` in pixels with
        ``fx = (W / 2) / tan(fov_w / 2)``, ``fy = (H / 2) / tan(fov_h / 2)`` and principal point ``(W / 2, H / 2)``,
        or ``None`` for the intrinsics when not ``build_intrinsics``.
    """
    _check_shape("pose_enc", pose_enc, "[B, S, 9]", 9)
    extrinsics = torch.cat([quat_to_mat(pose_enc[..., 3:7]), pose_enc[..., :3, None]], dim=-1)
    if not build_intrinsics:
        return extrinsics, None
    if image_size_hw is None:
        raise ValueError("image_size_hw (H, W) is required to build intrinsics")
    height, width = _image_hw(image_size_hw)
    fy = (height / 2) / torch.tan(pose_enc[..., 7] / 2)
    fx = (width / 2) / torch.tan(pose_enc[..., 8] / 2)
    zero, one = torch.zeros_like(fx), torch.ones_like(fx)
    cx, cy = torch.full_like(fx, width / 2), torch.full_like(fx, height / 2)
    # Stacked rather than written in place so gradients reach the FoV entries.
    intrinsics = torch.stack([fx, zero, cx, zero, fy, cy, zero, zero, one], dim=-1).unflatten(-1, (3, 3))
    return extrinsics, intrinsics


def depth_to_camera_points(depth: torch.Tensor, intrinsics: torch.Tensor) -> torch.Tensor:
    """Unproject depth maps to camera-frame points.

    Args:
        depth: ``[..., H, W]`` z-depth (a trailing channel ``[..., H, W, 1]`` with at least 3 dims is dropped).
        intrinsics: ``[..., 3, 3]`` in pixels; batch dims broadcast against the depth's leading dims.

    Returns:
        ``[..., H, W, 3]`` points ``((x - cx) z / fx, (y - cy) z / fy, z)`` for pixel centre ``(x, y)``.
    """
    if depth.ndim >= 3 and depth.shape[-1] == 1:
        depth = depth[..., 0]
    _check_shape("depth", depth, "[..., H, W]", None, None)
    _check_shape("intrinsics", intrinsics, "[..., 3, 3]", 3, 3)
    batch = _broadcast("depth", depth.shape[:-2], "intrinsics", intrinsics.shape[:-2])
    height, width = depth.shape[-2:]
    # kornia pairs camera b with depth[b] only for exactly [B, H, W] depth and [B, 3, 3] intrinsics: flatten to that.
    flat_depth = depth.expand(*batch, height, width).reshape(-1, height, width)
    flat_intrinsics = intrinsics.expand(*batch, 3, 3).reshape(-1, 3, 3)
    return depth_to_3d_v2(flat_depth, flat_intrinsics).reshape(*batch, height, width, 3)


def camera_to_world(points_cam: torch.Tensor, extrinsics: torch.Tensor) -> torch.Tensor:
    """Camera-frame points ``[..., 3]`` to world points ``R^T (p - t)``, same shape.

    ``extrinsics`` is ``[..., 3, 4]`` OpenCV camera-from-world; its batch dims line up with the leading dims of the
    points and broadcast over the rest, e.g. points ``[B, S, H, W, 3]`` with extrinsics ``[B, S, 3, 4]``.
    """
    _check_shape("points_cam", points_cam, "[..., 3]", 3)
    _check_shape("extrinsics", extrinsics, "[..., 3, 4]", 3, 4)
    return _cam_to_world(points_cam, align_to_points("extrinsics", extrinsics, points_cam))


def world_to_camera(points_world: torch.Tensor, extrinsics: torch.Tensor) -> torch.Tensor:
    """World points ``[..., 3]`` to camera-frame points ``R p + t``, same shape.

    ``extrinsics`` is ``[..., 3, 4]`` OpenCV camera-from-world, lined up with the points as in
    :func:`camera_to_world`.
    """
    _check_shape("points_world", points_world, "[..., 3]", 3)
    _check_shape("extrinsics", extrinsics, "[..., 3, 4]", 3, 4)
    return _world_to_cam(points_world, align_to_points("extrinsics", extrinsics, points_world))


def depth_to_world_points(depth: torch.Tensor, extrinsics: torch.Tensor, intrinsics: torch.Tensor) -> torch.Tensor:
    """Unproject depth maps to world points.

    Args:
        depth: ``[..., H, W]`` (or ``[..., H, W, 1]``) z-depth.
        extrinsics: ``[..., 3, 4]`` OpenCV camera-from-world.
        intrinsics: ``[..., 3, 3]`` in pixels.
        Both cameras' batch dims broadcast against the depth's leading dims.

    Returns:
        ``[..., H, W, 3]`` world points.
    """
    _check_shape("extrinsics", extrinsics, "[..., 3, 4]", 3, 4)
    points_cam = depth_to_camera_points(depth, intrinsics)
    _broadcast("extrinsics", extrinsics.shape[:-2], "depth", points_cam.shape[:-3])
    return _cam_to_world(points_cam, extrinsics[..., None, None, :, :])


def project_points(
    points_world: torch.Tensor, extrinsics: torch.Tensor, intrinsics: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project world points into cameras.

    Args:
        points_world: ``[..., N, 3]``; for one cloud seen by ``S`` cameras pass ``[1, N, 3]`` with ``[S, 3, 4]``.
        extrinsics: ``[..., 3, 4]`` OpenCV camera-from-world; batch dims line up with the points' leading dims.
        intrinsics: ``[..., 3, 3]`` in pixels, lined up likewise.

    Returns:
        ``pixels [..., N, 2]`` as ``(x, y)`` and camera-frame ``depth [..., N]`` (z). Points with ``depth <= 0`` lie
        behind the camera and their pixels are meaningless: mask them with the depth.
    """
    _check_shape("points_world", points_world, "[..., N, 3]", None, 3)
    _check_shape("extrinsics", extrinsics, "[..., 3, 4]", 3, 4)
    _check_shape("intrinsics", intrinsics, "[..., 3, 3]", 3, 3)
    points_cam = world_to_camera(points_world, extrinsics)
    pixels = _kornia_project_points(points_cam, align_to_points("intrinsics", intrinsics, points_cam))
    return pixels, points_cam[..., 2]


def closed_form_inverse_se3(extrinsics: torch.Tensor) -> torch.Tensor:
    """Invert rigid transforms ``[..., 3, 4]`` or ``[..., 4, 4]`` as ``[R^T | -R^T t]``, same shape.

    Turns camera-from-world into world-from-camera and back.
    """
    if extrinsics.shape[-2:] not in ((3, 4), (4, 4)):
        raise ValueError(f"extrinsics must have shape [..., 3, 4] or [..., 4, 4], got {list(extrinsics.shape)}")
    # Hand-written: kornia's inverse_transformation takes only [4, 4] or [N, 4, 4].
    rotation_t = extrinsics[..., :3, :3].transpose(-1, -2)
    inverse = torch.cat([rotation_t, -rotation_t @ extrinsics[..., :3, 3:]], dim=-1)
    if extrinsics.shape[-2] == 4:
        bottom = extrinsics.new_tensor([0.0, 0.0, 0.0, 1.0]).expand(*extrinsics.shape[:-2], 1, 4)
        inverse = torch.cat([inverse, bottom], dim=-2)
    return inverse
