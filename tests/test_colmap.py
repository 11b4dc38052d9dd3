"""COLMAP sparse models (text and binary) and MVS depth maps as scenes (vggt_ft.data.colmap).

The fixtures are written here from a synthetic scene, so the cameras and depth are known exactly.
"""

from __future__ import annotations

import shutil
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from vggt_ft.cameras import KannalaBrandt, mat_to_quat, project_points, world_to_camera
from vggt_ft.data.colmap import (
    ColmapCamera,
    ColmapScenes,
    fisheye_camera,
    image_extrinsics,
    read_cameras,
    read_depth_map,
    read_images,
    read_points3d,
)
from vggt_ft.data.synthetic import SceneConfig, render_scene

H, W, S = 84, 112, 3
MODEL_IDS = {"SIMPLE_PINHOLE": 0, "PINHOLE": 1, "SIMPLE_RADIAL": 2, "OPENCV_FISHEYE": 5, "FOV": 7}


@pytest.fixture(scope="module")
def scene():
    return render_scene(SceneConfig(num_frames=S, height=H, width=W, num_tracks=0, seed=5))


def _model_data(scene, model="PINHOLE", extra=()):
    """Cameras, images and points of the scene in COLMAP's conventions (pixel centres at +0.5)."""
    k = scene["intrinsics"][0].double()
    fx, fy, cx, cy = k[0, 0].item(), k[1, 1].item(), k[0, 2].item() + 0.5, k[1, 2].item() + 0.5
    params = {"PINHOLE": [fx, fy, cx, cy], "SIMPLE_PINHOLE": [fx, cx, cy]}.get(model, [fx, cx, cy, *extra])
    if model == "OPENCV_FISHEYE":
        params = [fx, fy, cx, cy, *scene["distortion"][0].double().tolist()]
    elif model == "FOV":
        params = [fx, fy, cx, cy, 0.5]
    # Points: a sparse subset of frame 0's surface, observed by every frame.
    valid = scene["valid"][0].flatten().nonzero()[:, 0][::37]
    points = scene["world_points"][0].reshape(-1, 3)[valid].double()
    images = []
    for s in range(S):
        extrinsics = scene["extrinsics"][s].double()
        qx, qy, qz, qw = mat_to_quat(extrinsics[:, :3]).tolist()
        if model == "OPENCV_FISHEYE":
            pixels = KannalaBrandt.from_matrix(k, scene["distortion"][0].double()).project(
                world_to_camera(points, extrinsics))[None]
        else:
            pixels, _ = project_points(points[None], extrinsics, k)
        obs = [(x + 0.5, y + 0.5, i + 1) for i, (x, y) in enumerate(pixels[0].tolist())]
        images.append((s + 1, (qw, qx, qy, qz), extrinsics[:, 3].tolist(), 1, f"frame_{s}.png", obs))
    return (1, model, W, H, params), images, [(i + 1, p) for i, p in enumerate(points.tolist())]


def _write_text(sparse: Path, camera, images, points) -> None:
    cam_id, model, width, height, params = camera
    (sparse / "cameras.txt").write_text(
        "# Camera list\n" + f"{cam_id} {model} {width} {height} " + " ".join(map(repr, params)) + "\n")
    lines = ["# Image list with two lines of data per image"]
    for image_id, q, t, camera_id, name, obs in images:
        lines.append(" ".join(map(repr, [image_id, *q, *t, camera_id])) + f" {name}")
        lines.append(" ".join(f"{x!r} {y!r} {pid}" for x, y, pid in obs))
    (sparse / "images.txt").write_text("\n".join(lines) + "\n")
    # Point pid is observation pid - 1 of every image (as _model_data lists them): a consistent model.
    track = lambda pid: " ".join(f"{s + 1} {pid - 1}" for s in range(S))  # noqa: E731
    (sparse / "points3D.txt").write_text(
        "".join(f"{pid} {x!r} {y!r} {z!r} 128 128 128 0.5 {track(pid)}\n" for pid, (x, y, z) in points))


