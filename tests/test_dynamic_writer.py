"""``DynamicPredictionWriter`` on fake predictions (no model): npz keys, shapes and dtypes, one PLY per frame
(plyfile) with the right points, colours, ``dynamic`` flags and scene-wide confidence filter, an MP4 that OpenCV
reads back with the right frame count and (even) size, the video frames' panels, atomic writes and the run
folder."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch
from plyfile import PlyData

from vggt_ft.loggers import colorize
from vggt_ft.tasks.dynamic.writer import NPZ_KEYS, DynamicPredictionWriter, dynamic_overlay, video_frames


def _temporaries(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if ".vggt-ft-tmp." in p.name]


def _scene(S=3, h=12, w=16, seed=0) -> dict:
    """predict_step's arrays for one scene (no batch dim)."""
    g = torch.Generator().manual_seed(seed)
    extrinsics = torch.eye(3, 4).repeat(S, 1, 1)
    extrinsics[:, 0, 3] = torch.arange(S) * 0.1
    K = torch.tensor([[10.0, 0, w / 2], [0, 10.0, h / 2], [0, 0, 1]]).repeat(S, 1, 1)
    depth = 1 + torch.rand(S, h, w, generator=g)
    return {"images": torch.rand(S, 3, h, w, generator=g), "extrinsics": extrinsics, "intrinsics": K,
            "depth": depth, "depth_conf": 1 + torch.rand(S, h, w, generator=g),
            "world_points": torch.randn(S, h, w, 3, generator=g),
            "world_points_conf": 1 + 4 * torch.rand(S, h, w, generator=g),
            "dynamic_prob": torch.rand(S, h, w, generator=g)}


def _prediction(*scenes: dict, names=None) -> dict:
    out = {k: torch.stack([s[k] for s in scenes]) for k in scenes[0]}
    out["names"] = list(names or [f"scene{i}" for i in range(len(scenes))])
    return out


def _write(writer: DynamicPredictionWriter, prediction: dict, root: Path) -> None:
    trainer = SimpleNamespace(default_root_dir=str(root))
    writer.write_on_batch_end(trainer, None, prediction, None, None, 0)


def _read_video(path: Path) -> tuple[np.ndarray, float]:
    cap = cv2.VideoCapture(str(path))
    assert cap.isOpened()
    fps = cap.get(cv2.CAP_PROP_FPS)
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame[..., ::-1])
    cap.release()
    return np.stack(frames), fps


def test_npz_arrays_and_files_in_the_run_folder(tmp_path):
    one, two = _scene(seed=0), _scene(seed=1)
    two["dynamic_prob"][0, 0, :3] = torch.tensor([0.5, float("nan"), 0.51])
    prediction = _prediction(one, two, names=["kitchen", "../a b/c"])
    writer = DynamicPredictionWriter()  # output_dir None: <run folder>/predictions
    run = tmp_path / "run"
    _write(writer, prediction, run)
    out = run / "predictions"
    expected = {"kitchen.npz", "kitchen.mp4", "%2E%2E%2Fa%20b%2Fc.npz", "%2E%2E%2Fa%20b%2Fc.mp4"} | {
        f"{scene}/points_{t:04d}.ply" for scene in ("kitchen", "%2E%2E%2Fa%20b%2Fc") for t in range(3)}
    assert {p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()} == expected
    assert [p.relative_to(out).as_posix() for p in writer.written][:5] == [
        "kitchen.npz", "kitchen/points_0000.ply", "kitchen/points_0001.ply", "kitchen/points_0002.ply",
        "kitchen.mp4"]
    assert not _temporaries(tmp_path)
    assert prediction["names"] == ["kitchen", "../a b/c"]  # the writer does not consume the prediction

    S, h, w = 3, 12, 16
    shapes = {"extrinsics": (S, 3, 4), "intrinsics": (S, 3, 3), "depth": (S, h, w), "depth_conf": (S, h, w),
              "world_points": (S, h, w, 3), "world_points_conf": (S, h, w), "dynamic_prob": (S, h, w),
              "dynamic_mask": (S, h, w), "colors": (S, h, w, 3)}
    dtypes = {"dynamic_mask": np.bool_, "colors": np.uint8}
    for name, scene in (("kitchen", one), ("%2E%2E%2Fa%20b%2Fc", two)):
        data = np.load(out / f"{name}.npz")
        assert set(data.files) == set(NPZ_KEYS) | {"dynamic_mask", "colors"} == set(shapes)
        for key, shape in shapes.items():
            assert data[key].shape == shape, key
            assert data[key].dtype == dtypes.get(key, np.float32), key
            if key not in dtypes:
                np.testing.assert_array_equal(data[key], scene[key].numpy())
        colours = (scene["images"].permute(0, 2, 3, 1).numpy() * 255 + 0.5).astype(np.uint8)
        np.testing.assert_array_equal(data["colors"], colours)
        prob = scene["dynamic_prob"].numpy()
        np.testing.assert_array_equal(data["dynamic_mask"], np.nan_to_num(prob) > 0.5)
    mask = np.load(out / "%2E%2E%2Fa%20b%2Fc.npz")["dynamic_mask"]
    assert mask[0, 0, :3].tolist() == [False, False, True]  # strictly above; NaN is not dynamic


