"""Plücker ray maps and camera normalisation (vggt_ft.tasks.nvs.rays)."""

from __future__ import annotations

import math

import pytest
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from vggt_ft.cameras import closed_form_inverse_se3, project_points
from vggt_ft.tasks.nvs.rays import camera_centers, normalize_cameras, plucker_rays

F64 = torch.float64


def _K(fx=2.0, fy=2.0, cx=2.0, cy=1.0) -> torch.Tensor:
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=F64)


def _random_cameras(num: int, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    axis_angle = torch.randn(num, 3, generator=gen, dtype=F64)
    rotation = axis_angle_to_rotation_matrix(axis_angle)
    translation = torch.randn(num, 3, 1, generator=gen, dtype=F64) * 2
    return torch.cat([rotation, translation], dim=-1)


def _similarity(extrinsics: torch.Tensor, rotation: torch.Tensor, translation: torch.Tensor, scale: float):
    """Cameras after mapping the world by ``x -> scale * rotation @ x + translation``."""
    r = extrinsics[..., :3, :3] @ rotation.T
    t = scale * extrinsics[..., :3, 3:] - r @ translation[:, None]
    return torch.cat([r, t], dim=-1)


def test_identity_camera_matches_hand_computed_rays():
    extrinsics = torch.cat([torch.eye(3, dtype=F64), torch.zeros(3, 1, dtype=F64)], dim=-1)
    rays = plucker_rays(extrinsics, _K(), height=3, width=5)
    assert rays.shape == (6, 3, 5) and rays.dtype == F64
    for v in range(3):
        for u in range(5):
            d = torch.tensor([(u - 2.0) / 2.0, (v - 1.0) / 2.0, 1.0], dtype=F64)
            torch.testing.assert_close(rays[3:, v, u], d / d.norm())
    # A camera at the origin: every ray passes through it, so every moment is zero.
    torch.testing.assert_close(rays[:3], torch.zeros(3, 3, 5, dtype=F64))


def test_rotated_translated_camera_matches_hand_computed_rays():
    centre = torch.tensor([1.0, 2.0, 3.0], dtype=F64)
    # World-from-camera rotation: camera x -> world y, camera y -> world -x, camera z -> world z.
    world_rot = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=F64)
    world_from_cam = torch.cat([world_rot, centre[:, None]], dim=-1)
    extrinsics = closed_form_inverse_se3(world_from_cam)
    rays = plucker_rays(extrinsics, _K(), height=3, width=5)
    # Principal-point pixel (2, 1): d = world z, o x d = (1, 2, 3) x (0, 0, 1) = (2, -1, 0).
    torch.testing.assert_close(rays[3:, 1, 2], torch.tensor([0.0, 0.0, 1.0], dtype=F64))
    torch.testing.assert_close(rays[:3, 1, 2], torch.tensor([2.0, -1.0, 0.0], dtype=F64))
    # Pixel (4, 1), one focal length right: d_cam = (1, 0, 1) / sqrt 2 -> world (0, 1, 1) / sqrt 2,
    # o x d = (1, 2, 3) x (0, 1, 1) / sqrt 2 = (-1, -1, 1) / sqrt 2.
    s = 1 / math.sqrt(2)
    torch.testing.assert_close(rays[3:, 1, 4], torch.tensor([0.0, s, s], dtype=F64))
    torch.testing.assert_close(rays[:3, 1, 4], torch.tensor([-s, -s, s], dtype=F64))


def test_directions_unit_and_moments_are_plucker():
    extrinsics = _random_cameras(4)
    intrinsics = _K(30.0, 25.0, 8.0, 6.5).expand(4, 3, 3)
    rays = plucker_rays(extrinsics, intrinsics, height=12, width=16)
    moment, direction = rays[:, :3], rays[:, 3:]
    torch.testing.assert_close(direction.norm(dim=1), torch.ones(4, 12, 16, dtype=F64))
    torch.testing.assert_close((moment * direction).sum(1), torch.zeros(4, 12, 16, dtype=F64))
    # |o x d| is the distance from the world origin to the line o + t d.
    origin = camera_centers(extrinsics)[:, :, None, None]
    foot = origin - (origin * direction).sum(1, keepdim=True) * direction
    torch.testing.assert_close(moment.norm(dim=1), foot.norm(dim=1))


def test_pixel_centre_convention_matches_project_points():
    extrinsics = _random_cameras(2, seed=3)
    intrinsics = torch.stack([_K(20.0, 22.0, 7.0, 5.0), _K(18.0, 18.0, 7.5, 4.5)])
    height, width = 10, 14
    rays = plucker_rays(extrinsics, intrinsics, height, width)
    origin = camera_centers(extrinsics)
    direction = rays[:, 3:].permute(0, 2, 3, 1).reshape(2, -1, 3)
    points = origin[:, None] + 3.7 * direction
    pixels, depth = project_points(points, extrinsics, intrinsics)
    vs, us = torch.meshgrid(torch.arange(height, dtype=F64), torch.arange(width, dtype=F64), indexing="ij")
    expected = torch.stack([us, vs], dim=-1).reshape(1, -1, 2).expand(2, -1, -1)
    torch.testing.assert_close(pixels, expected)
    assert (depth > 0).all()


def test_corner_origin_intrinsics_with_half_pixel_offset_give_the_same_rays():
    # LVSM's (u + 0.5 - cx) with corner-origin cx equals ours (u - cx) with cx one half pixel smaller.
    extrinsics = _random_cameras(3, seed=5)
    ours = _K(20.0, 20.0, 7.5, 5.5).expand(3, 3, 3)
    corner = ours.clone()
    corner[:, :2, 2] += 0.5
    torch.testing.assert_close(
        plucker_rays(extrinsics, corner, 8, 12, pixel_offset=0.5), plucker_rays(extrinsics, ours, 8, 12)
    )


