"""PointOdyssey sequences (vggt_ft.data.point_odyssey) from small files in the release layout, written at test time
from a synthetic moving scene with the format's own conventions (Blender intrinsics with cx = W / 2, trajs_2d their
K @ RT @ X projections, depth uint16 as metres * 65535 / 1000)."""

from __future__ import annotations

from pathlib import Path

import cv2
import jsonargparse
import numpy as np
import pytest
import torch
from torch.utils.data import Dataset

from vggt_ft.cameras import project_points
from vggt_ft.data.point_odyssey import DEPTH_SCALE, NpzArrays, PointOdysseyScenes
from vggt_ft.data.sequences import sample_window
from vggt_ft.data.synthetic import SceneConfig, render_scene

H, W, T, N = 28, 42, 4, 200
FLOAT_KEYS = ("images", "depth", "world_points", "cam_points", "extrinsics", "intrinsics", "track_points_world",
              "tracks")


@pytest.fixture(scope="module")
def scene():
    return render_scene(SceneConfig(num_frames=T, height=H, width=W, num_tracks=N, motion="rigid", seed=3))


def _format_arrays(scene) -> dict[str, np.ndarray]:
    """The scene's annotations as PointOdyssey stores them: corner-origin K and trajs_2d, 4x4 world-to-camera."""
    K = scene["intrinsics"].double().numpy().copy()
    K[:, :2, 2] += 0.5  # our pixel-centre principal point -> Blender's W / 2 convention
    E = np.tile(np.eye(4), (T, 1, 1))
    E[:, :3] = scene["extrinsics"].double().numpy()
    return {
        "trajs_2d": scene["tracks"].double().numpy() + 0.5,
        "trajs_3d": scene["track_points_world"].double().numpy(),
        "visibs": scene["track_visibility"].numpy(),
        "valids": np.ones((T, N), dtype=bool),
        "intrinsics": K,
        "extrinsics": E,
    }


def _write(root: Path, scene, name="seq_a", split="train", arrays=None, old=False, masks=True,
           depth_raw=None) -> Path:
    folder = root / split / name
    for sub in ("rgbs", "depths", "masks"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    for t in range(T):
        rgb = (scene["images"][t].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        cv2.imwrite(str(folder / "rgbs" / f"rgb_{t:05d}.jpg"), rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 100])
        depth = scene["depth"][t].double().numpy()
        raw = np.where(scene["valid"][t].numpy(), np.round(depth / DEPTH_SCALE), 0).astype(np.uint16)
        if depth_raw is not None:
            raw = depth_raw(t, raw)
        cv2.imwrite(str(folder / "depths" / f"depth_{t:05d}.png"), raw)
        if masks:  # label 1: the room, 2: the (moving) objects
            label = 1 + scene["dynamic_mask"][t].numpy().astype(np.uint8)
            cv2.imwrite(str(folder / "masks" / f"mask_{t:05d}.png"), label)
    arrays = _format_arrays(scene) if arrays is None else arrays
    if old:
        arrays = dict(arrays)
        vis, valid = arrays.pop("visibs"), arrays.pop("valids")
        arrays["visibilities"] = np.where(valid, vis.astype(np.float16), 2).astype(np.float16)
        np.savez(folder / "annotations.npz", **arrays)
    else:
        np.savez(folder / "anno.npz", **arrays)
    np.savez(folder / "info.npz", trajs_3d=np.array(arrays["trajs_3d"].shape))
    return folder


def _dataset(root, **kwargs):
    kwargs = {"num_frames": T, "out_hw": (H, W), "centre_principal_point": False, "num_tracks": None, **kwargs}
    return PointOdysseyScenes(root, **kwargs)


def _match(out, world0: np.ndarray) -> np.ndarray:
    """Index of each output track among the written tracks (by its frame-0 world point)."""
    got = out["track_points_world"][0].double().numpy()
    return np.array([int(np.argmin(np.abs(world0 - p).sum(-1))) for p in got])


def test_keys_shapes_dtypes_and_epoch_seeding(tmp_path, scene):
    _write(tmp_path, scene)
    dataset = _dataset(tmp_path, num_tracks=32, out_hw=None, long_side=56, centre_principal_point=True)
    assert len(dataset) == 1 and PointOdysseyScenes.takes_frame_count
    out = dataset[(0, 3)]
    S, (h, w) = 3, (28, 56)  # reference_target_hw(28, 42, long_side=56)
    shapes = {"images": (S, 3, h, w), "depth": (S, h, w), "valid": (S, h, w), "world_points": (S, h, w, 3),
              "cam_points": (S, h, w, 3), "extrinsics": (S, 3, 4), "intrinsics": (S, 3, 3),
              "dynamic_mask": (S, h, w), "dynamic_mask_valid": (S,), "track_points_world": (S, 32, 3),
              "tracks": (S, 32, 2), "track_visibility": (S, 32), "track_valid": (S, 32), "frame_indices": (S,)}
    for key, shape in shapes.items():
        assert tuple(out[key].shape) == shape, key
    for key in FLOAT_KEYS:
        assert out[key].dtype == torch.float32 and torch.isfinite(out[key]).all(), key
    for key in ("valid", "dynamic_mask", "dynamic_mask_valid", "track_visibility", "track_valid"):
        assert out[key].dtype == torch.bool, key
    assert out["name"] == "seq_a" and out["frame_indices"].dtype == torch.int64
    assert (out["frame_indices"].diff() == 1).all()  # a contiguous window in time order
    assert torch.equal(dataset[(0, 3)]["frame_indices"], out["frame_indices"])  # seeded
    starts = set()
    for epoch in range(6):
        dataset.set_epoch(epoch)
        starts.add(int(dataset[(0, 2)]["frame_indices"][0]))
    assert len(starts) > 1
    assert _dataset(tmp_path, num_tracks=0)[0].keys().isdisjoint({"tracks", "track_valid", "track_points_world"})


def test_tracks_reproject_and_intrinsics_shift_to_pixel_centres(tmp_path, scene):
    folder = _write(tmp_path, scene)
    stored = _format_arrays(scene)
    out = _dataset(tmp_path)[0]
    # Blender's principal point W / 2 is measured from the image's left edge: ours (from the first pixel's centre)
    # is 0.5 less, and so are the tracks (trajs_2d = K @ RT @ X with that same K).
    shift = np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])
    assert np.allclose(out["intrinsics"].double().numpy(), stored["intrinsics"] - shift, atol=1e-5)
    idx = _match(out, stored["trajs_3d"][0])
    valid = out["track_valid"]
    assert valid.all()
    assert np.allclose(out["tracks"].numpy(), stored["trajs_2d"][:, idx] - 0.5, atol=1e-4)
    # A known world point (each track) projects with our cameras to the pixel the format says, minus 0.5.
    pixels, z = project_points(out["track_points_world"].double(), out["extrinsics"].double(),
                               out["intrinsics"].double())
    assert (z > 0).all()
    assert torch.allclose(pixels, out["tracks"].double(), atol=1e-3)
    assert torch.equal(out["track_visibility"], torch.from_numpy(stored["visibs"][:, idx]))
    assert (folder / "info.npz").is_file()