def _write_binary(sparse: Path, camera, images, points) -> None:
    cam_id, model, width, height, params = camera
    (sparse / "cameras.bin").write_bytes(
        struct.pack("<Q", 1) + struct.pack("<iiQQ", cam_id, MODEL_IDS[model], width, height)
        + struct.pack(f"<{len(params)}d", *params))
    data = struct.pack("<Q", len(images))
    for image_id, q, t, camera_id, name, obs in images:
        data += struct.pack("<i7di", image_id, *q, *t, camera_id) + name.encode() + b"\0"
        data += struct.pack("<Q", len(obs)) + b"".join(struct.pack("<ddq", x, y, pid) for x, y, pid in obs)
    (sparse / "images.bin").write_bytes(data)
    data = struct.pack("<Q", len(points))
    for pid, (x, y, z) in points:
        data += struct.pack("<QdddBBBdQ", pid, x, y, z, 128, 128, 128, 0.5, S)
        data += b"".join(struct.pack("<ii", s + 1, pid - 1) for s in range(S))
    (sparse / "points3D.bin").write_bytes(data)


def _write_depth_map(path: Path, depth: np.ndarray) -> None:
    height, width = depth.shape
    # COLMAP's column-major (width, height, 1) layout is row-major (height, width) for one channel.
    path.write_bytes(f"{width}&{height}&1&".encode() + depth.astype("<f4").tobytes())


