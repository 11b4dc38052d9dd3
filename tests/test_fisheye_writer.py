"""``FisheyePredictionWriter`` on fake predictions (no model): rectified views of a grid seen through a known
Kannala-Brandt lens come out straight, OpenCV's fisheye maps agree with ``KannalaBrandt.project``, the PLY cloud
(plyfile) has the right points, colours and confidence filter, the npz keys and shapes, and writes are atomic."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch
from plyfile import PlyData

from vggt_ft.cameras import KannalaBrandt
from vggt_ft.io import save_ply_atomic
from vggt_ft.tasks.fisheye.writer import NPZ_KEYS, FisheyePredictionWriter, rectification_maps

# A mild fisheye, principal point (W / 2, H / 2) as predict_step gives it; 80 degrees at the image's side edges.
H, W = 96, 128
LENS = np.array([46.0, 46.0, 64.0, 48.0, 0.02, -0.005, 0.001, 0.0])
SPACING = 16  # grid line spacing in rectified (pinhole) pixels


def _temporaries(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if ".vggt-ft-tmp." in p.name]


def _prediction(lens: np.ndarray, images: torch.Tensor, names=("scene",), extrinsics=None, ray_depth=None,
                conf=None) -> dict:
    """predict_step's dict for B = 1 scene of S frames sharing ``lens``; ``images [S, 3, h, w]``."""
    S, _, h, w = images.shape
    params = torch.tensor(lens, dtype=torch.float32).expand(S, 8)
    rays, valid = KannalaBrandt(params).rays(h, w)
    K = torch.zeros(S, 3, 3)
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = params[:, 0], params[:, 1], params[:, 2], \
        params[:, 3], 1.0
    if extrinsics is None:
        extrinsics = torch.eye(3, 4).expand(S, 3, 4)
    if ray_depth is None:
        ray_depth = torch.full((S, h, w), 2.0)
    if conf is None:
        conf = torch.linspace(1, 5, S * h * w).reshape(S, h, w)
    world = ray_depth[..., None] * rays
    scene = {"images": images, "extrinsics": extrinsics, "intrinsics": K, "distortion": params[:, 4:],
             "ray_depth": ray_depth, "ray_depth_conf": conf, "world_points": world, "world_points_conf": conf + 1,
             "rays": rays, "ray_valid": valid}
    out = {k: v[None] for k, v in scene.items()}
    out["names"] = list(names)
    return out


def _write(writer: FisheyePredictionWriter, prediction: dict, root: Path) -> None:
    trainer = SimpleNamespace(default_root_dir=str(root))
    writer.write_on_batch_end(trainer, None, prediction, None, None, 0)


def _grid(xp: np.ndarray, yp: np.ndarray, K: np.ndarray, sigma: float = 1.5) -> np.ndarray:
    """Intensity in [0, 1] of a grid of soft dark lines through the pinhole ``K``'s centre, every SPACING px."""
    def offset(u, c):
        return (u - c + SPACING / 2) % SPACING - SPACING / 2

    dark = np.maximum(np.exp(-offset(xp, K[0, 2]) ** 2 / (2 * sigma ** 2)),
                      np.exp(-offset(yp, K[1, 2]) ** 2 / (2 * sigma ** 2)))
    return 1 - 0.9 * dark


