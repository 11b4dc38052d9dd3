"""Dynamic Replica sequences (vggt_ft.data.dynamic_replica) from small files in the release layout, written at test
time from a synthetic moving scene whose cameras are re-expressed as PyTorch3D NDC cameras.

The camera conversion is checked against PyTorch3D's conventions implemented here independently: the documented
projection (``X_view = X_world @ R + T``, ``x_ndc = fx X / Z + px`` with +X left, +Y up) and the rasterizer's pixel
centres (``PixToNonSquareNdc`` in ``pytorch3d/csrc/rasterize_points/rasterization_utils.h``, the x index reversed
because +X points left), never through the loader's own formula."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import cv2
import jsonargparse
import numpy as np
import pytest
import torch
from torch.utils.data import Dataset

from vggt_ft.cameras import project_points
from vggt_ft.data.dynamic_replica import DynamicReplicaScenes, load_trajectory, opencv_from_pytorch3d
from vggt_ft.data.synthetic import SceneConfig, render_scene

H, W, T, N = 28, 42, 4, 200
FLIP = np.diag([-1.0, -1.0, 1.0])
FLOAT_KEYS = ("images", "depth", "world_points", "cam_points", "extrinsics", "intrinsics", "track_points_world",
              "tracks")


class NotWeights:  # a pickled object torch.load(weights_only=True) must refuse
    def __init__(self, value):
        self.value = value


@pytest.fixture(scope="module")
def scene():
    return render_scene(SceneConfig(num_frames=T, height=H, width=W, num_tracks=N, motion="rigid", seed=5))


# -- PyTorch3D conventions, written out independently of the loader ------------------------------------------------


def _ndc_range(s1: int, s2: int) -> float:
    return 2.0 * s1 / s2 if s1 > s2 else 2.0  # NonSquareNdcRange


def _pix_to_ndc(i, s1: int, s2: int):
    """NDC of pixel ``i``'s centre along an axis of ``s1`` pixels (the rasterizer's PixToNonSquareNdc)."""
    r = _ndc_range(s1, s2)
    return -r / 2 + (r * i + r / 2) / s1


def _ndc_to_pixel(x_ndc, y_ndc, h: int, w: int):
    """Image pixel (column, row; integer = pixel centre) whose centre has NDC ``(x_ndc, y_ndc)``: the rasterizer's
    index ``i`` runs against the image axes (+X left, +Y up), image column ``c = W - 1 - i``."""
    # _pix_to_ndc is affine in i: invert it.
    ix = (x_ndc - _pix_to_ndc(0, w, h)) / (_pix_to_ndc(1, w, h) - _pix_to_ndc(0, w, h))
    iy = (y_ndc - _pix_to_ndc(0, h, w)) / (_pix_to_ndc(1, h, w) - _pix_to_ndc(0, h, w))
    return w - 1 - ix, h - 1 - iy


def _p3d_project(points, R, T, f, p):
    """``(x_ndc, y_ndc, z_view)``: PyTorch3D PerspectiveCameras in NDC (docs/notes/cameras.md)."""
    view = points @ R + T
    return f[0] * view[:, 0] / view[:, 2] + p[0], f[1] * view[:, 1] / view[:, 2] + p[1], view[:, 2]


def _p3d_cameras(scene):
    """The scene's OpenCV cameras as PyTorch3D NDC-isotropic ones (R, T, focal, principal point per frame)."""
    s = min(H, W) / 2.0
    cams = []
    for t in range(T):
        E = scene["extrinsics"][t].double().numpy()
        K = scene["intrinsics"][t].double().numpy()
        R = E[:, :3].T @ FLIP  # OpenCV R = FLIP R_p3d^T
        Tp = FLIP @ E[:, 3]
        f = np.array([K[0, 0], K[1, 1]]) / s
        # ndc of our principal point (a pixel coordinate) by the rasterizer's pixel-centre relation
        i_x, i_y = W - 1 - K[0, 2], H - 1 - K[1, 2]
        p = np.array([_pix_to_ndc(i_x, W, H), _pix_to_ndc(i_y, H, W)])
        cams.append((R, Tp, f, p))
    return cams