def test_batch_dims_and_shape_errors():
    extrinsics = _random_cameras(6).reshape(2, 3, 3, 4).float()
    intrinsics = _K().float().expand(2, 3, 3, 3)
    rays = plucker_rays(extrinsics, intrinsics, 4, 6)
    assert rays.shape == (2, 3, 6, 4, 6) and rays.dtype == torch.float32
    torch.testing.assert_close(rays[1, 2], plucker_rays(extrinsics[1, 2], intrinsics[1, 2], 4, 6))
    with pytest.raises(ValueError, match=r"extrinsics must have shape \[..., 3, 4\]"):
        plucker_rays(extrinsics[..., :3], intrinsics, 4, 6)
    with pytest.raises(ValueError, match="batch dims"):
        plucker_rays(extrinsics, intrinsics[:1], 4, 6)


def test_normalize_cameras_reference_is_identity_and_scale_modes():
    extrinsics = _random_cameras(5, seed=7)
    for mode in ("mean", "max", "lvsm", "none"):
        normalised, scale = normalize_cameras(extrinsics, scale_mode=mode)
        torch.testing.assert_close(normalised[0], torch.eye(3, 4, dtype=F64))
        centres = camera_centers(normalised)
        distances = centres[1:].norm(dim=-1)
        if mode == "mean":
            torch.testing.assert_close(distances.mean(), torch.tensor(1.0, dtype=F64))
        elif mode == "max":
            torch.testing.assert_close(distances.max(), torch.tensor(1.0, dtype=F64))
        elif mode == "lvsm":
            torch.testing.assert_close(centres.abs().max(), torch.tensor(1 / 1.35, dtype=F64))
        else:
            assert scale.item() == 1.0
        # Relative poses are kept: distances in the original world are scale times normalised distances.
        original = (camera_centers(extrinsics)[1:] - camera_centers(extrinsics)[0]).norm(dim=-1)
        torch.testing.assert_close(original, scale * distances)


def test_normalize_cameras_scale_views_and_degenerate_cases():
    extrinsics = _random_cameras(5, seed=8)
    _, scale_ctx = normalize_cameras(extrinsics, scale_views=3)
    _, scale_ctx_other_targets = normalize_cameras(torch.cat([extrinsics[:3], _random_cameras(2, 9)]), scale_views=3)
    torch.testing.assert_close(scale_ctx, scale_ctx_other_targets)  # targets never set the scale
    _, one = normalize_cameras(extrinsics, scale_views=1)
    assert one.item() == 1.0
    same = extrinsics[:1].expand(3, 3, 4)
    normalised, scale = normalize_cameras(same)
    assert scale.item() == 1.0 and torch.isfinite(normalised).all()
    with pytest.raises(ValueError, match="scale_mode"):
        normalize_cameras(extrinsics, scale_mode="median")
    with pytest.raises(ValueError, match="ref_index"):
        normalize_cameras(extrinsics, ref_index=5)


def test_normalize_cameras_other_reference_and_batch():
    extrinsics = _random_cameras(8, seed=10).reshape(2, 4, 3, 4)
    normalised, scale = normalize_cameras(extrinsics, ref_index=2)
    assert normalised.shape == (2, 4, 3, 4) and scale.shape == (2,)
    torch.testing.assert_close(normalised[:, 2], torch.eye(3, 4, dtype=F64).expand(2, 3, 4))
    single, single_scale = normalize_cameras(extrinsics[1], ref_index=2)
    torch.testing.assert_close(normalised[1], single)
    torch.testing.assert_close(scale[1], single_scale)


def test_normalised_rays_invariant_to_world_similarity():
    extrinsics = _random_cameras(6, seed=11)
    intrinsics = _K(15.0, 15.0, 5.0, 4.0).expand(6, 3, 3)
    rotation = axis_angle_to_rotation_matrix(torch.tensor([[0.3, -1.1, 0.7]], dtype=F64))[0]
    translation = torch.tensor([4.0, -2.0, 0.5], dtype=F64)
    moved = _similarity(extrinsics, rotation, translation, scale=2.5)

    # Before normalisation the rays follow the transform: d' = R d, m' = s R m + t x d'.
    rays, rays_moved = plucker_rays(extrinsics, intrinsics, 8, 10), plucker_rays(moved, intrinsics, 8, 10)
    d = torch.einsum("ij,sjhw->sihw", rotation, rays[:, 3:])
    m = 2.5 * torch.einsum("ij,sjhw->sihw", rotation, rays[:, :3])
    m = m + torch.linalg.cross(translation[None, :, None, None].expand_as(d), d, dim=1)
    torch.testing.assert_close(rays_moved[:, 3:], d)
    torch.testing.assert_close(rays_moved[:, :3], m)

    # After normalisation cameras, and hence rays, no longer depend on the world frame or scale.
    normalised, scale = normalize_cameras(extrinsics, scale_views=4)
    normalised_moved, scale_moved = normalize_cameras(moved, scale_views=4)
    torch.testing.assert_close(normalised_moved, normalised)
    torch.testing.assert_close(scale_moved, 2.5 * scale)
    torch.testing.assert_close(
        plucker_rays(normalised_moved, intrinsics, 8, 10), plucker_rays(normalised, intrinsics, 8, 10)
    )
