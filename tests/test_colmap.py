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

from vggt_ft.cameras import mat_to_quat, project_points
from vggt_ft.data.colmap import ColmapScenes, read_depth_map
from vggt_ft.data.synthetic import SceneConfig, render_scene

H, W, S = 84, 112, 3
MODEL_IDS = {"SIMPLE_PINHOLE": 0, "PINHOLE": 1, "SIMPLE_RADIAL": 2, "OPENCV_FISHEYE": 5}


@pytest.fixture(scope="module")
def scene():
    return render_scene(SceneConfig(num_frames=S, height=H, width=W, num_tracks=0, seed=5))


def _model_data(scene, model="PINHOLE", extra=()):
    """Cameras, images and points of the scene in COLMAP's conventions (pixel centres at +0.5)."""
    k = scene["intrinsics"][0].double()
    fx, fy, cx, cy = k[0, 0].item(), k[1, 1].item(), k[0, 2].item() + 0.5, k[1, 2].item() + 0.5
    params = {"PINHOLE": [fx, fy, cx, cy], "SIMPLE_PINHOLE": [fx, cx, cy]}.get(model, [fx, cx, cy, *extra])
    if model == "OPENCV_FISHEYE":
        params = [fx, fy, cx, cy, 0.0, 0.0, 0.0, 0.0]
    # Points: a sparse subset of frame 0's surface, observed by every frame.
    valid = scene["valid"][0].flatten().nonzero()[:, 0][::37]
    points = scene["world_points"][0].reshape(-1, 3)[valid].double()
    images = []
    for s in range(S):
        extrinsics = scene["extrinsics"][s].double()
        qx, qy, qz, qw = mat_to_quat(extrinsics[:, :3]).tolist()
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
    track = " ".join(f"{s + 1} 0" for s in range(S))
    (sparse / "points3D.txt").write_text(
        "".join(f"{pid} {x!r} {y!r} {z!r} 128 128 128 0.5 {track}\n" for pid, (x, y, z) in points))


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
        data += b"".join(struct.pack("<ii", s + 1, 0) for s in range(S))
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