def _write_scene(root: Path, scene, binary: bool, model="PINHOLE", extra=(), nested=False, mvs=True) -> Path:
    sparse = root / "sparse" / "0" if nested else root / "sparse"
    sparse.mkdir(parents=True)
    (root / "images").mkdir()
    for s in range(S):
        rgb = (scene["images"][s].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        cv2.imwrite(str(root / "images" / f"frame_{s}.png"), rgb[..., ::-1])
        if mvs:
            (root / "stereo" / "depth_maps").mkdir(parents=True, exist_ok=True)
            _write_depth_map(root / "stereo" / "depth_maps" / f"frame_{s}.png.geometric.bin",
                             scene["depth"][s].numpy())
    (_write_binary if binary else _write_text)(sparse, *_model_data(scene, model, extra))
    return root


def _match_frames(out, scene):
    """GT frame index of each output frame, found by its extrinsics."""
    err = (out["extrinsics"][:, None] - scene["extrinsics"][None]).abs().flatten(2).amax(-1)
    return err.argmin(1), err.amin(1)


@pytest.mark.parametrize("binary", [False, True], ids=["text", "binary"])
def test_cameras_and_mvs_depth(tmp_path, scene, binary):
    root = _write_scene(tmp_path / "scene", scene, binary, nested=binary)
    dataset = ColmapScenes([root], num_frames=S, out_hw=(H, W))
    out = dataset[0]
    assert out["images"].shape == (S, 3, H, W) and out["valid"].dtype == torch.bool
    frames, err = _match_frames(out, scene)
    assert sorted(frames.tolist()) == list(range(S)) and err.max() < 1e-5
    # The principal point already sits at the centre: no resampling, so everything comes back exactly.
    assert torch.allclose(out["intrinsics"], scene["intrinsics"][frames], atol=1e-5)
    assert torch.equal(out["valid"], scene["valid"][frames])
    assert torch.allclose(out["depth"], scene["depth"][frames], atol=1e-6)
    assert torch.allclose(out["world_points"], scene["world_points"][frames], atol=1e-4)
    assert (out["images"] - scene["images"][frames]).abs().max() <= 0.5 / 255 + 1e-6
    # Without the MVS maps the depth is the sparse points' only.
    sparse = ColmapScenes([root], num_frames=S, out_hw=(H, W), use_mvs_depth=False)[0]
    assert 0 < sparse["valid"].sum() < out["valid"].sum() / 10


def test_item_protocol_and_reference_size(tmp_path, scene):
    root = _write_scene(tmp_path / "scene", scene, binary=True)
    dataset = ColmapScenes([root], num_frames=2, long_side=56, seed=1)
    assert len(dataset) == 1
    assert dataset[0]["images"].shape == (2, 3, 42, 56)
    out = dataset[(0, 5)]  # more frames than images: sampled with repeats
    assert out["images"].shape == (5, 3, 42, 56)
    assert torch.allclose(out["intrinsics"][:, 0, 2], torch.tensor(28.0), atol=0.5)
    assert torch.allclose(out["intrinsics"][:, 1, 2], torch.tensor(21.0), atol=0.5)
    assert out["valid"].any()
    # Same item, same frames; a new epoch may draw others.
    assert torch.equal(dataset[(0, 5)]["extrinsics"], out["extrinsics"])
    with pytest.raises(IndexError, match="out of range"):
        dataset[1]


@pytest.mark.parametrize("binary", [False, True], ids=["text", "binary"])
def test_sparse_depth_from_points(tmp_path, scene, binary):
    root = _write_scene(tmp_path / "scene", scene, binary, model="SIMPLE_PINHOLE", mvs=False)
    _, _, points = _model_data(scene)
    points = torch.tensor([p for _, p in points])
    out = ColmapScenes([root], num_frames=S, out_hw=(H, W))[0]
    valid = out["valid"]
    assert 0 < valid.sum() <= S * len(points)
    # Expected: each point's z at its rounded projection in the output camera, the nearest point winning.
    pixels, z = project_points(points[None].double(), out["extrinsics"].double(), out["intrinsics"].double())
    expected = torch.zeros(S, H, W, dtype=torch.float64)
    for s in range(S):
        for (x, y), depth in zip(pixels[s].round().long().tolist(), z[s].tolist()):
            if 0 <= x < W and 0 <= y < H and depth > 0 and (expected[s, y, x] == 0 or depth < expected[s, y, x]):
                expected[s, y, x] = depth
    assert torch.equal(valid, expected > 0)
    assert torch.allclose(out["depth"], expected.float(), atol=1e-5)
    # Unprojected at the pixel centre: within half a pixel of lateral error of the model's points.
    dist = (out["world_points"][valid][:, None] - points[None]).norm(dim=-1).amin(1)
    assert dist.max() < 0.1


def test_simple_radial_is_undistorted(tmp_path, scene):
    root = _write_scene(tmp_path / "zero", scene, binary=False, model="SIMPLE_RADIAL", extra=(0.0,))
    out = ColmapScenes([root], num_frames=S, out_hw=(H, W))[0]
    frames, _ = _match_frames(out, scene)
    assert (out["images"] - scene["images"][frames]).abs().max() < 0.01
    root = _write_scene(tmp_path / "radial", scene, binary=True, model="SIMPLE_RADIAL", extra=(0.2,))
    distorted = ColmapScenes([root], num_frames=S, out_hw=(H, W))[0]
    # Undistortion resamples the image but keeps the pinhole part of the camera.
    assert torch.allclose(distorted["intrinsics"], out["intrinsics"][0].expand(S, 3, 3), atol=1e-5)
    assert (distorted["images"] - out["images"]).abs().mean() > 1e-3


def test_depth_map_reader_round_trip(tmp_path):
    depth = np.random.default_rng(0).random((5, 7)).astype(np.float32)
    _write_depth_map(tmp_path / "d.bin", depth)
    assert np.array_equal(read_depth_map(tmp_path / "d.bin"), depth)
    (tmp_path / "bad.bin").write_bytes(b"7&5&1&" + depth.tobytes()[:-4])
    with pytest.raises(ValueError, match=r"bad\.bin.*expected 140 bytes"):
        read_depth_map(tmp_path / "bad.bin")


def test_missing_sparse_folder(tmp_path, scene):
    root = _write_scene(tmp_path / "scene", scene, binary=False)
    shutil.rmtree(root / "sparse")
    with pytest.raises(FileNotFoundError, match=r"no COLMAP sparse model.*sparse"):
        ColmapScenes([root])


def test_unsupported_camera_model(tmp_path, scene):
    root = _write_scene(tmp_path / "scene", scene, binary=False, model="OPENCV_FISHEYE")
    with pytest.raises(ValueError, match=r"cameras\.txt.*OPENCV_FISHEYE.*not supported"):
        ColmapScenes([root])


def test_truncated_binary_file(tmp_path, scene):
    root = _write_scene(tmp_path / "scene", scene, binary=True)
    data = (root / "sparse" / "images.bin").read_bytes()
    (root / "sparse" / "images.bin").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"images\.bin: truncated file"):
        ColmapScenes([root])