def test_per_frame_ply_points_colours_dynamic_flags_and_scene_wide_confidence_filter(tmp_path):
    scene = _scene(S=3)
    conf = scene["world_points_conf"]
    conf[0] *= 0.5  # frame 0 is less sure: a scene-wide threshold keeps fewer of its points
    scene["world_points"][1, 0, 0, 2] = float("nan")  # a non-finite point is dropped whatever its confidence
    conf[1, 0, 0] = 100.0
    conf[2, 0, 1] = float("inf")
    writer = DynamicPredictionWriter(output_dir=str(tmp_path), video=False, conf_percentile=30.0,
                                     mask_threshold=0.4)
    _write(writer, _prediction(scene), tmp_path)

    points_all, c = scene["world_points"].numpy(), conf.numpy()
    finite = np.isfinite(points_all).all(-1) & np.isfinite(c)
    keep = finite & (c > np.percentile(c[finite], 30.0))
    assert keep[0].sum() < keep[1].sum() and keep[0].sum() < keep[2].sum()
    assert keep.sum() == pytest.approx(0.7 * finite.sum(), abs=1)
    colours = (scene["images"].permute(0, 2, 3, 1).numpy() * 255 + 0.5).astype(np.uint8)
    dynamic = scene["dynamic_prob"].numpy() > 0.4
    for t in range(3):
        ply = PlyData.read(str(tmp_path / "scene0" / f"points_{t:04d}.ply"))
        assert ply.header.splitlines()[1] == "format binary_little_endian 1.0"
        vertex = ply["vertex"].data
        assert vertex.dtype.names == ("x", "y", "z", "red", "green", "blue", "dynamic")
        assert vertex["x"].dtype == np.float32 and vertex["red"].dtype == vertex["dynamic"].dtype == np.uint8
        assert len(vertex) == keep[t].sum()
        np.testing.assert_array_equal(np.stack([vertex["x"], vertex["y"], vertex["z"]], -1), points_all[t][keep[t]])
        np.testing.assert_array_equal(np.stack([vertex["red"], vertex["green"], vertex["blue"]], -1),
                                      colours[t][keep[t]])
        np.testing.assert_array_equal(vertex["dynamic"], dynamic[t][keep[t]])
        assert 0 < vertex["dynamic"].sum() < len(vertex)

    # conf_percentile 0 keeps every finite point.
    writer = DynamicPredictionWriter(output_dir=str(tmp_path / "all"), video=False, conf_percentile=0.0)
    _write(writer, _prediction(scene), tmp_path)
    counts = [len(PlyData.read(str(tmp_path / "all" / "scene0" / f"points_{t:04d}.ply"))["vertex"].data)
              for t in range(3)]
    assert counts == finite.reshape(3, -1).sum(1).tolist() == [192, 191, 191]


def test_ply_point_cap_draws_a_subset_per_frame(tmp_path):
    scene = _scene(S=2)
    full = DynamicPredictionWriter(output_dir=str(tmp_path / "full"), video=False, max_ply_points=None)
    capped = DynamicPredictionWriter(output_dir=str(tmp_path / "capped"), video=False, max_ply_points=40)
    _write(full, _prediction(scene), tmp_path)
    _write(capped, _prediction(scene), tmp_path)
    for t in range(2):
        every = PlyData.read(str(tmp_path / "full" / "scene0" / f"points_{t:04d}.ply"))["vertex"].data
        some = PlyData.read(str(tmp_path / "capped" / "scene0" / f"points_{t:04d}.ply"))["vertex"].data
        assert len(every) > 40 and len(some) == 40
        assert set(some.tolist()) <= set(every.tolist())