def _fisheye_grid(lens: np.ndarray, K_pinhole: np.ndarray, supersample: int = 3) -> np.ndarray:
    """``[H, W]`` the grid of the pinhole ``K_pinhole`` as the fisheye ``lens`` sees it, 3 x 3 supersampled.

    Inverts theta_d by interpolating a dense table (not KannalaBrandt.unproject): an independent reference."""
    fx, fy, cx, cy = lens[:4]
    table = np.linspace(0.0, math.pi / 2 - 1e-3, 20001)  # the pinhole sees only theta < 90 degrees
    table_d = KannalaBrandt.distort(torch.from_numpy(table), torch.from_numpy(lens[4:])).numpy()
    assert (np.diff(table_d) > 0).all()
    off = (np.arange(supersample) + 0.5) / supersample - 0.5
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    px = xs[..., None, None] + off[None, None, None, :]
    py = ys[..., None, None] + off[None, None, :, None]
    a, b = (px - cx) / fx, (py - cy) / fy
    r = np.hypot(a, b)
    theta = np.interp(r, table_d, table)
    seen = r < table_d[-1]
    scale = np.tan(theta) / np.maximum(r, 1e-12)  # normalised pinhole coordinates = tan(theta) (a, b) / r
    value = _grid(K_pinhole[0, 0] * scale * a + K_pinhole[0, 2], K_pinhole[1, 1] * scale * b + K_pinhole[1, 2],
                  K_pinhole)
    return np.where(seen, value, 0.0).mean(axis=(-1, -2))


def _line_residuals(image: np.ndarray, K: np.ndarray, valid: np.ndarray) -> list[float]:
    """Max distance (px) of each grid line's centre points from the straight line fitted to them. Centres: the
    darkness-weighted mean across a +-5 px window around the line's true place, per row (vertical lines) or
    column (horizontal ones), away from the crossing lines."""
    dark = 1.0 - image
    residuals = []
    for axis in (0, 1):  # 0: vertical lines (x = const), 1: horizontal ones
        img, ok = (dark, valid) if axis == 0 else (dark.T, valid.T)
        centre, other_centre = (K[0, 2], K[1, 2]) if axis == 0 else (K[1, 2], K[0, 2])
        n_along, n_across = img.shape
        for k in range(-8, 9):
            x0 = centre + k * SPACING
            cols = np.arange(round(x0) - 5, round(x0) + 6)
            if cols[0] < 0 or cols[-1] >= n_across:
                continue
            rows = [y for y in range(n_along) if abs((y - other_centre + SPACING / 2) % SPACING - SPACING / 2) > 4
                    and ok[y, cols].all()]
            if len(rows) < 10:
                continue
            w = img[rows][:, cols]
            x = (w * cols).sum(1) / w.sum(1)
            fit = np.polyval(np.polyfit(rows, x, 1), rows)
            residuals.append(float(np.abs(x - fit).max()))
    return residuals


def test_opencv_fisheye_maps_match_kannala_brandt_project():
    """cv2.fisheye.initUndistortRectifyMap == KannalaBrandt.project of the pinhole's rays (pixel centres, no
    0.5 shift, same polynomial), valid == within max_angle, and cv2.remap reads integer coordinates as pixel
    centres."""
    lenses = [LENS, np.array([40.0, 38.0, 61.3, 50.7, -0.3, 0.05, -0.01, 0.002]),
              np.array([60.0, 60.0, 64.0, 48.0, 0.3, 0.1, 0.0, 0.0])]
    for lens in lenses:
        for fov in (60.0, 100.0, 150.0):
            map_x, map_y, valid, K = rectification_maps(lens, H, W, fov)
            assert K[0, 0] == pytest.approx(W / 2 / math.tan(math.radians(fov / 2)))
            ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
            rays = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones_like(xs)], -1)
            kb = KannalaBrandt(torch.tensor(lens))
            pixels, ok = kb.project(torch.from_numpy(rays.reshape(-1, 3)), return_valid=True)
            pixels, ok = pixels.numpy().reshape(H, W, 2), ok.numpy().reshape(H, W)
            np.testing.assert_array_equal(valid, ok)
            assert np.abs(map_x - pixels[..., 0])[valid].max() < 1e-3
            assert np.abs(map_y - pixels[..., 1])[valid].max() < 1e-3
            assert (map_x[~valid] == -1).all() and (map_y[~valid] == -1).all()
    # The strongly barrel lens stops at 60 degrees: a 150-degree view has black corners.
    assert not rectification_maps(lenses[1], H, W, 150.0)[2].all()
    image = np.arange(12, dtype=np.float32).reshape(3, 4)
    sampled = cv2.remap(image, np.array([[0.0, 2.0, 1.5]], np.float32), np.array([[0.0, 1.0, 2.0]], np.float32),
                        cv2.INTER_LINEAR)
    np.testing.assert_allclose(sampled, [[0.0, 6.0, 9.5]])


