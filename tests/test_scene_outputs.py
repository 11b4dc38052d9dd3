"""What a person opens after ``vggt-ft predict geometry`` / ``vggt-ft infer``, on fake predictions (no model):
the PLY point cloud read back with plyfile and trimesh (vertex count, colours, a known point), the camera frusta,
the GLB (trimesh), the depth / confidence PNGs (OpenCV), atomic writes and bad input."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch
import trimesh
from plyfile import PlyData

from vggt_ft.scene_outputs import SceneOutputs, frustum_mesh
from vggt_ft.tasks.geometry import GeometryPredictionWriter

S, H, W = 2, 12, 16
FX, FY, CX, CY = 20.0, 22.0, 7.5, 5.5
KNOWN = (1, 4, 9)  # frame, row, column of the pixel with a known colour, depth and the highest confidence
MAGENTA = (255, 0, 255)


def _rotation_y(angle: float) -> torch.Tensor:
    c, s = np.cos(angle), np.sin(angle)
    return torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], dtype=torch.float32)


def _scene(seed: int = 0) -> dict:
    """predict_step's arrays for one scene (no batch dim): frame 1 turned 0.3 rad and moved."""
    g = torch.Generator().manual_seed(seed)
    extrinsics = torch.zeros(S, 3, 4)
    extrinsics[0, :, :3] = torch.eye(3)
    extrinsics[1, :, :3] = _rotation_y(0.3)
    extrinsics[1, :, 3] = torch.tensor([0.2, -0.1, 0.05])
    K = torch.tensor([[FX, 0, CX], [0, FY, CY], [0, 0, 1]]).repeat(S, 1, 1)
    images = torch.rand(S, 3, H, W, generator=g) * 0.9  # never 255 in a channel: the known pixel stands out
    depth = 1 + torch.rand(S, H, W, 1, generator=g)
    conf = 1 + 4 * torch.rand(S, H, W, generator=g)
    s, r, c = KNOWN
    images[s, :, r, c] = torch.tensor(MAGENTA, dtype=torch.float32) / 255
    depth[s, r, c, 0] = 2.5
    conf[s, r, c] = 100.0
    return {"images": images, "extrinsics": extrinsics, "intrinsics": K, "pose_enc": torch.rand(S, 9, generator=g),
            "depth": depth, "depth_conf": conf, "world_points": torch.randn(S, H, W, 3, generator=g),
            "world_points_conf": 1 + torch.rand(S, H, W, generator=g)}


def _prediction(*scenes: dict, names) -> dict:
    out = {k: torch.stack([s[k] for s in scenes]) for k in scenes[0]}
    out["names"] = list(names)
    return out


def _write(writer, prediction: dict, root: Path) -> None:
    writer.write_on_batch_end(SimpleNamespace(default_root_dir=str(root)), None, prediction, None, None, 0)


def _known_point(scene: dict) -> np.ndarray:
    """The known pixel's world point, by hand: camera ((u - cx) z / fx, (v - cy) z / fy, z), world R^T (p - t)."""
    s, r, c = KNOWN
    z = float(scene["depth"][s, r, c, 0])
    camera = np.array([(c - CX) * z / FX, (r - CY) * z / FY, z])
    E = scene["extrinsics"][s].double().numpy()
    return E[:, :3].T @ (camera - E[:, 3])


def _temporaries(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if ".vggt-ft-tmp." in p.name]


def test_geometry_writer_files_in_the_run_folder(tmp_path):
    prediction = _prediction(_scene(0), _scene(1), names=["kitchen", "../a b/c"])
    writer = GeometryPredictionWriter()  # output_dir None: <run folder>/predictions
    _write(writer, prediction, tmp_path / "run")
    out = tmp_path / "run" / "predictions"
    names = ("kitchen", "%2E%2E%2Fa%20b%2Fc")  # "../a b/c" escaped: no separator, no dot
    expected = {f"{n}{suffix}" for n in names for suffix in (".npz", ".ply", "_cameras.ply", ".glb")}
    expected |= {f"{n}/{kind}_{s:04d}.png" for n in names for kind in ("depth", "depth_conf") for s in range(S)}
    assert {p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()} == expected
    assert [p.relative_to(out).as_posix() for p in writer.written][:4] == [
        "kitchen.npz", "kitchen.ply", "kitchen_cameras.ply", "kitchen.glb"]
    assert not _temporaries(tmp_path)
    data = np.load(out / "kitchen.npz")
    assert set(data.files) == {"extrinsics", "intrinsics", "pose_enc", "depth", "depth_conf", "world_points",
                               "world_points_conf", "colors"}
    assert data["colors"].dtype == np.uint8 and data["colors"].shape == (S, H, W, 3)
    assert data["depth"].shape == (S, H, W, 1) and data["depth"].dtype == np.float32
    np.testing.assert_array_equal(data["depth"], prediction["depth"][0].numpy())