def test_video_frames_panels_and_depth_range_over_the_whole_video():
    S, h, w = 4, 5, 7  # odd sizes: padded to 6 x 22
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (S, h, w, 3), dtype=np.uint8)
    depth = (1.0 + np.arange(S))[:, None, None] * np.ones((S, h, w)) + rng.random((S, h, w)) * 0.1
    depth[1, 2, 3] = np.nan
    depth[2, 0, 0] = -1.0
    prob = rng.random((S, h, w))
    frames = video_frames(images, depth, prob)
    assert frames.shape == (S, 6, 22, 3) and frames.dtype == np.uint8
    assert (frames[:, h:] == 0).all() and (frames[:, :, 3 * w:] == 0).all()
    np.testing.assert_array_equal(frames[:, :h, :w], images)
    valid = np.isfinite(depth) & (depth > 0)
    lo, hi = np.percentile(depth[valid], [2, 98])
    for t in range(S):
        reference = colorize(np.where(valid[t], depth[t], lo), valid[t], lo, hi)
        np.testing.assert_array_equal(frames[t, :h, w:2 * w], reference)
    assert (frames[1, 2, w + 3] == 0).all() and (frames[2, 0, w] == 0).all()  # invalid: black
    # One range for the video: the near frame 0 and the far frame 3 come out in different colours.
    assert np.abs(frames[0, :h, w:2 * w].astype(int) - frames[3, :h, w:2 * w]).mean() > 50
    np.testing.assert_array_equal(frames[:, :h, 2 * w:3 * w], dynamic_overlay(images, prob))

    # The overlay: grey where static, red (0.75 of the way) where dynamic, NaN as static.
    white = np.full((1, 1, 3, 3), 255, np.uint8)
    overlay = dynamic_overlay(white, np.array([[[0.0, 1.0, np.nan]]]))
    assert overlay[0, 0].tolist() == [[255, 255, 255], [255, 64, 64], [255, 255, 255]]


def test_mp4_reads_back_with_the_right_frames_and_size(tmp_path):
    S, h, w = 5, 33, 45  # odd: mp4v would drop a row and a column; the writer pads to 34 x 136
    scene = _scene(S=S, h=h, w=w)
    scene["images"][:] = 0.5
    scene["depth"] = (1.0 + torch.arange(S, dtype=torch.float32))[:, None, None].expand(S, h, w).clone()
    scene["dynamic_prob"][:] = 0.0
    scene["dynamic_prob"][:, :, : w // 2] = 1.0
    writer = DynamicPredictionWriter(output_dir=str(tmp_path), ply=False, fps=12.0)
    _write(writer, _prediction(scene, names=["walk"]), tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["walk.mp4", "walk.npz"]
    frames, fps = _read_video(tmp_path / "walk.mp4")
    assert frames.shape == (S, 34, 136, 3)
    assert fps == pytest.approx(12.0)
    # Lossy, so coarse checks away from panel edges: the grey input, depth colours that change over the video,
    # and a red left / grey right dynamic panel.
    inner = (slice(4, h - 4), slice(4, w // 2 - 4))
    assert np.abs(frames[:, 4:h - 4, 4:w - 4].astype(float) - 128).mean() < 10
    images = np.full((S, h, w, 3), 128, np.uint8)
    expected = video_frames(images, scene["depth"].numpy(), scene["dynamic_prob"].numpy()).astype(float)
    assert np.abs(frames - expected).mean() < 8  # measured: 4.0 (mp4v at its default quality)
    depth_panel = frames[:, :, w:2 * w].astype(float)
    # Turbo's dark blue for the near frame 0, its dark red for the far last one (one range over the video).
    assert depth_panel[0][inner][..., 2].mean() > depth_panel[0][inner][..., 0].mean() + 5
    assert depth_panel[-1][inner][..., 0].mean() > depth_panel[-1][inner][..., 2].mean() + 100
    dyn = frames[:, :, 2 * w:3 * w].astype(float)
    left, right = dyn[:, inner[0], inner[1]].mean((0, 1, 2)), dyn[:, inner[0], w // 2 + 4:w - 4].mean((0, 1, 2))
    assert left[0] > left[1] + 100 and left[0] > left[2] + 100
    assert np.ptp(right) < 15
    assert not _temporaries(tmp_path)


def test_outputs_switch_off_and_arguments_are_checked(tmp_path, monkeypatch):
    scene = _scene(S=2)
    scene["depth"] = scene["depth"][..., None]  # an unsqueezed head channel is accepted
    writer = DynamicPredictionWriter(output_dir=str(tmp_path), ply=False, video=False)
    _write(writer, _prediction(scene), tmp_path)
    assert [p.name for p in tmp_path.iterdir()] == ["scene0.npz"]
    assert np.load(tmp_path / "scene0.npz")["depth"].shape == (2, 12, 16)
    for kwargs, match in (({"fps": 0}, "fps"), ({"conf_percentile": 100}, "conf_percentile"),
                          ({"max_ply_points": 0}, "max_ply_points"), ({"mask_threshold": 1.5}, "mask_threshold")):
        with pytest.raises(ValueError, match=match):
            DynamicPredictionWriter(**kwargs)

    # A build whose VideoWriter cannot open mp4v: a clear error naming the codec, and no half-written file.
    class Closed:
        def __init__(self, *args):
            Path(args[0]).write_bytes(b"")

        def isOpened(self):
            return False

        def release(self):
            pass

    monkeypatch.setattr(cv2, "VideoWriter", Closed)
    writer = DynamicPredictionWriter(output_dir=str(tmp_path / "novideo"), ply=False)
    with pytest.raises(RuntimeError, match="mp4v"):
        _write(writer, _prediction(_scene(S=2)), tmp_path)
    assert [p.name for p in (tmp_path / "novideo").iterdir()] == ["scene0.npz"]
    assert not _temporaries(tmp_path)