def test_missing_points_file_named_on_sparse_path(tmp_path, scene):
    root = _write_scene(tmp_path / "scene", scene, binary=True, mvs=False)
    (root / "sparse" / "points3D.bin").unlink()
    dataset = ColmapScenes([root], num_frames=1)
    with pytest.raises(FileNotFoundError, match="points3D"):
        dataset[0]


# --------------------------------------------------------------------------------------------------------------
# Fisheye models read natively (fisheye="native")
# --------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def fisheye_scene():
    # 160 degrees across the width: the corners look past 90 degrees, where z-depth cannot give a range.
    return render_scene(SceneConfig(num_frames=S, height=H, width=W, num_tracks=0, seed=6, camera="fisheye",
                                    fov_deg=160.0))


@pytest.mark.parametrize("binary", [False, True], ids=["text", "binary"])
def test_native_fisheye_with_mvs_depth(tmp_path, fisheye_scene, binary):
    scene = fisheye_scene
    root = _write_scene(tmp_path / "scene", scene, binary, model="OPENCV_FISHEYE")
    with pytest.raises(ValueError, match=r"OPENCV_FISHEYE.*not supported without fisheye='native'"):
        ColmapScenes([root])
    out = ColmapScenes([root], num_frames=S, out_hw=(H, W), centre_principal_point=False, fisheye="native")[0]
    frames, err = _match_frames(out, scene)
    assert sorted(frames.tolist()) == list(range(S)) and err.max() < 1e-5
    assert out["camera_model"].dtype == torch.int64 and out["camera_model"].tolist() == [1] * S
    assert torch.allclose(out["intrinsics"], scene["intrinsics"][frames], atol=1e-5)
    assert torch.allclose(out["distortion"], scene["distortion"][frames], atol=1e-7)
    # The MVS maps hold z: pixels at or past 90 degrees (z <= 0) have no range; all others have the scene's.
    beyond = scene["cam_points"][frames][..., 2] <= 1e-3 * scene["ray_depth"][frames]
    assert beyond.any() and (scene["valid"][frames] & ~beyond).any()
    assert torch.equal(out["valid"], scene["valid"][frames] & ~beyond)
    valid = out["valid"]
    # float32 z over a ray z down to 0.001: the range's relative error grows towards 90 degrees.
    assert torch.allclose(out["ray_depth"][valid], scene["ray_depth"][frames][valid], rtol=1e-4)
    assert torch.allclose(out["depth"][valid], scene["depth"][frames][valid], rtol=1e-5, atol=1e-6)
    assert torch.allclose(out["world_points"][valid], scene["world_points"][frames][valid], atol=1e-4)
    assert (out["ray_depth"][~valid] == 0).all() and (out["world_points"][~valid] == 0).all()


def test_native_keeps_pinhole_frames_pinhole(tmp_path, scene):
    root = _write_scene(tmp_path / "scene", scene, binary=False)
    out = ColmapScenes([root], num_frames=S, out_hw=(H, W), fisheye="native")[0]
    frames, _ = _match_frames(out, scene)
    assert out["camera_model"].tolist() == [0] * S and (out["distortion"] == 0).all()
    assert torch.equal(out["valid"], scene["valid"][frames])
    assert torch.allclose(out["ray_depth"], scene["ray_depth"][frames], rtol=1e-5, atol=1e-6)
    assert torch.allclose(out["depth"], scene["depth"][frames], rtol=1e-5, atol=1e-6)
    # The same cameras and depth as the default reading.
    default = ColmapScenes([root], num_frames=S, out_hw=(H, W))[0]
    for key in ("intrinsics", "extrinsics", "valid"):
        assert torch.equal(out[key], default[key]), key
    assert torch.allclose(out["world_points"], default["world_points"], atol=1e-5)


def test_native_fisheye_sparse_depth(tmp_path, fisheye_scene):
    scene = fisheye_scene
    root = _write_scene(tmp_path / "scene", scene, binary=True, model="OPENCV_FISHEYE", mvs=False)
    _, _, points = _model_data(scene, "OPENCV_FISHEYE")
    points = torch.tensor([p for _, p in points], dtype=torch.float64)
    out = ColmapScenes([root], num_frames=S, out_hw=(H, W), centre_principal_point=False, fisheye="native")[0]
    valid = out["valid"]
    assert 0 < valid.sum() <= S * len(points)
    # Each splatted pixel holds a model point's range, the point put back along the pixel centre's ray: within
    # half a pixel sideways of the point.
    cam = world_to_camera(points[None], out["extrinsics"].double()[:, None])
    for s in range(S):
        ranges = cam[s].norm(dim=-1)
        got = out["ray_depth"][s][valid[s]].double()
        assert (got[:, None] - ranges[None]).abs().amin(1).max() < 1e-5
    dist = (out["world_points"][valid][:, None].double() - points[None]).norm(dim=-1).amin(1)
    assert dist.max() < 0.15