def test_point_cloud_read_back_with_plyfile_and_trimesh(tmp_path):
    scene = _scene()
    writer = GeometryPredictionWriter(output_dir=str(tmp_path), conf_percentile=30.0, cameras=False, glb=False,
                                      maps=False)
    _write(writer, _prediction(scene, names=["room"]), tmp_path)
    ply = PlyData.read(str(tmp_path / "room.ply"))
    assert ply.header.splitlines()[1] == "format binary_little_endian 1.0"
    vertex = ply["vertex"].data
    assert vertex.dtype.names == ("x", "y", "z", "red", "green", "blue")

    conf = scene["depth_conf"].numpy()
    keep = conf > np.percentile(conf, 30.0)
    assert len(vertex) == keep.sum() == pytest.approx(0.7 * S * H * W, abs=1)
    colours = np.stack([vertex["red"], vertex["green"], vertex["blue"]], -1)
    expected = (scene["images"].permute(0, 2, 3, 1).numpy() * 255 + 0.5).astype(np.uint8)[keep]
    np.testing.assert_array_equal(colours, expected)
    # The known pixel: one magenta vertex, where its depth and camera put it.
    magenta = np.flatnonzero((colours == MAGENTA).all(-1))
    assert len(magenta) == 1
    points = np.stack([vertex["x"], vertex["y"], vertex["z"]], -1)
    np.testing.assert_allclose(points[magenta[0]], _known_point(scene), atol=1e-5)

    # trimesh, another reader, sees the same cloud.
    cloud = trimesh.load(str(tmp_path / "room.ply"))
    assert isinstance(cloud, trimesh.PointCloud) and len(cloud.vertices) == keep.sum()
    np.testing.assert_allclose(cloud.vertices, points, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(cloud.colors)[:, :3], colours)


def test_point_map_source_cap_and_no_filter(tmp_path):
    scene = _scene()
    writer = GeometryPredictionWriter(output_dir=str(tmp_path / "map"), conf_percentile=0.0, ply_source="point_map",
                                      cameras=False, glb=False, maps=False)
    _write(writer, _prediction(scene, names=["room"]), tmp_path)
    vertex = PlyData.read(str(tmp_path / "map" / "room.ply"))["vertex"].data
    np.testing.assert_allclose(np.stack([vertex["x"], vertex["y"], vertex["z"]], -1),
                               scene["world_points"].numpy().reshape(-1, 3), atol=1e-6)
    capped = GeometryPredictionWriter(output_dir=str(tmp_path / "cap"), conf_percentile=0.0, max_ply_points=50,
                                      cameras=False, glb=False, maps=False)
    _write(capped, _prediction(scene, names=["room"]), tmp_path)
    full = GeometryPredictionWriter(output_dir=str(tmp_path / "full"), conf_percentile=0.0, cameras=False,
                                    glb=False, maps=False)
    _write(full, _prediction(scene, names=["room"]), tmp_path)
    some = PlyData.read(str(tmp_path / "cap" / "room.ply"))["vertex"].data
    every = PlyData.read(str(tmp_path / "full" / "room.ply"))["vertex"].data
    assert len(every) == S * H * W and len(some) == 50 and set(some.tolist()) <= set(every.tolist())


