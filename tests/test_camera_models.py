"""The camera models of ``vggt_ft.cameras``: Kannala-Brandt round trips up to ``max_angle`` (past 90 degrees),
gradients, invalid pixels, and the pinhole / equirectangular models."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from vggt_ft.cameras import (
    CAMERA_MODELS,
    PINHOLE_AS_KANNALA_BRANDT,
    Equirectangular,
    KannalaBrandt,
    Pinhole,
    camera_model_id,
    frame_rays,
    project_points,
    ray_angle,
)

F64 = torch.float64

# (fx, fy, cx, cy, k1..k4): lenses from a narrow near-pinhole one to ones whose one-to-one range ends past 100 degrees.
CALIBRATIONS = {
    "equidistant": (300.0, 300.0, 320.0, 240.0, 0.0, 0.0, 0.0, 0.0),
    "gopro_like": (280.0, 282.0, 318.5, 241.2, 0.045, -0.012, 0.0021, -0.0003),
    "equisolid": (300.0, 300.0, 320.0, 240.0, -1 / 24, 1 / 1920, 0.0, 0.0),
    "max_117deg": (250.0, 250.0, 320.0, 240.0, -0.08, 0.0, 0.0, 0.0),
    "max_104deg": (300.0, 300.0, 320.0, 240.0, -0.1, 0.0, 0.0, 0.0),
    "wavy_max_63deg": (300.0, 310.0, 256.0, 250.0, 0.1, -0.3, 0.1, -0.02),
}


def _directions(theta: torch.Tensor, seed: int = 0) -> torch.Tensor:
    phi = torch.rand(theta.shape, generator=torch.Generator().manual_seed(seed), dtype=F64) * 2 * math.pi
    return torch.stack([torch.sin(theta) * torch.cos(phi), torch.sin(theta) * torch.sin(phi), torch.cos(theta)], -1)


def _reference_angle(r: torch.Tensor, k: torch.Tensor, limit: float) -> torch.Tensor:
    """theta with theta_d(theta) = r by 200 plain bisections on [0, limit] in float64: slow, obviously right."""
    lo, hi = torch.zeros_like(r), torch.full_like(r, limit)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        below = KannalaBrandt.distort(mid, k) < r
        lo, hi = torch.where(below, mid, lo), torch.where(below, hi, mid)
    return 0.5 * (lo + hi)


@pytest.mark.parametrize("name", CALIBRATIONS)
def test_round_trip_up_to_max_angle(name):
    """Pixels -> rays -> pixels within 1e-6 px in float64 and 1e-3 px in float32, at angles 0 .. max_angle, and the
    recovered angle equals a float64 bisection reference."""
    params = torch.tensor(CALIBRATIONS[name], dtype=F64)
    lens = KannalaBrandt(params)
    limit = float(lens.max_angle())
    # pi itself (straight back) is the one direction a lens cannot resolve: every pixel at theta_d(pi) sees it.
    theta = torch.linspace(0.0, min(limit, math.pi - 1e-6), 3001, dtype=F64)
    points = _directions(theta) * torch.linspace(0.5, 4.0, 3001, dtype=F64)[:, None]
    pixels, valid = lens.project(points, return_valid=True)
    assert valid.all()

    rays, has_ray = lens.unproject(pixels, return_valid=True)
    assert has_ray.all()
    assert (lens.project(rays) - pixels).norm(dim=-1).max() < 1e-6
    r = torch.hypot((pixels[:, 0] - params[2]) / params[0], (pixels[:, 1] - params[3]) / params[1])
    reference = _reference_angle(r, params[4:], limit)
    slope = KannalaBrandt.distort_slope(theta, params[4:])
    # Where theta_d is nearly flat an angle is ill-determined by its pixel; compare in pixel-equivalent units.
    assert ((ray_angle(rays) - reference).abs() * slope * params[0]).max() < 1e-6

    lens32 = KannalaBrandt(params.float())
    rays32, has_ray32 = lens32.unproject(pixels.float(), return_valid=True)
    assert has_ray32.all() and rays32.dtype == torch.float32
    assert (lens.project(rays32.double()) - pixels).norm(dim=-1).max() < 1e-3
    assert torch.allclose(rays32.norm(dim=-1), torch.ones(3001), atol=1e-6)


def test_max_angle():
    # k1 only: the slope 1 + 3 k1 theta^2 vanishes at sqrt(-1 / (3 k1)).
    for k1 in (-0.08, -0.1, -0.3):
        lens = KannalaBrandt(torch.tensor([1.0, 1.0, 0.0, 0.0, k1, 0.0, 0.0, 0.0], dtype=F64))
        assert float(lens.max_angle()) == pytest.approx(math.sqrt(-1 / (3 * k1)), abs=1e-12)
    assert math.degrees(float(KannalaBrandt(torch.tensor(CALIBRATIONS["max_104deg"])).max_angle())) > 100
    # Monotone lenses are capped at pi; batches keep their shape.
    batch = KannalaBrandt(torch.tensor([CALIBRATIONS["equidistant"], CALIBRATIONS["max_117deg"]], dtype=F64))
    angles = batch.max_angle()
    assert angles.shape == (2,) and float(angles[0]) == pytest.approx(math.pi)
    assert math.degrees(float(angles[1])) == pytest.approx(116.95, abs=0.01)


def test_beyond_max_angle_is_invalid_never_nan():
    params = torch.tensor(CALIBRATIONS["max_104deg"], dtype=torch.float32)
    lens = KannalaBrandt(params)
    limit_r = float(KannalaBrandt.distort(lens.max_angle(), params[4:]))
    pixels = torch.tensor([[320.0 + 300.0 * limit_r * 1.01, 240.0], [320.0 + 300.0 * 50, 240.0], [1e9, -1e9],
                           [320.0, 240.0]])
    rays, valid = lens.unproject(pixels, return_valid=True)
    assert valid.tolist() == [False, False, False, True]
    assert torch.isfinite(rays).all() and (rays[:3] == 0).all()
    torch.testing.assert_close(rays[3], torch.tensor([0.0, 0.0, 1.0]))
    # Points past max_angle project to finite pixels that are flagged invalid; the centre of projection too.
    theta = torch.tensor([0.5, float(lens.max_angle()) + 0.1, 3.0, 0.0])
    points = _directions(theta.double()).float()
    points[3] = 0
    pixels, valid = lens.project(points, return_valid=True)
    assert valid.tolist() == [True, False, False, False] and torch.isfinite(pixels).all()


def test_gradients_are_the_implicit_function_ones():
    params = torch.tensor(CALIBRATIONS["gopro_like"], dtype=F64, requires_grad=True)
    pixels = torch.tensor([[318.5, 241.2], [500.0, 100.0], [900.0, 700.0], [318.5 + 1e-4, 241.2]], dtype=F64,
                          requires_grad=True)
    assert torch.autograd.gradcheck(lambda p, x: KannalaBrandt(p).unproject(x), (params, pixels))
    points = torch.tensor([[0.0, 0.0, 1.0], [0.3, -0.2, 1.0], [1.0, 1.0, -0.5]], dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda p, x: KannalaBrandt(p).project(x), (params, points))
    # A ray past 90 degrees: d(theta)/d(k1) = -theta^3 / theta_d'(theta).
    k = torch.tensor([0.0, 0.0, 0.0, 0.0], dtype=F64, requires_grad=True)
    lens = KannalaBrandt(torch.cat([torch.tensor([1.0, 1.0, 0.0, 0.0], dtype=F64), k]))
    ray = lens.unproject(torch.tensor([[2.0, 0.0]], dtype=F64))
    (grad,) = torch.autograd.grad(ray_angle(ray).sum(), k)
    assert float(grad[0]) == pytest.approx(-(2.0 ** 3), rel=1e-9)
    # Gradients stay finite at invalid pixels (zero) and on the axis.
    params32 = torch.tensor(CALIBRATIONS["max_104deg"], requires_grad=True)
    out = KannalaBrandt(params32).unproject(torch.tensor([[320.0, 240.0], [1e6, 240.0]]))
    out.sum().backward()
    assert torch.isfinite(params32.grad).all()


def test_projection_agrees_with_opencv():
    """cv2.fisheye is the reference of the forward model (rays in front of the camera, where it is defined)."""
    params = CALIBRATIONS["gopro_like"]
    lens = KannalaBrandt(torch.tensor(params, dtype=F64))
    points = _directions(torch.linspace(0.0, math.radians(85), 200, dtype=F64)) * 2.5
    K = np.array([[params[0], 0, params[2]], [0, params[1], params[3]], [0, 0, 1]])
    expected, _ = cv2.fisheye.projectPoints(points.numpy()[None], np.zeros(3), np.zeros(3), K, np.array(params[4:]))
    np.testing.assert_allclose(lens.project(points).numpy(), expected[0], atol=1e-9)


def test_batched_cameras_line_up_with_points():
    params = torch.tensor([CALIBRATIONS["gopro_like"], CALIBRATIONS["equisolid"]], dtype=F64)
    points = _directions(torch.linspace(0.0, 1.5, 40, dtype=F64)).reshape(2, 20, 3)
    together = KannalaBrandt(params).project(points)
    for i in range(2):
        torch.testing.assert_close(together[i], KannalaBrandt(params[i]).project(points[i]))
    rays, valid = KannalaBrandt(params).rays(6, 8)
    assert rays.shape == (2, 6, 8, 3) and valid.shape == (2, 6, 8) and valid.all()
    with pytest.raises(ValueError, match=r"KannalaBrandt params must have shape \[..., 8\]"):
        KannalaBrandt(torch.zeros(2, 5))
    with pytest.raises(ValueError, match=r"pixels must have shape \[..., N, 2\]"):
        KannalaBrandt(params).unproject(torch.zeros(2, 4, 3))


def test_pinhole_taylor_coefficients_imitate_a_pinhole_lens():
    """The Kannala-Brandt lens the fisheye task starts from with released pinhole weights."""
    theta = torch.linspace(0.0, math.radians(45), 100, dtype=F64)
    approx = KannalaBrandt.distort(theta, torch.tensor(PINHOLE_AS_KANNALA_BRANDT, dtype=F64))
    assert ((approx - torch.tan(theta)).abs() / torch.tan(theta).clamp_min(1e-9)).max() < 1e-3


def test_pinhole_model_matches_project_points():
    K = torch.tensor([[100.0, 0.0, 56.0], [0.0, 110.0, 50.0], [0.0, 0.0, 1.0]], dtype=F64)
    camera = Pinhole.from_matrix(K)
    points = torch.tensor([[0.1, -0.2, 2.0], [0.5, 0.5, 1.0], [0.0, 0.0, -1.0]], dtype=F64)
    pixels, valid = camera.project(points, return_valid=True)
    expected, _ = project_points(points, torch.eye(3, 4, dtype=F64), K)
    torch.testing.assert_close(pixels[:2], expected[:2])
    assert valid.tolist() == [True, True, False] and torch.isfinite(pixels).all()
    rays = camera.unproject(pixels[:2])
    torch.testing.assert_close(rays, points[:2] / points[:2].norm(dim=-1, keepdim=True))


def test_equirectangular_covers_the_sphere():
    pano = Equirectangular(64, 32, dtype=F64)
    rays, valid = pano.rays(32, 64)
    assert valid.all()
    torch.testing.assert_close(rays.norm(dim=-1), torch.ones(32, 64, dtype=F64))
    assert rays[..., 2].min() < -0.99 and rays[..., 1].min() < -0.99 and rays[..., 1].max() > 0.99
    pixels = pano.project(rays.reshape(-1, 3) * 3.0)
    torch.testing.assert_close(pixels.reshape(32, 64, 2)[..., 0], torch.arange(64, dtype=F64).expand(32, 64))
    torch.testing.assert_close(pixels.reshape(32, 64, 2)[..., 1], torch.arange(32, dtype=F64)[:, None].expand(32, 64))
    # The image centre looks along +z, the top row up (-y).
    centre = pano.unproject(torch.tensor([[31.5, 15.5]], dtype=F64))
    torch.testing.assert_close(centre, torch.tensor([[0.0, 0.0, 1.0]], dtype=F64))


def test_frame_rays_mix_models_per_frame():
    K = torch.tensor([[40.0, 0.0, 28.0], [0.0, 40.0, 14.0], [0.0, 0.0, 1.0]]).repeat(3, 1, 1)
    K[1, 0, 0] = K[1, 1, 1] = 10.0
    dist = torch.tensor([[0.0] * 4, [-0.1, 0.0, 0.0, 0.0], [0.0] * 4])
    models = torch.tensor([camera_model_id(name) for name in CAMERA_MODELS])
    rays, valid = frame_rays(models, K, dist, 28, 56)
    torch.testing.assert_close(rays[0], Pinhole.from_matrix(K[0]).rays(28, 56)[0])
    kb_rays, kb_valid = KannalaBrandt.from_matrix(K[1], dist[1]).rays(28, 56)
    torch.testing.assert_close(rays[1], kb_rays)
    assert torch.equal(valid[1], kb_valid) and not kb_valid.all()  # the -0.1 lens ends at 104 degrees
    torch.testing.assert_close(rays[2], Equirectangular(56, 28).rays(28, 56)[0])
    with pytest.raises(ValueError, match="unknown camera model 'fisheye'"):
        camera_model_id("fisheye")