def test_rectified_grid_lines_come_out_straight(tmp_path):
    _, _, valid, K = rectification_maps(LENS, H, W, 100.0)
    fisheye = _fisheye_grid(LENS, K)
    images = torch.from_numpy(fisheye).float().expand(1, 3, H, W)
    writer = FisheyePredictionWriter(output_dir=str(tmp_path / "out"), ply=False)
    _write(writer, _prediction(LENS, images), tmp_path)
    png = tmp_path / "out" / "scene" / "rectified_0000.png"
    rectified = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
    assert rectified.shape == (H, W, 3) and rectified.dtype == np.uint8
    rectified = rectified[..., 1].astype(np.float64) / 255
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    reference = _grid(xs, ys, K)
    assert valid.all()  # this lens covers the whole 100-degree view
    # Resampling the fisheye blurs (its corners have ~3x fewer pixels per degree), so: on average close.
    # Measured: 0.047; the principal point half a pixel off gives 0.09.
    assert np.abs(rectified - reference).mean() < 0.065
    residuals = _line_residuals(rectified, K, valid)
    assert len(residuals) >= 12 and max(residuals) < 0.35, residuals
    # The same image rectified with a wrong lens: bent lines, far from the pinhole grid.
    wrong = LENS.copy()
    wrong[4] = 0.3
    map_x, map_y, ok, _ = rectification_maps(wrong, H, W, 100.0)
    bent = cv2.remap((fisheye * 255 + 0.5).astype(np.uint8), map_x, map_y, cv2.INTER_LINEAR) / 255
    assert np.abs(bent - reference)[ok].mean() > 3 * np.abs(rectified - reference).mean()
    assert max(_line_residuals(bent, K, ok)) > 1.0


def test_rays_past_the_lens_range_are_black(tmp_path):
    lens = np.array([40.0, 40.0, 64.0, 48.0, -0.4, 0.0, 0.0, 0.0])  # theta_d peaks at 52 degrees
    max_angle = float(KannalaBrandt(torch.tensor(lens)).max_angle())
    assert math.degrees(max_angle) == pytest.approx(math.degrees(math.sqrt(1 / 1.2)), abs=1e-6)
    writer = FisheyePredictionWriter(output_dir=str(tmp_path), ply=False, rectified_fov_deg=120.0)
    _write(writer, _prediction(lens, torch.ones(1, 3, H, W)), tmp_path)
    rectified = cv2.imread(str(tmp_path / "scene" / "rectified_0000.png"))
    _, _, valid, K = rectification_maps(lens, H, W, 120.0)
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    theta = np.arctan(np.hypot(xs - K[0, 2], ys - K[1, 2]) / K[0, 0])
    np.testing.assert_array_equal(valid, theta <= max_angle)
    assert 0.2 < (~valid).mean() < 0.8
    assert (rectified[~valid] == 0).all()
    # Inside, away from the circle's edge (bilinear reads one pixel beyond), the white image stays white.
    assert (rectified[theta < max_angle - 0.05] == 255).all()


def _small_scene(S=2, h=12, w=16):
    torch.manual_seed(0)
    images = torch.rand(S, 3, h, w)
    lens = np.array([7.0, 7.0, w / 2, h / 2, 0.02, 0.0, 0.0, 0.0])  # ~ 70 degrees at the corners
    angle = 0.3
    R = torch.tensor([[math.cos(angle), 0.0, math.sin(angle)], [0.0, 1.0, 0.0],
                      [-math.sin(angle), 0.0, math.cos(angle)]])
    extrinsics = torch.stack([torch.eye(3, 4), torch.cat([R, torch.tensor([[0.5], [-0.2], [0.1]])], 1)])[:S]
    ray_depth = 1 + torch.rand(S, h, w)
    conf = 1 + 4 * torch.rand(S, h, w)
    return lens, images, extrinsics, ray_depth, conf