def test_native_fisheye_reference_size(tmp_path, fisheye_scene):
    root = _write_scene(tmp_path / "scene", fisheye_scene, binary=True, model="OPENCV_FISHEYE")
    out = ColmapScenes([root], num_frames=2, long_side=56, fisheye="native")[(0, 2)]
    assert out["images"].shape == (2, 3, 42, 56) and out["ray_depth"].shape == (2, 42, 56)
    # Resized like a pinhole (focal and principal point scale), principal point centred, k1..k4 unchanged.
    assert torch.allclose(out["intrinsics"][:, 0, 2], torch.tensor(28.0), atol=0.5)
    assert torch.allclose(out["distortion"], fisheye_scene["distortion"][:2], atol=1e-7)
    valid = out["valid"]
    assert valid.float().mean() > 0.5
    assert torch.allclose(out["cam_points"].norm(dim=-1)[valid], out["ray_depth"][valid], rtol=1e-5)
    # Nearest-neighbour resampling: every output range is one of its frame's source ranges (float32 z / ray z).
    frames, _ = _match_frames(out, fisheye_scene)
    for i, s in enumerate(frames.tolist()):
        source = fisheye_scene["ray_depth"][s][fisheye_scene["valid"][s]].double().sort().values
        got = out["ray_depth"][i][valid[i]].double()
        at = torch.searchsorted(source, got).clamp(1, len(source) - 1)
        nearest = torch.minimum((source[at] - got).abs(), (source[at - 1] - got).abs())
        assert (nearest <= 1e-4 * got).all()


@pytest.mark.parametrize("binary", [False, True], ids=["text", "binary"])
def test_images_without_points(tmp_path, scene, binary):
    root = _write_scene(tmp_path / "scene", scene, binary, mvs=False)
    path = root / "sparse" / ("images.bin" if binary else "images.txt")
    full, light = read_images(path), read_images(path, with_points=False)
    assert sorted(full) == sorted(light) and all(len(image.xys) for image in full.values())
    for image_id, image in light.items():
        assert image.name == full[image_id].name and np.array_equal(image.qvec, full[image_id].qvec)
        assert np.array_equal(image.tvec, full[image_id].tvec) and image.xys.shape == (0, 2)


def test_native_still_refuses_other_models(tmp_path, scene):
    root = _write_scene(tmp_path / "scene", scene, binary=True, model="FOV")
    with pytest.raises(ValueError, match=r"cameras\.bin.*camera model FOV.*not supported"):
        ColmapScenes([root], fisheye="native")
    with pytest.raises(ValueError, match="fisheye must be"):
        ColmapScenes([root], fisheye="undistort")


@pytest.mark.parametrize("model, params, expected", [
    ("OPENCV_FISHEYE", [50, 51, 40.5, 30.5, 0.1, 0.01, 0.001, 1e-4], [50, 51, 40, 30, 0.1, 0.01, 0.001, 1e-4]),
    ("SIMPLE_RADIAL_FISHEYE", [50, 40.5, 30.5, 0.1], [50, 50, 40, 30, 0.1, 0, 0, 0]),
    ("RADIAL_FISHEYE", [50, 40.5, 30.5, 0.1, 0.01], [50, 50, 40, 30, 0.1, 0.01, 0, 0]),
    ("SIMPLE_FISHEYE", [50, 40.5, 30.5], [50, 50, 40, 30, 0, 0, 0, 0]),
    ("FISHEYE", [50, 51, 40.5, 30.5], [50, 51, 40, 30, 0, 0, 0, 0]),
])
def test_fisheye_models_as_kannala_brandt(model, params, expected):
    K, dist = fisheye_camera(ColmapCamera(1, model, 80, 60, np.array(params, dtype=np.float64)))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    assert np.allclose([fx, fy, cx, cy, *dist], expected)  # principal point shifted by -0.5 pixel
    with pytest.raises(ValueError, match="not a Kannala-Brandt"):
        fisheye_camera(ColmapCamera(1, "OPENCV", 80, 60, np.zeros(8)))


