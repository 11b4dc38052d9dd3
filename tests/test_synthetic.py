"""Tests of the procedural synthetic scene generator."""

from __future__ import annotations

import dataclasses

import pytest
import torch

import math

from vggt_ft.cameras import CAMERA_MODELS, Equirectangular, KannalaBrandt, project_points, ray_angle, world_to_camera
from vggt_ft.data import SceneConfig, SyntheticScenes, render_scene

SMALL = dict(num_frames=3, height=56, width=70, num_objects=4, num_tracks=64)

EXPECTED = {  # key: (shape as a function of S, H, W, N, dtype)
    "images": (lambda S, H, W, N: (S, 3, H, W), torch.float32),
    "depth": (lambda S, H, W, N: (S, H, W), torch.float32),
    "ray_depth": (lambda S, H, W, N: (S, H, W), torch.float32),
    "world_points": (lambda S, H, W, N: (S, H, W, 3), torch.float32),
    "cam_points": (lambda S, H, W, N: (S, H, W, 3), torch.float32),
    "valid": (lambda S, H, W, N: (S, H, W), torch.bool),
    "extrinsics": (lambda S, H, W, N: (S, 3, 4), torch.float32),
    "intrinsics": (lambda S, H, W, N: (S, 3, 3), torch.float32),
    "distortion": (lambda S, H, W, N: (S, 4), torch.float32),
    "camera_model": (lambda S, H, W, N: (S,), torch.int64),
    "dynamic_mask": (lambda S, H, W, N: (S, H, W), torch.bool),
    "motion": (lambda S, H, W, N: (S, H, W), torch.float32),
    "tracks": (lambda S, H, W, N: (S, N, 2), torch.float32),
    "track_visibility": (lambda S, H, W, N: (S, N), torch.bool),
    "track_points_world": (lambda S, H, W, N: (S, N, 3), torch.float32),
}


def _cfg(**kw) -> SceneConfig:
    return SceneConfig(**{**SMALL, **kw})


def _pixel_grid(H: int, W: int) -> torch.Tensor:
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    return torch.stack([xs, ys], dim=-1)


@pytest.mark.parametrize("camera", ["pinhole", "fisheye"])
@pytest.mark.parametrize("motion", ["static", "rigid", "deform"])
def test_determinism(camera, motion):
    cfg = _cfg(camera=camera, motion=motion, seed=5)
    a, b = render_scene(cfg), render_scene(cfg)
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key
    c = render_scene(dataclasses.replace(cfg, seed=6))
    assert not torch.equal(a["images"], c["images"])


def test_does_not_touch_global_rng():
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    render_scene(_cfg())
    assert torch.equal(torch.rand(3), expected)


@pytest.mark.parametrize("camera", ["pinhole", "fisheye"])
@pytest.mark.parametrize("background", ["room", "white"])
def test_shapes_dtypes_ranges(camera, background):
    cfg = _cfg(camera=camera, background=background, motion="deform")
    out = render_scene(cfg)
    S, H, W, N = cfg.num_frames, cfg.height, cfg.width, cfg.num_tracks
    assert set(out) == set(EXPECTED)
    for key, (shape, dtype) in EXPECTED.items():
        assert tuple(out[key].shape) == shape(S, H, W, N), key
        assert out[key].dtype == dtype, key
        if dtype.is_floating_point:
            assert torch.isfinite(out[key]).all(), key
    assert out["images"].min() >= 0 and out["images"].max() <= 1
    assert (out["depth"][~out["valid"]] == 0).all() and (out["depth"][out["valid"]] > 0).all()
    if camera == "pinhole":
        assert (out["distortion"] == 0).all()
    else:
        assert (out["distortion"] != 0).any()
    if background == "room":
        assert out["valid"].all()  # every ray hits the room


@pytest.mark.parametrize("field", ["height", "width"])
def test_size_validation_names_field(field):
    with pytest.raises(ValueError, match=field):
        SceneConfig(**{field: 100})


@pytest.mark.parametrize(
    "kw, field",
    [({"motion": "wobble"}, "motion"), ({"camera": "ortho"}, "camera"), ({"background": "sky"}, "background"),
     ({"num_frames": 0}, "num_frames"), ({"fov_deg": 0.0}, "fov_deg"), ({"texture_noise": -0.1}, "texture_noise")],
)
def test_other_validation(kw, field):
    with pytest.raises(ValueError, match=field):
        SceneConfig(**kw)