def test_depth_pixel_unprojects_to_the_world_point_the_format_implies(tmp_path, scene):
    folder = _write(tmp_path, scene)
    stored = _format_arrays(scene)
    out = _dataset(tmp_path)[0]
    raw = cv2.imread(str(folder / "depths" / "depth_00002.png"), cv2.IMREAD_UNCHANGED)
    t, (y, x) = 2, np.argwhere(raw > 0)[17]
    z = raw[y, x] / 65535.0 * 1000.0  # utils/reprojection.py
    # Pixel (x, y) covers [x, x + 1) in Blender's corner-origin pixels: its centre is x + 0.5.
    cam = z * np.linalg.inv(stored["intrinsics"][t]) @ [x + 0.5, y + 0.5, 1.0]
    world = np.linalg.inv(stored["extrinsics"][t]) @ [*cam, 1.0]
    assert out["valid"][t, y, x]
    assert np.allclose(out["world_points"][t, y, x].numpy(), world[:3], atol=1e-4)
    assert np.isclose(out["depth"][t, y, x].item(), z, rtol=1e-6)
    # And the same pixel of the synthetic scene (depth quantised to 1000 / 65535 m steps).
    assert np.allclose(out["world_points"][t, y, x].numpy(), scene["world_points"][t, y, x].numpy(), atol=0.05)


def test_resized_tracks_follow_the_intrinsics(tmp_path, scene):
    _write(tmp_path, scene)
    for centre in (False, True):
        out = _dataset(tmp_path, out_hw=(14, 28), centre_principal_point=centre)[0]
        pixels, _ = project_points(out["track_points_world"].double(), out["extrinsics"].double(),
                                   out["intrinsics"].double())
        valid = out["track_valid"]
        assert torch.allclose(pixels[valid], out["tracks"].double()[valid], atol=1e-3)
        x, y = out["tracks"].unbind(-1)
        inside = (x >= -0.5) & (x < 27.5) & (y >= -0.5) & (y < 13.5)
        assert not (out["track_visibility"] & ~inside).any()  # visible only inside the output image