# --------------------------------------------------------------------------------------------------------------
# The same files read by pycolmap (skipped when it is not installed)
# --------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("binary", [False, True], ids=["text", "binary"])
def test_reader_matches_pycolmap(tmp_path, fisheye_scene, binary):
    pycolmap = pytest.importorskip("pycolmap")
    root = _write_scene(tmp_path / "scene", fisheye_scene, binary, model="OPENCV_FISHEYE", mvs=False)
    sparse, ext = root / "sparse", ".bin" if binary else ".txt"
    cameras, images = read_cameras(sparse / f"cameras{ext}"), read_images(sparse / f"images{ext}")
    ids, xyz = read_points3d(sparse / f"points3D{ext}")
    reference = pycolmap.Reconstruction(str(sparse))
    assert sorted(reference.cameras) == sorted(cameras) and sorted(reference.images) == sorted(images)
    for camera_id, camera in cameras.items():
        theirs = reference.cameras[camera_id]
        assert theirs.model.name == camera.model and (theirs.width, theirs.height) == (camera.width, camera.height)
        # Same order (pycolmap: "fx, fy, cx, cy, k1, k2, k3, k4") and the same, unshifted, COLMAP pixels.
        assert theirs.params_info.replace(" ", "") == "fx,fy,cx,cy,k1,k2,k3,k4"
        assert np.array_equal(np.asarray(theirs.params), camera.params)
    points = dict(zip(ids.tolist(), xyz))
    for point_id, point in reference.points3D.items():
        assert np.array_equal(np.asarray(point.xyz), points[point_id])
    K, dist = fisheye_camera(cameras[1])
    ours = KannalaBrandt.from_matrix(torch.from_numpy(K), torch.from_numpy(dist))
    for image_id, image in images.items():
        theirs = reference.images[image_id]
        assert theirs.name == image.name and theirs.camera_id == image.camera_id
        pose = theirs.cam_from_world() if callable(theirs.cam_from_world) else theirs.cam_from_world
        assert np.allclose(pose.matrix(), image_extrinsics(image), atol=1e-12)
        observed = np.array([p.xy for p in theirs.points2D]).reshape(-1, 2)
        assert np.array_equal(observed, image.xys)
        # Projection: pycolmap's pixels are COLMAP's, ours are 0.5 pixel up-left of them.
        cam = world_to_camera(torch.from_numpy(xyz), torch.from_numpy(image_extrinsics(image)))
        front = cam[:, 2] > 0.05  # COLMAP projects only points in front of the camera
        theirs_px = np.asarray(reference.cameras[1].img_from_cam(cam[front].numpy()))
        ours_px = ours.project(cam[front]).numpy()
        assert np.allclose(ours_px + 0.5, theirs_px, atol=1e-6)


@pytest.mark.parametrize("model, params", [
    ("SIMPLE_RADIAL_FISHEYE", [50, 40.5, 30.5, 0.05]),
    ("RADIAL_FISHEYE", [50, 40.5, 30.5, 0.05, -0.01]),
    ("SIMPLE_FISHEYE", [50, 40.5, 30.5]),
    ("FISHEYE", [50, 52, 40.5, 30.5]),
])
def test_fisheye_models_project_like_pycolmap(model, params):
    pycolmap = pytest.importorskip("pycolmap")
    if not hasattr(pycolmap.CameraModelId, model):
        pytest.skip(f"this pycolmap has no {model}")
    theirs = pycolmap.Camera(model=model, width=80, height=60, params=params)
    K, dist = fisheye_camera(ColmapCamera(1, model, 80, 60, np.array(params, dtype=np.float64)))
    ours = KannalaBrandt.from_matrix(torch.from_numpy(K), torch.from_numpy(dist))
    cam = torch.randn(200, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    cam[:, 2] = cam[:, 2].abs() + 0.1
    assert np.allclose(ours.project(cam).numpy() + 0.5, np.asarray(theirs.img_from_cam(cam.numpy())), atol=1e-6)