def test_ply_points_colours_and_confidence_filter(tmp_path):
    lens, images, extrinsics, ray_depth, conf = _small_scene()
    lens[4] = -0.2  # theta_d peaks at 0.86 (6 px): the corners have no ray
    prediction = _prediction(lens, images, extrinsics=extrinsics, ray_depth=ray_depth, conf=conf)
    valid = prediction["ray_valid"][0].numpy()
    assert 0 < valid.mean() < 1
    writer = FisheyePredictionWriter(output_dir=str(tmp_path), rectify=False, conf_percentile=30.0)
    _write(writer, prediction, tmp_path)
    ply = PlyData.read(str(tmp_path / "scene.ply"))
    assert ply.header.splitlines()[1] == "format binary_little_endian 1.0"
    vertex = ply["vertex"].data
    assert vertex.dtype.names == ("x", "y", "z", "red", "green", "blue")
    assert vertex["x"].dtype == np.float32 and vertex["red"].dtype == np.uint8

    c = conf.numpy()
    keep = valid & (c > np.percentile(c[valid], 30.0))
    assert len(vertex) == keep.sum() == pytest.approx(0.7 * valid.sum(), abs=1)
    # range x ray in each camera, moved to frame 0: world = R^T (camera - t).
    rays = prediction["rays"][0].double().numpy()
    E = extrinsics.double().numpy()
    camera = ray_depth.double().numpy()[..., None] * rays
    world = np.einsum("sji,shwj->shwi", E[:, :, :3], camera - E[:, None, None, :, 3])
    points = np.stack([vertex["x"], vertex["y"], vertex["z"]], -1)
    np.testing.assert_allclose(points, world[keep], atol=1e-5)
    assert np.abs(points[:, 0] - points[:, 0].mean()).max() > 0.1  # frame 1's points did move
    colours = (images.permute(0, 2, 3, 1).numpy() * 255 + 0.5).astype(np.uint8)[keep]
    np.testing.assert_array_equal(np.stack([vertex["red"], vertex["green"], vertex["blue"]], -1), colours)

    # The point head instead, filtered on its own confidence; 0 keeps every valid pixel.
    writer = FisheyePredictionWriter(output_dir=str(tmp_path / "map"), rectify=False, conf_percentile=0.0,
                                     ply_source="point_map")
    _write(writer, prediction, tmp_path)
    vertex = PlyData.read(str(tmp_path / "map" / "scene.ply"))["vertex"].data
    np.testing.assert_allclose(np.stack([vertex["x"], vertex["y"], vertex["z"]], -1),
                               prediction["world_points"][0].numpy()[valid], atol=1e-6)


def test_ply_point_cap_draws_a_subset(tmp_path):
    lens, images, extrinsics, ray_depth, conf = _small_scene()
    prediction = _prediction(lens, images, extrinsics=extrinsics, ray_depth=ray_depth, conf=conf)
    full = FisheyePredictionWriter(output_dir=str(tmp_path / "full"), rectify=False, max_ply_points=None)
    capped = FisheyePredictionWriter(output_dir=str(tmp_path / "capped"), rectify=False, max_ply_points=50)
    _write(full, prediction, tmp_path)
    _write(capped, prediction, tmp_path)
    every = PlyData.read(str(tmp_path / "full" / "scene.ply"))["vertex"].data
    some = PlyData.read(str(tmp_path / "capped" / "scene.ply"))["vertex"].data
    assert len(every) > 50 and len(some) == 50
    assert set(some.tolist()) <= set(every.tolist())