def test_float16_nan_inf_become_invalid(tmp_path, scene):
    arrays = {k: v.astype(np.float16) if v.dtype.kind == "f" else v for k, v in _format_arrays(scene).items()}
    a, b, c = np.flatnonzero(arrays["visibs"][0] & arrays["visibs"][1])[:3]  # kept: visible in frame 0
    arrays["trajs_2d"][1, a, 0] = np.nan
    arrays["trajs_3d"][1, b, 2] = np.inf
    arrays["valids"] = arrays["valids"].astype(np.float16)
    arrays["valids"][1, c] = 0
    arrays["visibs"] = arrays["visibs"].astype(np.float16)
    arrays["visibs"][2, c] = np.nan  # not a visibility
    clipped = lambda t, raw: np.where(np.arange(W) < 5, 65535, raw).astype(np.uint16)  # noqa: E731 - sky
    _write(tmp_path, scene, arrays=arrays, depth_raw=clipped)
    out = _dataset(tmp_path)[0]
    for key in FLOAT_KEYS:
        assert torch.isfinite(out[key]).all(), key
    idx = _match(out, arrays["trajs_3d"][0].astype(np.float64))
    where = {int(n): i for i, n in enumerate(idx)}
    for n in (a, b, c):
        assert not out["track_valid"][1, where[n]] and not out["track_visibility"][1, where[n]]
        assert out["track_valid"][0, where[n]]
        assert (out["tracks"][1, where[n]] == 0).all() and (out["track_points_world"][1, where[n]] == 0).all()
    assert not out["track_visibility"][2, where[c]]
    assert not out["valid"][:, :, :5].any() and (out["depth"][:, :, :5] == 0).all()
    assert (out["world_points"][:, :, :5] == 0).all()


def test_old_annotations_npz_visibilities(tmp_path, scene):
    arrays = _format_arrays(scene)
    arrays["valids"][2, :10] = False  # becomes visibility 2 (invalid)
    _write(tmp_path, scene, arrays=arrays, old=True)
    out = _dataset(tmp_path)[0]
    idx = _match(out, arrays["trajs_3d"][0])
    assert torch.equal(out["track_valid"], torch.from_numpy(arrays["valids"][:, idx]))
    assert torch.equal(out["track_visibility"], torch.from_numpy(arrays["visibs"][:, idx] & arrays["valids"][:, idx]))


def test_dynamic_mask_from_instances_and_tracks(tmp_path, scene):
    _write(tmp_path, scene)
    out = _dataset(tmp_path, motion_threshold=0.01)[0]
    assert out["dynamic_mask_valid"].all()
    assert torch.equal(out["dynamic_mask"], scene["dynamic_mask"])
    unknown = _dataset(tmp_path, dynamic_mask="unknown")[0]
    assert not unknown["dynamic_mask_valid"].any() and not unknown["dynamic_mask"].any()
    # Without masks/ files the frames' masks are unknown.
    _write(tmp_path, scene, name="seq_b", masks=False)
    assert not _dataset(tmp_path, sequences=["seq_b"])[0]["dynamic_mask_valid"].any()


def test_camera_to_world_extrinsics_are_refused(tmp_path, scene):
    arrays = _format_arrays(scene)
    arrays["extrinsics"] = np.linalg.inv(arrays["extrinsics"])  # camera-to-world, a wrong convention
    _write(tmp_path, scene, arrays=arrays)
    with pytest.raises(ValueError, match=r"anno.npz frame 0: .*(behind the camera|px \(median\))"):
        _dataset(tmp_path)[0]
    _dataset(tmp_path, verify=False)[0]  # unchecked on request