def test_camera_frusta_ply(tmp_path):
    scene = _scene()
    writer = GeometryPredictionWriter(output_dir=str(tmp_path), glb=False, maps=False)
    _write(writer, _prediction(scene, names=["room"]), tmp_path)
    ply = PlyData.read(str(tmp_path / "room_cameras.ply"))
    assert len(ply["vertex"]) == 5 * S and len(ply["face"]) == 6 * S
    mesh = trimesh.load(str(tmp_path / "room_cameras.ply"), process=False)
    assert mesh.vertices.shape == (5 * S, 3) and mesh.faces.shape == (6 * S, 3)
    E = scene["extrinsics"].double().numpy()
    for s in range(S):
        apex, corners = mesh.vertices[5 * s], mesh.vertices[5 * s + 1: 5 * s + 5]
        np.testing.assert_allclose(apex, -E[s, :, :3].T @ E[s, :, 3], atol=1e-6)  # the camera centre
        # The base lies in front of the camera: positive depth in that camera, the image's corners there.
        camera = (E[s, :, :3] @ corners.T).T + E[s, :, 3]
        assert np.allclose(camera[:, 2], camera[0, 2]) and camera[0, 2] > 0
        pixels = camera[:, :2] / camera[:, 2:] * [FX, FY] + [CX, CY]
        np.testing.assert_allclose(pixels, [[-0.5, -0.5], [W - 0.5, -0.5], [W - 0.5, H - 0.5], [-0.5, H - 0.5]],
                                   atol=1e-4)
    # Faces wound outwards: each normal points away from its pyramid's centre.
    centres = mesh.vertices.reshape(S, 5, 3).mean(1)
    outward = np.einsum("fi,fi->f", mesh.face_normals, mesh.triangles_center - centres[np.arange(6 * S) // 6])
    assert (outward > 0).all()
    colours = np.stack([ply["vertex"][c] for c in ("red", "green", "blue")], -1)
    assert colours[0, 2] > colours[0, 0] and colours[-1, 0] > colours[-1, 2]  # frame 0 blue, the last red


def test_glb_holds_the_same_points_and_cameras_in_gltf_axes(tmp_path):
    scene = _scene()
    writer = GeometryPredictionWriter(output_dir=str(tmp_path), maps=False)
    _write(writer, _prediction(scene, names=["room"]), tmp_path)
    vertex = PlyData.read(str(tmp_path / "room.ply"))["vertex"].data
    points = np.stack([vertex["x"], vertex["y"], vertex["z"]], -1)
    glb = trimesh.load(str(tmp_path / "room.glb"))
    assert isinstance(glb, trimesh.Scene) and set(glb.geometry) == {"points", "cameras"}
    cloud = glb.geometry["points"]
    assert len(cloud.vertices) == len(points)
    np.testing.assert_allclose(cloud.vertices, points * [1, -1, -1], atol=1e-5)  # OpenCV -> glTF: (x, -y, -z)
    np.testing.assert_array_equal(np.asarray(cloud.colors)[:, :3],
                                  np.stack([vertex["red"], vertex["green"], vertex["blue"]], -1))
    cameras = PlyData.read(str(tmp_path / "room_cameras.ply"))["vertex"].data
    np.testing.assert_allclose(glb.geometry["cameras"].vertices,
                               np.stack([cameras["x"], cameras["y"], cameras["z"]], -1) * [1, -1, -1], atol=1e-5)


def test_depth_and_confidence_pngs(tmp_path):
    scene = _scene()
    scene["depth"][0, 0, 0, 0] = float("nan")
    writer = GeometryPredictionWriter(output_dir=str(tmp_path), ply=False, cameras=False, glb=False)
    _write(writer, _prediction(scene, names=["room"]), tmp_path)
    assert [p.suffix for p in writer.written] == [".npz"] + [".png"] * 2 * S
    depth = scene["depth"][..., 0].numpy()
    for s in range(S):
        png = cv2.imread(str(tmp_path / "room" / f"depth_{s:04d}.png"))[..., ::-1]
        assert png.shape == (H, W, 3)
        d = np.where(np.isfinite(depth[s]), depth[s], np.nan)
        near, far = np.unravel_index(np.nanargmin(d), d.shape), np.unravel_index(np.nanargmax(d), d.shape)
        assert png[near][2] > png[near][0] and png[far][0] > png[far][2]  # turbo: near blue, far red
        conf = cv2.imread(str(tmp_path / "room" / f"depth_conf_{s:04d}.png"))
        assert conf.shape == (H, W, 3)
    assert (cv2.imread(str(tmp_path / "room" / "depth_0000.png"))[0, 0] == 0).all()  # NaN depth is black


def test_a_failed_write_leaves_nothing_half_written(tmp_path, monkeypatch):
    def fail(self, path, file_type=None, **kwargs):
        Path(path).write_bytes(b"half a glb")
        raise OSError("disk full")

    monkeypatch.setattr(trimesh.Scene, "export", fail)
    writer = GeometryPredictionWriter(output_dir=str(tmp_path), maps=False)
    with pytest.raises(OSError, match="disk full"):
        _write(writer, _prediction(_scene(), names=["room"]), tmp_path)
    assert not (tmp_path / "room.glb").exists() and not _temporaries(tmp_path)


def test_bad_input_names_the_field(tmp_path):
    scene = _scene()
    del scene["depth"]
    with pytest.raises(ValueError, match="'depth'"):
        _write(GeometryPredictionWriter(output_dir=str(tmp_path)), _prediction(scene, names=["room"]), tmp_path)
    with pytest.raises(ValueError, match="ply_source"):
        GeometryPredictionWriter(ply_source="mesh")
    with pytest.raises(ValueError, match="conf_percentile"):
        GeometryPredictionWriter(conf_percentile=100)
    with pytest.raises(ValueError, match=r"colours \[2, 12, 16, 3\]"):
        SceneOutputs().select(np.zeros((2, 12, 16, 3)), np.zeros((2, 12, 15)), np.zeros((2, 12, 16, 3), np.uint8))
    with pytest.raises(ValueError, match=r"intrinsics \[S, 3, 3\]"):
        frustum_mesh(np.zeros((2, 3, 4)), np.zeros((3, 3, 3)), H, W, 0.1)