def test_npz_arrays_and_files_in_the_run_folder(tmp_path):
    lens, images, extrinsics, ray_depth, conf = _small_scene(S=3)
    one = _prediction(lens, images, extrinsics=torch.eye(3, 4).expand(3, 3, 4), ray_depth=ray_depth, conf=conf)
    # Two scenes in one batch, one with a name that is not a safe file name.
    prediction = {k: torch.cat([v, v]) if k != "names" else ["kitchen", "../a b/c"] for k, v in one.items()}
    writer = FisheyePredictionWriter()  # output_dir None: <run folder>/predictions
    run = tmp_path / "run"
    _write(writer, prediction, run)
    out = run / "predictions"
    expected = {"kitchen.npz", "kitchen.ply", "%2E%2E%2Fa%20b%2Fc.npz", "%2E%2E%2Fa%20b%2Fc.ply"} | {
        f"{scene}/rectified_{s:04d}.png" for scene in ("kitchen", "%2E%2E%2Fa%20b%2Fc") for s in range(3)}
    assert {str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()} == expected
    assert [p.relative_to(out).as_posix() for p in writer.written][:2] == ["kitchen.npz", "kitchen.ply"]
    assert not _temporaries(tmp_path)
    assert prediction["names"] == ["kitchen", "../a b/c"]  # the writer does not consume the prediction

    data = np.load(out / "kitchen.npz")
    S, h, w = 3, 12, 16
    shapes = {"extrinsics": (S, 3, 4), "intrinsics": (S, 3, 3), "distortion": (S, 4), "ray_depth": (S, h, w),
              "ray_depth_conf": (S, h, w), "world_points": (S, h, w, 3), "world_points_conf": (S, h, w),
              "ray_valid": (S, h, w), "rectified_intrinsics": (S, 3, 3), "colors": (S, h, w, 3)}
    assert set(data.files) == set(NPZ_KEYS) | {"rectified_intrinsics", "colors"} == set(shapes)
    dtypes = {"ray_valid": np.bool_, "colors": np.uint8}
    for key, shape in shapes.items():
        assert data[key].shape == shape, key
        assert data[key].dtype == dtypes.get(key, np.float32), key
    np.testing.assert_array_equal(data["ray_depth"], ray_depth.numpy())
    # The input pixels, for `vggt-ft view`'s point colours.
    np.testing.assert_array_equal(data["colors"], (images.permute(0, 2, 3, 1).numpy() * 255 + 0.5).astype(np.uint8))
    assert data["rectified_intrinsics"][0, 0, 0] == pytest.approx(w / 2 / math.tan(math.radians(50)))


def test_a_failed_write_leaves_nothing_behind(tmp_path, monkeypatch):
    def fail(self, stream):
        Path(stream).write_bytes(b"half a ply")
        raise OSError("disk full")

    monkeypatch.setattr(PlyData, "write", fail)
    with pytest.raises(OSError, match="disk full"):
        save_ply_atomic(tmp_path / "cloud.ply", np.zeros((4, 3)), np.zeros((4, 3), np.uint8))
    assert not list(tmp_path.iterdir())


def test_save_ply_atomic_checks_its_inputs(tmp_path):
    path = save_ply_atomic(tmp_path / "plain.ply", np.arange(6, dtype=np.float64).reshape(2, 3))
    vertex = PlyData.read(str(path))["vertex"].data
    assert vertex.dtype.names == ("x", "y", "z") and vertex["z"].tolist() == [2.0, 5.0]
    assert len(PlyData.read(str(save_ply_atomic(tmp_path / "empty.ply", np.zeros((0, 3)))))["vertex"].data) == 0
    with pytest.raises(ValueError, match="uint8"):
        save_ply_atomic(tmp_path / "bad.ply", np.zeros((2, 3)), np.ones((2, 3)))
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        save_ply_atomic(tmp_path / "bad.ply", np.zeros((2, 4)))
    with pytest.raises(ValueError, match="rectified_fov_deg"):
        FisheyePredictionWriter(rectified_fov_deg=180.0)
    with pytest.raises(ValueError, match="ply_source"):
        FisheyePredictionWriter(ply_source="depth")
    assert not _temporaries(tmp_path)