def test_wrong_depth_scale_is_refused(tmp_path, scene):
    _write(tmp_path, scene, depth_raw=lambda t, raw: (raw // 2).astype(np.uint16))  # half the metres
    with pytest.raises(ValueError, match=r"depth map disagrees .* median depth / z = 0\.(49|50)"):
        _dataset(tmp_path)[0]


def test_clear_errors(tmp_path, scene):
    with pytest.raises(FileNotFoundError, match="split folder"):
        PointOdysseyScenes(tmp_path)
    folder = _write(tmp_path, scene)
    (folder / "anno.npz").unlink()
    with pytest.raises(FileNotFoundError, match=r"seq_a: no annotation file: expected anno.npz"):
        PointOdysseyScenes(tmp_path)
    arrays = _format_arrays(scene)
    arrays["visibs"] = arrays["visibs"][:, :-1]
    _write(tmp_path, scene, arrays=arrays)
    with pytest.raises(ValueError, match=r"anno.npz: visibs has shape \[4, 199\], expected \[4, 200\]"):
        PointOdysseyScenes(tmp_path)
    arrays = _format_arrays(scene)
    del arrays["intrinsics"]
    _write(tmp_path, scene, arrays=arrays)
    with pytest.raises(ValueError, match="missing array 'intrinsics'"):
        PointOdysseyScenes(tmp_path)
    arrays = _format_arrays(scene)
    arrays["intrinsics"][:, 0, 2] += 3  # not Blender's W / 2
    _write(tmp_path, scene, arrays=arrays)
    with pytest.raises(ValueError, match=r"intrinsics\[0\] principal point .* is not the centre"):
        _dataset(tmp_path)[0]
    _write(tmp_path, scene)
    (folder / "depths" / "depth_00001.png").unlink()
    with pytest.raises(FileNotFoundError, match="depth_00001.png"):
        _dataset(tmp_path)[0]
    _write(tmp_path, scene)
    (folder / "rgbs" / "rgb_00003.jpg").unlink()
    with pytest.raises(ValueError, match="rgbs/ has 3 rgb_\\*.jpg frames, anno.npz has 4"):
        PointOdysseyScenes(tmp_path)
    with pytest.raises(FileNotFoundError, match="nope"):
        PointOdysseyScenes(tmp_path, sequences=["nope"])


def test_sequences_without_3d_tracks_are_skipped(tmp_path, scene):
    arrays = _format_arrays(scene)
    arrays["trajs_3d"] = np.array(np.nan)  # a placeholder
    _write(tmp_path, scene, name="empty", arrays=arrays)
    _write(tmp_path, scene, name="full")
    dataset = PointOdysseyScenes(tmp_path)
    assert [s.name for s in dataset.sequences] == ["full"] and "empty" in dataset.skipped


def test_npz_rows_never_unpickle(tmp_path):
    path = tmp_path / "a.npz"
    np.savez(path, x=np.arange(24, dtype=np.float16).reshape(4, 3, 2), o=np.array([{"a": 1}], dtype=object))
    with pytest.raises(ValueError, match="o has dtype object"):
        NpzArrays(path)
    np.savez_compressed(path, x=np.arange(24, dtype=np.float16).reshape(4, 3, 2))
    arrays = NpzArrays(path)
    assert arrays.shape("x") == (4, 3, 2)
    assert np.array_equal(arrays.rows("x", [3, 1, 3]), np.arange(24).reshape(4, 3, 2)[[3, 1, 3]])
    (tmp_path / "b.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match=r"b.npz: not an .npz"):
        NpzArrays(tmp_path / "b.npz")


def test_sample_window():
    rng = np.random.default_rng(0)
    frames = sample_window(100, 5, 7, rng)
    assert np.all(np.diff(frames) == 7) and frames[-1] < 100
    assert np.all(np.diff(sample_window(10, 5, 7, rng)) == 2)  # the largest stride that fits
    assert sample_window(3, 5, 1, rng) == [0, 0, 1, 1, 2]


def test_constructible_from_yaml_with_strides(tmp_path, scene):
    _write(tmp_path, scene)
    parser = jsonargparse.ArgumentParser()
    parser.add_argument("--ds", type=Dataset)
    config = f"""ds:
  class_path: vggt_ft.data.point_odyssey.PointOdysseyScenes
  init_args: {{root: {tmp_path}, split: train, stride: [1, 2], num_frames: 2, out_hw: [28, 42], num_tracks: 8}}
"""
    dataset = parser.instantiate_classes(parser.parse_string(config)).ds
    assert isinstance(dataset, PointOdysseyScenes) and dataset.strides == (1, 2)
    steps = set()
    for epoch in range(8):
        dataset.set_epoch(epoch)
        steps.add(int(dataset[0]["frame_indices"].diff()[0]))
    assert steps == {1, 2}


def test_preset_datasets_build_from_their_arguments(tmp_path, scene):
    """configs/data/pointodyssey.yaml's train / val datasets, with the root pointed at a fixture (the preset's
    composition with the dynamic recipe is tests/test_recipes.py's)."""
    import yaml

    preset = yaml.safe_load((Path(__file__).parents[1] / "configs/data/pointodyssey.yaml").read_text())
    parser = jsonargparse.ArgumentParser()
    parser.add_argument("--ds", type=Dataset)
    for split in ("train", "val"):
        spec = preset["data"]["init_args"][split]
        _write(tmp_path, scene, split=spec["init_args"]["split"])
        spec = {**spec, "init_args": {**spec["init_args"], "root": str(tmp_path)}}
        dataset = parser.instantiate_classes(parser.parse_object({"ds": spec})).ds
        assert isinstance(dataset, PointOdysseyScenes) and dataset.split == spec["init_args"]["split"]
        assert dataset[(0, 2)]["images"].shape[-2:] == (336, 518)  # 28 x 42 frames at the preset's long side