def _write(root: Path, scene, split="train", name="seq_a", traj_offset=0.5, bad_traj=False, depth_bits=None,
           annotate=None) -> Path:
    """Files of one sequence (left and right views) and the annotation list; traj_2d in PyTorch3D screen space
    (``traj_offset`` 0.5: the pixel centre + 0.5, the release's corner origin); ``annotate`` changes the cameras
    written to the annotations (not those the files were made with)."""
    data = root / split
    cams = _p3d_cameras(scene)
    entries = []
    for view in ("left", "right"):
        folder = data / f"{name}_source_{view}"
        for sub in ("images", "depths", "masks", "trajectories"):
            (folder / sub).mkdir(parents=True, exist_ok=True)
        for t in range(T):
            rgb = (scene["images"][t].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
            cv2.imwrite(str(folder / "images" / f"{name}_{view}-{t:04d}.png"), rgb[..., ::-1])
            bits = scene["depth"][t].numpy().astype(np.float16).view(np.uint16)
            if depth_bits is not None:
                bits = depth_bits(t, bits)
            cv2.imwrite(str(folder / "depths" / f"{name}_{view}_{t:04d}.geometric.png"), bits)
            cv2.imwrite(str(folder / "masks" / f"{name}_{view}_{t:04d}.png"),
                        scene["dynamic_mask"][t].numpy().astype(np.uint8) * 255)
            R, Tp, f, p = cams[t]
            world = scene["track_points_world"][t].double().numpy()
            x_ndc, y_ndc, z = _p3d_project(world, R, Tp, f, p)
            cx, cy = _ndc_to_pixel(x_ndc, y_ndc, H, W)
            traj = {
                "traj_3d_world": torch.from_numpy(world).float(),
                "traj_2d": torch.from_numpy(np.stack([cx + traj_offset, cy + traj_offset, 1 / z], -1)).float(),
                "verts_inds_vis": scene["track_visibility"][t].clone(),
                "img": torch.from_numpy(rgb),
                "instances": torch.zeros(N, dtype=torch.int64),
            }
            if bad_traj:
                traj["verts_inds_vis"] = NotWeights(traj["verts_inds_vis"].numpy())
            torch.save(traj, folder / "trajectories" / f"{t:06d}.pth")
            rel = f"{name}_source_{view}"
            if annotate is not None:
                R, Tp, f, p = annotate(R, Tp, f, p)
            entries.append({
                "sequence_name": name, "frame_number": t, "frame_timestamp": t / 30.0, "camera_name": view,
                "image": {"path": f"{rel}/images/{name}_{view}-{t:04d}.png", "size": [H, W]},
                "depth": {"path": f"{rel}/depths/{name}_{view}_{t:04d}.geometric.png", "scale_adjustment": 1.0,
                          "mask_path": None},
                "mask": {"path": f"{rel}/masks/{name}_{view}_{t:04d}.png", "mass": 1.0},
                "viewpoint": {"R": R.tolist(), "T": Tp.tolist(), "focal_length": f.tolist(),
                              "principal_point": p.tolist(), "intrinsics_format": "ndc_isotropic"},
                "meta": {}, "trajectories": {"path": f"{rel}/trajectories/{t:06d}.pth"},
            })
    path = data / f"frame_annotations_{split}.jgz"
    old = []
    if path.is_file():
        with gzip.open(path, "rt") as file:
            old = [e for e in json.load(file) if e["sequence_name"] != name]
    with gzip.open(path, "wt") as file:
        json.dump(old + entries, file)
    return data


def _dataset(root, **kwargs):
    kwargs = {"num_frames": T, "out_hw": (H, W), "centre_principal_point": False, "num_tracks": None, **kwargs}
    return DynamicReplicaScenes(root, **kwargs)


# -- tests ---------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("hw", [(28, 42), (42, 28), (30, 30)])
def test_camera_conversion_matches_pytorch3d_projection(hw):
    h, w = hw
    rng = np.random.default_rng(1)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R = q * np.sign(np.linalg.det(q))
    Tp = np.array([0.2, -0.1, 4.0])
    f, p = np.array([1.7, 1.9]), np.array([0.08, -0.05])
    points = rng.normal(size=(50, 3)) @ R.T * 0.8  # around the origin, in front of the camera
    x_ndc, y_ndc, z = _p3d_project(points, R, Tp, f, p)
    assert (z > 0).all()
    expected = np.stack(_ndc_to_pixel(x_ndc, y_ndc, h, w), -1)
    E, K = opencv_from_pytorch3d(R, Tp, f, p, hw, "ndc_isotropic")
    pixels, depth = project_points(torch.from_numpy(points), torch.from_numpy(E), torch.from_numpy(K))
    assert np.allclose(pixels.numpy(), expected, atol=1e-9)
    assert np.allclose(depth.numpy(), z)  # z-depth is PyTorch3D's view z
    # The documented screen space (origin at the top-left pixel's corner) is half a pixel from ours: a loader that
    # uses PyTorch3D's screen principal point W / 2 - px * s directly is off by 0.5.
    s = min(h, w) / 2
    assert np.isclose(K[0, 2], w / 2 - p[0] * s - 0.5) and np.isclose(K[1, 2], h / 2 - p[1] * s - 0.5)
    # Legacy ndc_norm_image_bounds: each axis scaled by its own half size.
    E2, K2 = opencv_from_pytorch3d(R, Tp, f, p, hw, "ndc_norm_image_bounds")
    assert np.allclose(E2, E) and np.allclose(K2[[0, 1], [0, 1]], f * [w / 2, h / 2])
    assert np.allclose(K2[:2, 2], [w / 2 - p[0] * w / 2 - 0.5, h / 2 - p[1] * h / 2 - 0.5])
    with pytest.raises(ValueError, match="unknown intrinsics_format 'screen'"):
        opencv_from_pytorch3d(R, Tp, f, p, hw, "screen")


def test_keys_shapes_dtypes_and_epoch_seeding(tmp_path, scene):
    _write(tmp_path, scene)
    dataset = _dataset(tmp_path, num_tracks=16, out_hw=None, long_side=56, centre_principal_point=True)
    assert len(dataset) == 1 and DynamicReplicaScenes.takes_frame_count
    out = dataset[(0, 3)]
    S, (h, w) = 3, (28, 56)
    shapes = {"images": (S, 3, h, w), "depth": (S, h, w), "valid": (S, h, w), "world_points": (S, h, w, 3),
              "cam_points": (S, h, w, 3), "extrinsics": (S, 3, 4), "intrinsics": (S, 3, 3),
              "dynamic_mask": (S, h, w), "dynamic_mask_valid": (S,), "track_points_world": (S, 16, 3),
              "tracks": (S, 16, 2), "track_visibility": (S, 16), "track_valid": (S, 16), "frame_indices": (S,)}
    for key, shape in shapes.items():
        assert tuple(out[key].shape) == shape, key
    for key in FLOAT_KEYS:
        assert out[key].dtype == torch.float32 and torch.isfinite(out[key]).all(), key
    for key in ("valid", "dynamic_mask", "dynamic_mask_valid", "track_visibility", "track_valid"):
        assert out[key].dtype == torch.bool, key
    assert out["name"] == "seq_a" and (out["frame_indices"].diff() == 1).all()
    assert torch.equal(dataset[(0, 3)]["frame_indices"], out["frame_indices"])
    starts = set()
    for epoch in range(6):
        dataset.set_epoch(epoch)
        starts.add(int(dataset[(0, 2)]["frame_indices"][0]))
    assert len(starts) > 1
    right = _dataset(tmp_path, camera="right", num_tracks=0)[0]
    assert "tracks" not in right and right["images"].shape == (T, 3, H, W)


def test_cameras_tracks_and_depth_follow_the_pytorch3d_formulas(tmp_path, scene):
    _write(tmp_path, scene)
    cams = _p3d_cameras(scene)
    out = _dataset(tmp_path)[0]
    # Our cameras are the scene's (whose PyTorch3D form was derived through the rasterizer's pixel centres).
    assert torch.allclose(out["extrinsics"], scene["extrinsics"], atol=1e-5)
    assert torch.allclose(out["intrinsics"], scene["intrinsics"], atol=1e-4)
    # Tracks: traj_3d_world projected by PyTorch3D's NDC formula lands on out["tracks"].
    valid = out["track_valid"]
    for t in range(T):
        R, Tp, f, p = cams[t]
        world = out["track_points_world"][t].double().numpy()
        x_ndc, y_ndc, _ = _p3d_project(world, R, Tp, f, p)
        expected = np.stack(_ndc_to_pixel(x_ndc, y_ndc, H, W), -1)
        assert np.allclose(out["tracks"][t][valid[t]].numpy(), expected[valid[t].numpy()], atol=1e-3)
    pixels, _ = project_points(out["track_points_world"].double(), out["extrinsics"].double(),
                               out["intrinsics"].double())
    assert torch.allclose(pixels[valid], out["tracks"].double()[valid], atol=1e-3)
    # A depth pixel unprojects to the world point PyTorch3D's camera implies for that pixel's centre.
    t, (y, x) = 1, np.argwhere(out["valid"][1].numpy())[23]
    R, Tp, f, p = cams[t]
    z = float(out["depth"][t, y, x])
    x_ndc, y_ndc = _pix_to_ndc(W - 1 - x, W, H), _pix_to_ndc(H - 1 - y, H, W)
    view = np.array([(x_ndc - p[0]) / f[0] * z, (y_ndc - p[1]) / f[1] * z, z])
    world = (view - Tp) @ R.T  # X_view = X_world @ R + T
    assert np.allclose(out["world_points"][t, y, x].numpy(), world, atol=1e-4)
    assert np.allclose(world, scene["world_points"][t, y, x].numpy(), atol=0.02)  # float16 depth
    assert torch.equal(out["dynamic_mask"], scene["dynamic_mask"]) and out["dynamic_mask_valid"].all()


def test_resized_tracks_follow_the_intrinsics(tmp_path, scene):
    _write(tmp_path, scene)
    for centre in (False, True):
        out = _dataset(tmp_path, out_hw=(14, 28), centre_principal_point=centre)[0]
        pixels, _ = project_points(out["track_points_world"].double(), out["extrinsics"].double(),
                                   out["intrinsics"].double())
        valid = out["track_valid"]
        assert torch.allclose(pixels[valid], out["tracks"].double()[valid], atol=1e-3)


def test_pixel_centre_trajectories_are_refused(tmp_path, scene):
    _write(tmp_path, scene, traj_offset=0.0)  # traj_2d at our pixel centres: not the release's corner origin
    with pytest.raises(ValueError, match=r"0\.7\d* px \(median\).*mean offset x \+0\.5, y \+0\.5.*pixel-centre"):
        _dataset(tmp_path)[0]
    _dataset(tmp_path, verify=False)[0]


def test_depth_in_other_units_is_refused(tmp_path, scene):
    _write(tmp_path, scene, depth_bits=lambda t, b: (b.view(np.float16) * 100).astype(np.float16).view(np.uint16))
    with pytest.raises(ValueError, match=r"depth map disagrees .* median depth / z = 100"):
        _dataset(tmp_path)[0]


def test_half_pixel_shift_shared_by_cameras_and_trajectories_is_not_seen(tmp_path, scene):
    # What verify cannot catch (module docstring): a release whose cameras and traj_2d are both half a pixel from
    # its images (a renderer in another pixel convention). traj_2d comes from the same cameras, so the offset moves
    # with them; the depth check samples smooth depth at rounded pixels.
    s = min(H, W) / 2.0
    _write(tmp_path, scene, traj_offset=1.0, annotate=lambda R, Tp, f, p: (R, Tp, f, p - 0.5 / s))
    out = _dataset(tmp_path, num_tracks=16)[0]
    shift = out["intrinsics"][:, :2, 2] - scene["intrinsics"][:, :2, 2]
    assert torch.allclose(shift, torch.tensor(0.5), atol=1e-4)


def test_untransposed_rotation_is_refused(tmp_path, scene):
    _write(tmp_path, scene, annotate=lambda R, Tp, f, p: (R.T, Tp, f, p))  # R as if column-vector convention
    with pytest.raises(ValueError, match=r"trajectories/000000.pth .*(behind the camera|px \(median\))"):
        _dataset(tmp_path)[0]


def test_float16_nan_inf_depth_and_non_finite_tracks(tmp_path, scene):
    def bits(t, b):
        b = b.copy()
        b[:, :3] = np.array(np.nan, np.float16).view(np.uint16)
        b[:, 3:6] = np.array(np.inf, np.float16).view(np.uint16)
        return b

    data = _write(tmp_path, scene, depth_bits=bits)
    path = data / "seq_a_source_left" / "trajectories" / "000002.pth"
    traj = torch.load(path, weights_only=True)
    n = int(np.flatnonzero(traj["verts_inds_vis"].numpy() & scene["track_visibility"][0].numpy())[0])
    traj["traj_3d_world"][n, 1] = float("nan")
    torch.save(traj, path)
    out = _dataset(tmp_path)[0]
    for key in FLOAT_KEYS:
        assert torch.isfinite(out[key]).all(), key
    assert not out["valid"][:, :, :6].any() and (out["world_points"][:, :, :6] == 0).all()
    got = out["track_points_world"][0].double().numpy()
    i = int(np.argmin(np.abs(got - scene["track_points_world"][0, n].double().numpy()).sum(-1)))
    assert out["track_valid"][0, i] and not out["track_valid"][2, i] and not out["track_visibility"][2, i]
    assert (out["tracks"][2, i] == 0).all() and (out["track_points_world"][2, i] == 0).all()


def test_trajectories_that_need_unpickling_are_refused(tmp_path, scene):
    data = _write(tmp_path, scene, bad_traj=True)
    path = data / "seq_a_source_left" / "trajectories" / "000000.pth"
    with pytest.raises(ValueError, match=r"000000.pth: not loadable with torch.load\(weights_only=True\)"):
        load_trajectory(path)
    with pytest.raises(ValueError, match="weights_only=True"):
        _dataset(tmp_path)[0]
    torch.save({"traj_3d_world": torch.zeros(5, 3), "traj_2d": torch.zeros(4, 3),
                "verts_inds_vis": torch.zeros(5, dtype=torch.bool)}, path)
    with pytest.raises(ValueError, match=r"expected traj_3d_world \[N, 3\], traj_2d \[N, 2 or 3\].*\[5, 3\], \[4, 3\]"):
        load_trajectory(path)


def test_clear_errors(tmp_path, scene):
    with pytest.raises(FileNotFoundError, match="frame_annotations_train.jgz"):
        DynamicReplicaScenes(tmp_path)
    data = _write(tmp_path, scene)
    with pytest.raises(ValueError, match="left view only"):
        DynamicReplicaScenes(tmp_path, camera="right")
    with pytest.raises(ValueError, match="no left frames of sequence 'nope'"):
        DynamicReplicaScenes(tmp_path, sequences=["nope"])
    (data / "seq_a_source_left" / "depths" / "seq_a_left_0001.geometric.png").unlink()
    with pytest.raises(FileNotFoundError, match="seq_a_left_0001.geometric.png"):
        _dataset(tmp_path)[0]
    _write(tmp_path, scene)
    path = data / "frame_annotations_train.jgz"
    with gzip.open(path, "rt") as file:
        entries = json.load(file)
    del entries[2]["viewpoint"]
    with gzip.open(path, "wt") as file:
        json.dump(entries, file)
    with pytest.raises(ValueError, match=r"frame annotation 2 \('seq_a' frame 2\): needs image .*'viewpoint'"):
        DynamicReplicaScenes(tmp_path)
    entries[2]["viewpoint"] = entries[1]["viewpoint"]
    entries[2]["image"]["size"] = [H, W + 2]
    with gzip.open(path, "wt") as file:
        json.dump(entries, file)
    with pytest.raises(ValueError, match=r"image is \[28, 42\], its annotation says size \[28, 44\]"):
        _dataset(tmp_path)[0]
    path.write_bytes(b"not gzip")
    with pytest.raises(ValueError, match="not a gzip-compressed JSON"):
        DynamicReplicaScenes(tmp_path)


def test_constructible_from_yaml(tmp_path, scene):
    _write(tmp_path, scene)
    parser = jsonargparse.ArgumentParser()
    parser.add_argument("--ds", type=Dataset)
    config = f"""ds:
  class_path: vggt_ft.data.dynamic_replica.DynamicReplicaScenes
  init_args: {{root: {tmp_path}, split: train, stride: [1, 3], num_frames: 2, out_hw: [28, 42], num_tracks: 8}}
"""
    dataset = parser.instantiate_classes(parser.parse_string(config)).ds
    assert isinstance(dataset, DynamicReplicaScenes) and dataset.strides == (1, 3)
    out = dataset[0]
    assert out["tracks"].shape == (2, 8, 2)


def test_preset_datasets_build_from_their_arguments(tmp_path, scene):
    """configs/data/dynamic-replica.yaml's train / val datasets, with the root pointed at a fixture (the preset's
    composition with the dynamic recipe is tests/test_recipes.py's)."""
    import yaml

    preset = yaml.safe_load((Path(__file__).parents[1] / "configs/data/dynamic-replica.yaml").read_text())
    parser = jsonargparse.ArgumentParser()
    parser.add_argument("--ds", type=Dataset)
    for split in ("train", "val"):
        spec = preset["data"]["init_args"][split]
        _write(tmp_path, scene, split=spec["init_args"]["split"])
        spec = {**spec, "init_args": {**spec["init_args"], "root": str(tmp_path)}}
        dataset = parser.instantiate_classes(parser.parse_object({"ds": spec})).ds
        assert isinstance(dataset, DynamicReplicaScenes) and dataset.split == spec["init_args"]["split"]
        assert dataset[(0, 2)]["tracks"].shape == (2, 256, 2)