@pytest.mark.parametrize("motion", ["static", "rigid", "deform"])
@pytest.mark.parametrize("background", ["room", "white"])
def test_pinhole_geometry(motion, background):
    out = render_scene(_cfg(motion=motion, background=background, seed=2))
    valid = out["valid"]
    S, H, W = valid.shape
    assert valid.any()
    points = out["world_points"].reshape(S, H * W, 3)
    pixels, z = project_points(points, out["extrinsics"], out["intrinsics"])
    grid = _pixel_grid(H, W).reshape(1, H * W, 2).expand(S, -1, -1)
    mask = valid.reshape(S, H * W)
    assert (pixels[mask] - grid[mask]).abs().max() < 1e-3
    depth = out["depth"].reshape(S, H * W)
    torch.testing.assert_close(z[mask], depth[mask], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out["cam_points"][..., 2], out["depth"])
    cam = world_to_camera(out["world_points"], out["extrinsics"])
    torch.testing.assert_close(cam[valid], out["cam_points"][valid], rtol=1e-5, atol=1e-4)
    assert (out["ray_depth"] >= out["depth"] - 1e-5).all()
    torch.testing.assert_close(out["cam_points"].norm(dim=-1), out["ray_depth"], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("motion", ["static", "deform"])
@pytest.mark.parametrize("background", ["room", "white"])
def test_fisheye_geometry(motion, background):
    out = render_scene(_cfg(camera="fisheye", motion=motion, background=background, seed=2))
    valid = out["valid"]
    S, H, W = valid.shape
    K = out["intrinsics"]
    dist = out["distortion"]
    lens = KannalaBrandt.from_matrix(K, dist)
    pixels = lens.project(out["cam_points"].flatten(1, 2)).unflatten(1, (H, W))
    grid = _pixel_grid(H, W).expand(S, H, W, 2)
    assert (pixels[valid] - grid[valid]).abs().max() < 1e-3
    cam = world_to_camera(out["world_points"], out["extrinsics"])
    pixels_world = lens.project(cam.flatten(1, 2)).unflatten(1, (H, W))
    assert (pixels_world[valid] - grid[valid]).abs().max() < 1e-3
    assert (out["ray_depth"] >= out["depth"] - 1e-5).all()
    torch.testing.assert_close(out["cam_points"][..., 2], out["depth"])


@pytest.mark.parametrize("camera", ["pinhole", "fisheye"])
@pytest.mark.parametrize("motion", ["static", "rigid", "deform"])
def test_track_visibility_depth_test(camera, motion):
    out = render_scene(_cfg(camera=camera, motion=motion, num_tracks=128, seed=4))
    vis = out["track_visibility"]
    assert vis.any()
    S, N = vis.shape
    H, W = out["depth"].shape[1:]
    world = out["track_points_world"]
    cam = world_to_camera(world, out["extrinsics"])
    if camera == "pinhole":
        pixels, _ = project_points(world, out["extrinsics"], out["intrinsics"])
    else:
        pixels = KannalaBrandt.from_matrix(out["intrinsics"], out["distortion"]).project(cam)
    torch.testing.assert_close(pixels, out["tracks"], rtol=1e-5, atol=1e-3)
    x, y = out["tracks"][vis].unbind(-1)
    assert (x > -0.5).all() and (x < W - 0.5).all() and (y > -0.5).all() and (y < H - 0.5).all()
    frame = torch.arange(S)[:, None].expand(S, N)[vis]
    sampled = out["depth"][frame, y.round().long(), x.round().long()]
    z = cam[..., 2][vis]
    assert (z > 0).all()
    assert ((sampled - z).abs() <= 0.03 * z).all()


@pytest.mark.parametrize("background", ["room", "white"])
def test_track_motion(background):
    base = _cfg(background=background, seed=1)
    static = render_scene(base)["track_points_world"]
    torch.testing.assert_close(static, static[:1].expand_as(static), rtol=0, atol=0)
    for motion in ("rigid", "deform"):
        moving = render_scene(dataclasses.replace(base, motion=motion))["track_points_world"]
        # Every object-attached track moves; in the room a share of the tracks sits on the static walls.
        displacement = (moving[-1] - moving[0]).norm(dim=-1)
        assert (displacement > 1e-3).float().mean() > 0.5, motion
        if background == "white":
            assert (displacement > 1e-3).all(), motion


@pytest.mark.parametrize("motion", ["static", "rigid", "deform"])
def test_tracks_stay_on_the_surface(motion):
    """Tracks move and deform with their surface: a good share of the in-view ones pass the depth test in every frame
    (points off the surface would essentially never match the rendered depth)."""
    out = render_scene(_cfg(motion=motion, background="white", num_objects=3, num_tracks=256, seed=8))
    H, W = out["depth"].shape[1:]
    x, y = out["tracks"].unbind(-1)
    z = world_to_camera(out["track_points_world"], out["extrinsics"])[..., 2]
    inside = (x > -0.5) & (x < W - 0.5) & (y > -0.5) & (y < H - 0.5) & (z > 0)
    share = out["track_visibility"].sum(dim=1) / inside.sum(dim=1)
    assert (share > 0.15).all(), share


@pytest.mark.parametrize("fov_deg", [120.0, 200.0, 240.0])
def test_wide_fisheye_sees_past_90_degrees(fov_deg):
    """Fields of view past 180 degrees: rays behind the image plane have negative z-depth and positive range; pixels
    outside the image circle (max_ray_deg) are black and invalid; the lens stays one-to-one over the circle."""
    cfg = _cfg(camera="fisheye", fov_deg=fov_deg, num_frames=1, height=56, width=56)
    out = render_scene(cfg)
    lens = KannalaBrandt.from_matrix(out["intrinsics"].double(), out["distortion"].double())
    assert float(lens.max_angle()[0]) > math.radians(cfg.max_ray_deg)
    rays, has_ray = lens.rays(56, 56)
    angle = torch.rad2deg(ray_angle(rays))
    # Half the field of view lies W / 2 from the principal point (W / 2, H / 2): at pixel (0, H / 2).
    edge = torch.rad2deg(ray_angle(lens.unproject(torch.tensor([[[0.0, 28.0]]], dtype=torch.float64)))).float()
    torch.testing.assert_close(edge, torch.full_like(edge, fov_deg / 2), atol=1e-3, rtol=0)
    inside = has_ray & (angle <= cfg.max_ray_deg)
    # The room surrounds the camera: every ray in the circle hits (pixels on the circle itself may go either way).
    on_circle = (angle - cfg.max_ray_deg).abs() < 1e-4
    assert torch.equal(out["valid"][~on_circle], inside[~on_circle])
    assert (out["images"][:, :, ~inside[0] & ~on_circle[0]] == 0).all()
    assert (out["ray_depth"][out["valid"]] > 0).all()
    if fov_deg > 180:
        behind = out["valid"] & (angle > 90)
        assert behind.any() and (out["depth"][behind] < 0).all()
        assert (~inside).any()


@pytest.mark.parametrize("motion", ["static", "deform"])
def test_panorama_geometry(motion):
    """Equirectangular scenes: every pixel sees the room; the points project back to their pixels; tracks follow the
    panorama's projection and pass a range test."""
    out = render_scene(_cfg(camera="panorama", motion=motion, height=56, width=112, num_tracks=64, seed=3))
    S, H, W = out["valid"].shape
    assert out["valid"].all()
    assert CAMERA_MODELS[int(out["camera_model"][0])] == "equirectangular"
    lens = Equirectangular(W, H)
    pixels = lens.project(out["cam_points"].flatten(1, 2)).unflatten(1, (H, W))
    grid = _pixel_grid(H, W).expand(S, H, W, 2)
    assert (pixels - grid).abs().max() < 1e-3
    assert (out["depth"] < 0).any()  # the half-sphere behind the camera
    cam = world_to_camera(out["track_points_world"], out["extrinsics"])
    torch.testing.assert_close(lens.project(cam), out["tracks"], rtol=0, atol=1e-3)
    assert out["track_visibility"].any()


def test_fov_range_draws_per_scene_and_keeps_the_scene():
    cfg = _cfg(camera="fisheye", fov_deg=180.0, fov_deg_max=220.0, num_frames=1, height=56, width=56)
    focals = {float(render_scene(dataclasses.replace(cfg, seed=seed))["intrinsics"][0, 0, 0]) for seed in range(4)}
    assert len(focals) == 4
    fixed = render_scene(dataclasses.replace(cfg, fov_deg_max=None))
    ranged = render_scene(cfg)
    torch.testing.assert_close(fixed["extrinsics"], ranged["extrinsics"], rtol=0, atol=0)
    with pytest.raises(ValueError, match="fov_deg_max"):
        _cfg(fov_deg=60.0, fov_deg_max=50.0)
    with pytest.raises(ValueError, match="fov_deg must be in"):
        _cfg(camera="fisheye", fov_deg=250.0)


def test_dynamic_scene_has_occluded_and_leaving_tracks():
    out = render_scene(_cfg(motion="rigid", num_objects=6, num_tracks=128, num_frames=4, seed=0))
    vis = out["track_visibility"]
    S, N = vis.shape
    H, W = out["depth"].shape[1:]
    x, y = out["tracks"].unbind(-1)
    z = world_to_camera(out["track_points_world"], out["extrinsics"])[..., 2]
    inside = (x > -0.5) & (x < W - 0.5) & (y > -0.5) & (y < H - 0.5) & (z > 0)
    assert vis.any()
    assert (~inside).any()  # some tracks are outside the view
    assert (inside & ~vis).any()  # some tracks are in view but occluded
    assert (vis.any(dim=0) & ~vis.all(dim=0)).any()  # some track changes visibility over time


def test_white_background():
    out = render_scene(_cfg(background="white", motion="rigid", seed=3))
    valid = out["valid"]
    assert valid.any() and (~valid).any()
    background = ~valid[:, None].expand_as(out["images"])
    assert (out["images"][background] == 1.0).all()
    for key in ("depth", "ray_depth"):
        assert (out[key][~valid] == 0).all()
    assert (out["world_points"][~valid] == 0).all()
    # Cameras on a sphere looking at the origin: the origin projects to the principal point.
    origin = torch.zeros(out["extrinsics"].shape[0], 1, 3)
    pixels, z = project_points(origin, out["extrinsics"], out["intrinsics"])
    torch.testing.assert_close(pixels[:, 0], out["intrinsics"][:, :2, 2], rtol=0, atol=1e-3)
    assert (z > 0).all()
    centres = -(out["extrinsics"][:, :, :3].transpose(1, 2) @ out["extrinsics"][:, :, 3:]).squeeze(-1)
    radii = centres.norm(dim=-1)
    torch.testing.assert_close(radii, radii[:1].expand_as(radii))


def test_camera_trajectory_is_smooth():
    out = render_scene(_cfg(num_frames=6, seed=9))
    ext = out["extrinsics"]
    centres = -(ext[:, :, :3].transpose(1, 2) @ ext[:, :, 3:]).squeeze(-1)
    steps = (centres[1:] - centres[:-1]).norm(dim=-1)
    assert (steps > 0).all() and (steps < 1.0).all()
    rotations = ext[:, :, :3]
    torch.testing.assert_close(rotations @ rotations.transpose(1, 2), torch.eye(3).expand(6, 3, 3), atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.linalg.det(rotations), torch.ones(6), atol=1e-5, rtol=0)


@pytest.mark.parametrize("camera", ["pinhole", "fisheye"])
def test_default_size_renders(camera):
    out = render_scene(SceneConfig(num_frames=4, height=112, width=112, camera=camera))
    assert out["images"].shape == (4, 3, 112, 112)


def test_dataset():
    template = _cfg(num_frames=2, motion="rigid")
    data = SyntheticScenes(3, template, seed=10)
    assert len(data) == 3
    item = data[1]
    expected = render_scene(dataclasses.replace(template, seed=11))
    for key in expected:
        assert torch.equal(item[key], expected[key]), key
    assert torch.equal(data[-1]["images"], data[2]["images"])
    assert not torch.equal(data[0]["images"], data[1]["images"])
    with pytest.raises(IndexError):
        data[3]
    loader = torch.utils.data.DataLoader(data, batch_size=3)
    batch = next(iter(loader))
    assert batch["images"].shape == (3, 2, 3, 56, 70)


@pytest.mark.parametrize("motion", ["static", "rigid", "deform"])
def test_dynamic_mask_and_motion(motion):
    """Objects of moving scenes are dynamic and their pixels' surface points move; the room never does. A pixel's
    motion bounds how far its tracked surface point travels (tracks are surface points too)."""
    out = render_scene(_cfg(motion=motion, num_tracks=0, seed=6))
    valid, dyn, moved = out["valid"], out["dynamic_mask"], out["motion"]
    assert not (dyn & ~valid).any()
    if motion == "static":
        assert not dyn.any() and (moved == 0).all()
        return
    assert dyn.any() and (~dyn & valid).any()
    assert (moved[dyn] > 1e-3).all() and (moved[~dyn] == 0).all()
    # Frame 0's dynamic point cloud, moved by its entities' motion to the last frame, lands on the last frame's
    # surfaces: its maximum motion is at least the straight distance between first and last frame.
    assert float(moved[0][dyn[0]].max()) > 0.05


def _high_frequency_energy(images: torch.Tensor) -> float:
    """Mean |Laplacian| of ``[S, 3, H, W]`` images: how much they vary from pixel to pixel."""
    lap = (4 * images[..., 1:-1, 1:-1] - images[..., :-2, 1:-1] - images[..., 2:, 1:-1]
           - images[..., 1:-1, :-2] - images[..., 1:-1, 2:])
    return float(lap.abs().mean())


@pytest.mark.parametrize("motion", ["rigid", "deform"])
def test_texture_noise_changes_only_the_images_and_moves_with_the_surface(motion):
    cfg = _cfg(motion=motion, height=112, width=112, num_tracks=512, seed=3)
    plain, noisy = render_scene(cfg), render_scene(dataclasses.replace(cfg, texture_noise=0.2))
    for key in plain:  # the same scene: geometry, cameras and tracks untouched by the noise's own generator
        if key != "images":
            assert torch.equal(plain[key], noisy[key]), key
    assert noisy["images"].min() >= 0 and noisy["images"].max() <= 1
    assert _high_frequency_energy(noisy["images"]) > 2 * _high_frequency_energy(plain["images"])
    # Attached to the surface: a visible track point's colour (nearest pixel) changes by shading alone, so
    # frame to frame it changes much less than the colour at a random other pixel does.
    images, tracks, vis = noisy["images"], noisy["tracks"], noisy["track_visibility"]
    H, W = images.shape[-2:]
    px = tracks.round().long()
    inside = vis & (px[..., 0] >= 1) & (px[..., 0] < W - 1) & (px[..., 1] >= 1) & (px[..., 1] < H - 1)
    colour = images.permute(0, 2, 3, 1)[torch.arange(len(images))[:, None], px[..., 1].clamp(0, H - 1),
                                        px[..., 0].clamp(0, W - 1)]  # [S, N, 3]
    both = inside[1:] & inside[:-1]
    same_point = (colour[1:] - colour[:-1]).abs().sum(-1)[both].median()
    other_point = (colour[1:] - colour[:-1].roll(1, dims=1)).abs().sum(-1)[both].median()
    assert both.sum() > 100 and same_point < 0.6 * other_point, (same_point, other_point)


@pytest.mark.parametrize("background", ["room", "white"])
def test_camera_motion_zero_is_a_still_camera_and_the_rest_of_the_scene_stays(background):
    base = dict(num_frames=4, height=56, width=56, num_tracks=8, motion="rigid", background=background, seed=3)
    moving, still = render_scene(SceneConfig(**base)), render_scene(SceneConfig(**base, camera_motion=0.0))
    assert torch.equal(still["extrinsics"], still["extrinsics"][:1].expand_as(still["extrinsics"]))
    assert not torch.equal(moving["extrinsics"][0], moving["extrinsics"][-1])
    assert torch.equal(moving["intrinsics"], still["intrinsics"])  # the same draws: only the path is scaled
    assert torch.equal(render_scene(SceneConfig(**base, camera_motion=1.0))["images"], moving["images"])
    with pytest.raises(ValueError, match="camera_motion must be in"):
        SceneConfig(**base, camera_motion=1.5)
