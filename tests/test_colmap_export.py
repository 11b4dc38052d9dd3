"""`vggt-ft colmap`: predictions -> a COLMAP workspace, cameras in the photos' pixels, optional bundle adjustment.

Specifications: the loader's pixel map takes a photo's pixels to the model's input exactly (a blob's centroid,
landscape and portrait photos of odd sizes, both modes); the writer's files read back, bit for bit, with our
reader and with pycolmap; predictions made from a synthetic scene's truth export to that truth; from noisy
predictions bundle adjustment brings the cameras back; the whole path "photos -> infer -> COLMAP -> ColmapScenes"
runs from the command line; bad inputs give one line naming them.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess

import cv2
import numpy as np
import pytest
import torch

from conftest import need_shared
from test_hostile_inputs import assert_one_line_error, cli, exit_code
from vggt_ft.backbone import PixelMap, load_and_preprocess_images
from vggt_ft.colmap import export_colmap, read_predictions, write_model
from vggt_ft.colmap.checks import (add_head_tracks, fisheye_predictions_from_truth, focal_error, head_tracks_from_truth,
                                   predictions_from_truth, relative_rotation_error_deg, relative_translation_error_deg)
from vggt_ft.colmap.writer import Points3D
from vggt_ft.data.colmap import (ColmapCamera, ColmapImage, ColmapScenes, camera_intrinsics, image_extrinsics,
                                 read_model)
from vggt_ft.data.synthetic import SceneConfig, render_scene

# --------------------------------------------------------------------------------------------------------------
# The loader's pixel map


@pytest.mark.parametrize("mode", ["crop", "pad"])
@pytest.mark.parametrize("hw", [(667, 1001), (1001, 667), (333, 517)], ids=["landscape", "portrait", "upscaled"])
def test_pixel_map_takes_photo_pixels_to_the_input(tmp_path, mode, hw):
    """A Gaussian blob drawn at a known sub-pixel position: its centroid in the model's input, taken back through
    the map, is where it was drawn, within 0.05 px of the photo (the issue's bound for principal points)."""
    H, W = hw
    x0, y0 = 0.37 * W + 0.3, 0.61 * H + 0.17
    yy, xx = np.mgrid[0:H, 0:W]
    blob = np.exp(-((xx - x0) ** 2 + (yy - y0) ** 2) / (2 * 25.0 ** 2))
    path = tmp_path / "blob.png"
    cv2.imwrite(str(path), (np.repeat(blob[..., None], 3, -1) * 65535).astype(np.uint16))
    images, files, maps = load_and_preprocess_images(path, mode=mode, target_size=518, return_maps=True)
    assert files == [path] and maps[0].original_hw == (H, W)
    m = maps[0]
    value = images[0, 0].numpy()
    Y, X = np.mgrid[0:value.shape[0], 0:value.shape[1]]
    # pad mode's white border is not the blob
    on_photo = ((X - m.offset_x) / m.scale_x > -0.5) & ((X - m.offset_x) / m.scale_x < W - 0.5)
    on_photo &= ((Y - m.offset_y) / m.scale_y > -0.5) & ((Y - m.offset_y) / m.scale_y < H - 0.5)
    weight = np.where(on_photo, value, 0.0)
    cx, cy = (weight * X).sum() / weight.sum(), (weight * Y).sum() / weight.sum()
    back = np.linalg.solve(m.matrix, [cx, cy, 1.0])
    assert abs(back[0] - x0) < 0.05 and abs(back[1] - y0) < 0.05, (back, x0, y0)
    assert PixelMap.from_array(m.as_array()) == m


# --------------------------------------------------------------------------------------------------------------
# The writer


def _small_model():
    cameras = [ColmapCamera(1, "PINHOLE", 640, 480, np.array([500.1, 501.3, 320.25, 240.75])),
               ColmapCamera(2, "OPENCV", 300, 200, np.array([250.0, 251.0, 150.5, 100.5, 0.01, -0.002, 1e-4, 2e-4]))]
    rng = np.random.default_rng(0)
    q = rng.normal(size=4)
    images = [ColmapImage(1, q / np.linalg.norm(q), rng.normal(size=3), 1, "a.jpg", rng.random((3, 2)) * 100,
                          np.array([1, -1, 2])),
              ColmapImage(7, np.array([1.0, 0, 0, 0]), np.zeros(3), 2, "sub/b.png", rng.random((1, 2)) * 100,
                          np.array([1]))]
    points = Points3D(np.array([1, 2]), rng.normal(size=(2, 3)), np.array([[255, 0, 3], [1, 2, 3]], np.uint8),
                      np.array([0.5, 0.25]), [np.array([[1, 0], [7, 0]]), np.array([[1, 2]])])
    return cameras, images, points


@pytest.mark.parametrize("text", [False, True], ids=["bin", "txt"])
def test_writer_round_trips_through_our_reader_and_pycolmap(tmp_path, text):
    cameras, images, points = _small_model()
    write_model(tmp_path, cameras, images, points, text=text)
    model = read_model(tmp_path)
    for c in cameras:
        got = model.cameras[c.id]
        assert (got.model, got.width, got.height) == (c.model, c.width, c.height)
        assert np.array_equal(got.params, c.params)
    for im in images:
        got = model.images[im.id]
        assert got.name == im.name and got.camera_id == im.camera_id
        assert np.array_equal(got.qvec, im.qvec) and np.array_equal(got.tvec, im.tvec)
        assert np.array_equal(got.xys, im.xys) and np.array_equal(got.point3d_ids, im.point3d_ids)
    ids, xyz = model.points3d
    assert np.array_equal(ids, points.ids) and np.array_equal(xyz, points.xyz)
    pycolmap = pytest.importorskip("pycolmap")
    rec = pycolmap.Reconstruction(str(tmp_path))
    assert rec.num_cameras() == 2 and rec.num_images() == 2 and rec.num_points3D() == 2
    assert rec.cameras[2].model.name == "OPENCV" and np.array_equal(rec.cameras[2].params, cameras[1].params)
    assert rec.images[7].name == "sub/b.png"
    assert [(e.image_id, e.point2D_idx) for e in rec.points3D[1].track.elements] == [(1, 0), (7, 0)]
    assert tuple(rec.points3D[1].color) == (255, 0, 3)


# --------------------------------------------------------------------------------------------------------------
# Predictions from a synthetic scene's truth

FRAMES, H, W = 6, 224, 294


@pytest.fixture(scope="module")
def room():
    return render_scene(SceneConfig(num_frames=FRAMES, height=H, width=W, motion="static", texture_noise=0.2, seed=3))


def _predictions(tmp_path, scene, photo_scale: int = 1, **noise):
    return predictions_from_truth(scene, tmp_path, photo_scale, **noise)


def _read_cameras_any(folder):
    model = read_model(folder / "sparse" / "0")
    images = sorted(model.images.values(), key=lambda im: im.id)
    return model, [image_extrinsics(im) for im in images], None


def _read_cameras(folder):
    model = read_model(folder / "sparse" / "0")
    images = sorted(model.images.values(), key=lambda im: im.id)
    return model, [image_extrinsics(im) for im in images], [camera_intrinsics(model.cameras[im.camera_id])[0]
                                                              for im in images]


@pytest.mark.parametrize("photo_scale", [1, 2])
def test_truth_exports_to_the_truth(tmp_path, room, photo_scale):
    """Noise-free predictions: cameras at the photos' size equal the truth scaled through the loader's map
    (float64 precision), poses equal it, every point lies on the true surface, the photos are copied as they are."""
    path, E, K = predictions_from_truth(room, tmp_path, photo_scale)
    report = export_colmap(read_predictions(path), tmp_path / "ws", conf_percentile=0, max_points=5000)
    model, Eo, Ko = _read_cameras(tmp_path / "ws")
    scale = np.diag([photo_scale, photo_scale, 1.0])
    # The render's principal point (pixel centres) at the photo's size: (c + 0.5) * scale - 0.5.
    expected_K = scale @ K[0]
    expected_K[:2, 2] = (K[0, :2, 2] + 0.5) * photo_scale - 0.5
    assert np.allclose(Ko[0], expected_K, rtol=1e-12, atol=1e-9)
    for s in range(FRAMES):
        assert np.allclose(Eo[s], E[s], atol=1e-6)  # the truth is float32: its rotations are orthonormal to 1e-7
        assert model.cameras[s + 1].width == W * photo_scale
    _, xyz = model.points3d
    assert report.num_points == len(xyz) == 5000
    # Points on the truth: each is the world point of the pixel it came from.
    world = room["world_points"].double().numpy().reshape(-1, 3)
    nearest = np.min(np.linalg.norm(world[None, ::7] - xyz[:200, None], axis=-1), axis=1)
    assert np.median(nearest) < 0.05
    for s in range(FRAMES):
        name = f"{s:03d}.png"
        assert (tmp_path / "ws" / "images" / name).read_bytes() == (tmp_path / "photos" / name).read_bytes()
    # The round trip the README documents: the workspace is a training scene.
    item = ColmapScenes(roots=[str(tmp_path / "ws")], num_frames=FRAMES, long_side=W)[0]
    assert item["images"].shape[0] == FRAMES and torch.isfinite(item["extrinsics"]).all()


@pytest.fixture(scope="module")
def room8():
    return render_scene(SceneConfig(num_frames=8, height=H, width=W, motion="static", texture_noise=0.2, seed=0))


def _adjusted(tmp_path, scene, tracks: str = "photos", **noise):
    path, E, K = predictions_from_truth(scene, tmp_path, photo_scale=2, **noise)
    if tracks == "head":  # a track head right to 0.3 px
        add_head_tracks(path, head_tracks_from_truth(scene))
    report = export_colmap(read_predictions(path), tmp_path / "ws", conf_percentile=0, ba=True, shared_camera=True,
                           tracks=tracks)
    _, Eo, Ko = _read_cameras(tmp_path / "ws")
    truth_E = list(scene["extrinsics"].double().numpy())
    truth_K = [np.diag([2.0, 2.0, 1.0]) @ k for k in scene["intrinsics"].double().numpy()]
    noisy_K = [np.diag([2.0, 2.0, 1.0]) @ k for k in K]
    before = (relative_rotation_error_deg(list(E), truth_E), relative_translation_error_deg(list(E), truth_E),
              focal_error(noisy_K, truth_K))
    after = (relative_rotation_error_deg(Eo, truth_E), relative_translation_error_deg(Eo, truth_E),
             focal_error(Ko, truth_K))
    return before, after, report.bundle


def test_bundle_adjustment_brings_noisy_cameras_back(tmp_path, room8):
    """1 degree of rotation, 0.03 units of translation and 3 % of focal noise, one shared camera, photos twice the
    model's input: after --ba the relative rotation and translation errors fall 4x and the reprojection error 5x,
    and the focal error does not grow (benchmarks/colmap_ba.py, 3 scenes: 19x, 25x, 26x; focal 2.1 -> 0.8 %)."""
    pytest.importorskip("pycolmap")
    before, after, b = _adjusted(tmp_path, room8, pose_deg=1.0, shift=0.03, focal=0.03)
    assert after[0] < before[0] / 4 and after[1] < before[1] / 4, (before, after)
    assert after[2] <= before[2], (before, after)
    assert b["error_after_px"] < b["error_before_px"] / 5, b
    assert b["observations_after"] > 0.9 * b["observations_before"], b


def test_bundle_adjustment_over_the_track_heads_tracks_brings_noisy_cameras_back(tmp_path, room8):
    """`--tracks head`: the same noise as above, the observations those of a track head right to 0.3 px (4 query
    frames, 256 queries each, visible where the truth says so): rotation and translation errors fall 4x, the
    reprojection error 5x, and nearly every observation is kept."""
    pytest.importorskip("pycolmap")
    before, after, b = _adjusted(tmp_path, room8, tracks="head", pose_deg=1.0, shift=0.03, focal=0.03)
    assert b["tracks"] == "head"
    assert after[0] < before[0] / 4 and after[1] < before[1] / 4, (before, after)
    assert after[2] <= before[2], (before, after)
    assert b["error_after_px"] < b["error_before_px"] / 5, b
    assert b["observations_after"] > 0.9 * b["observations_before"], b


def test_track_head_tracks_from_frame_0_are_vggts_own_and_each_query_stays_pinned(room8):
    """`predict_head_tracks` tracks from every query frame on the feature maps of one aggregator pass: from frame 0
    it gives what `VGGT(images, query_points)` gives (tracks and visibility), and from every query frame the
    query frame's track is the query itself."""
    from vggt_ft.backbone import VGGT
    from vggt_ft.colmap.head_tracks import _corners, predict_head_tracks
    from vggt_ft.scene_outputs import images_to_uint8

    torch.manual_seed(0)
    model = VGGT("tiny").eval()
    images = room8["images"][:4, :, :112, :112]
    with torch.no_grad():
        out = model(images, extra_layers=model.required_layers())
    conf = out["depth_conf"][0].numpy()
    first = predict_head_tracks(model, images, out["aggregated_tokens"], conf, query_frames=1, queries_per_frame=32)
    assert set(first.query_frame) == {0} and len(first.query_frame) > 8
    with torch.no_grad():
        own = model(images, query_points=torch.as_tensor(first.xy[:, 0], dtype=torch.float32)[None])
    assert np.allclose(first.xy, own["track"][0].permute(1, 0, 2).numpy(), atol=1e-4)
    assert np.allclose(first.vis, own["vis"][0].permute(1, 0).numpy(), atol=1e-5)
    every = predict_head_tracks(model, images, out["aggregated_tokens"], conf, query_frames=4, queries_per_frame=16)
    assert set(every.query_frame) == {0, 1, 2, 3}
    pictures = images_to_uint8(images)
    for a in range(4):
        # The query frame's column is the corners queried there (the tracker pins it), to float rounding.
        corners = _corners(pictures[a], conf[a] >= np.median(conf[a]), 16)
        assert np.abs(every.xy[every.query_frame == a, a] - corners).max() < 1e-4


def test_bundle_adjustment_moves_the_dense_points_onto_the_surface(tmp_path, room8):
    """--ba writes each photo's confident depth through the adjusted cameras as well as the tracked points: those
    dense points lie closer to the true surface than the same points through the noisy cameras (median distance
    to the nearest true point: 0.043 -> 0.020 measured; asserted 1.5x)."""
    pytest.importorskip("pycolmap")
    path, _, _ = predictions_from_truth(room8, tmp_path, photo_scale=2, pose_deg=1.0, shift=0.03, focal=0.03)
    world = room8["world_points"].reshape(-1, 3).double()[::3]
    distance = {}
    for ba in (False, True):
        report = export_colmap(read_predictions(path), tmp_path / f"ws{ba}", conf_percentile=0, ba=ba,
                               shared_camera=True, max_points=3000)
        _, xyz = read_model(tmp_path / f"ws{ba}" / "sparse" / "0").points3d
        assert not ba or report.bundle["dense_points"] == 3000
        dense = torch.from_numpy(xyz[-3000:])  # the dense points come after the tracked ones
        distance[ba] = float(torch.cdist(dense, world).min(dim=1).values.median())
    assert distance[True] < distance[False] / 1.5, distance


def test_bundle_adjustment_of_exact_cameras_stays_at_the_matches_floor(tmp_path, room8):
    """Exact predictions: --ba can only add the matches' error (Lucas-Kanade, ~0.3 px): rotations stay within
    0.3 degrees and focal lengths within 2 % (benchmark, 3 scenes: 0.17 degrees, 0.5 %), reprojection error below
    0.5 px."""
    pytest.importorskip("pycolmap")
    before, after, b = _adjusted(tmp_path, room8)
    assert before[0] < 0.01 and after[0] < 0.3 and after[2] < 0.02, (before, after)
    assert b["error_after_px"] < 0.5, b


def _matched(scene):
    """The export's tracks for ``scene``, every pixel with a depth on the photo allowed to hold a corner."""
    from vggt_ft.colmap.tracks import match_tracks

    return match_tracks(scene, np.isfinite(scene.depth) & (scene.depth > 0) & scene.inside_photo())


def test_depth_maps_out_of_scale_with_each_other_still_match(tmp_path, room8):
    """Each frame's depth 10 % out of scale with the others' (as a feed-forward model's per-frame depth is), with
    2 degrees of rotation noise: the depth test divides each pair's depth ratio out, so no photo loses its matches
    and --ba still brings the cameras back (before the ratio, the depth test failed every match of a frame whose
    scale was off by more than its 10 % tolerance: frame 5 of this scene kept none, and rotations got worse,
    3.4 -> 4.8 degrees)."""
    pytest.importorskip("pycolmap")
    noise = dict(pose_deg=2.0, shift=0.06, focal=0.05, depth_scale=0.1)
    path, _, _ = predictions_from_truth(room8, tmp_path / "p", photo_scale=2, **noise)
    scene = read_predictions(path)
    tracks = _matched(scene)
    per_frame = np.bincount(np.concatenate(tracks.frames), minlength=8)
    assert per_frame.min() > 100, per_frame
    before, after, b = _adjusted(tmp_path, room8, **noise)
    assert after[0] < before[0] / 10 and after[1] < before[1] / 4, (before, after)
    assert not b["photos_not_adjusted"], b


def test_retriangulation_between_rounds_brings_observations_back(tmp_path, room8):
    """Between rounds the adjusted cameras re-triangulate (COLMAP's IncrementalTriangulator on the tracks'
    correspondence graph): observations dropped while the cameras were the prediction's come back where they now
    reproject within the round's threshold, so more are kept than without, and none above the last threshold."""
    pycolmap = pytest.importorskip("pycolmap")
    from vggt_ft.colmap import bundle
    from vggt_ft.colmap.export import colmap_cameras

    path, _, _ = predictions_from_truth(room8, tmp_path, photo_scale=2, pose_deg=2.0, shift=0.06, focal=0.05,
                                        depth_scale=0.1)
    scene = read_predictions(path)
    tracks = _matched(scene)
    cameras, camera_ids = colmap_cameras(scene, "PINHOLE", True)
    reports = {}
    for retriangulate in (False, True):
        cams, images, points, reports[retriangulate] = bundle.bundle_adjust(scene, cameras, camera_ids, tracks,
                                                                            retriangulate=retriangulate)
    assert reports[False]["observations_retriangulated"] == 0
    assert reports[True]["observations_retriangulated"] > 0, reports
    assert reports[True]["observations_after"] > reports[False]["observations_after"], reports
    # What is written holds only observations within the last round's threshold.
    write_model(tmp_path / "m", cams, images, points)
    rec = pycolmap.Reconstruction(str(tmp_path / "m"))
    worst = 0.0
    for point in rec.points3D.values():
        for element in point.track.elements:
            image = rec.images[element.image_id]
            projected = image.project_point(point.xyz)
            worst = max(worst, float(np.linalg.norm(projected - image.points2D[element.point2D_idx].xy)))
    assert worst <= bundle.ROUNDS_PX[-1] + 1e-6, worst


def test_a_photo_with_too_few_observations_keeps_its_predicted_pose(tmp_path, room8):
    """A photo left with fewer than 30 observations would be a free direction of the adjustment (a singular
    system, a pose anywhere): it keeps its predicted pose, exactly, the report names it, and its observations
    leave the problem, so the others are adjusted as well as without it (rotation error 1.67 -> 0.14 degrees
    measured; asserted 4x); with at most one photo adjustable the export says so in one line."""
    pytest.importorskip("pycolmap")
    from vggt_ft.colmap import bundle
    from vggt_ft.colmap.export import colmap_cameras
    from vggt_ft.colmap.tracks import Tracks

    path, E, _ = predictions_from_truth(room8, tmp_path, photo_scale=2, pose_deg=1.0, shift=0.03, focal=0.03)
    scene = read_predictions(path)
    tracks = _matched(scene)

    def without(frames_out: set[int], keep: int = 0) -> Tracks:
        kept = {f: 0 for f in frames_out}
        frames, xys, xyz, rgb = [], [], [], []
        for p, (f, xy) in enumerate(zip(tracks.frames, tracks.xy)):
            mask = np.ones(len(f), bool)
            for k, frame in enumerate(f):
                if frame in kept:
                    mask[k] = kept[frame] < keep
                    kept[frame] += int(mask[k])
            if mask[0] and mask.sum() >= 2:  # the anchor's observation stays first
                frames.append(f[mask]), xys.append(xy[mask]), xyz.append(tracks.xyz[p]), rgb.append(tracks.rgb[p])
        return Tracks(np.array(xyz), np.array(rgb), frames, xys)

    cameras, camera_ids = colmap_cameras(scene, "PINHOLE", True)
    _, images, _, report = bundle.bundle_adjust(scene, cameras, camera_ids, without({5}, keep=10), retriangulate=False)
    assert report["photos_not_adjusted"] == ["005.png"], report
    extrinsics = [image_extrinsics(im) for im in images]
    assert np.allclose(extrinsics[5], E[5], atol=1e-9)
    truth = list(room8["extrinsics"].double().numpy())
    others = [s for s in range(8) if s != 5]
    assert (relative_rotation_error_deg([extrinsics[s] for s in others], [truth[s] for s in others])
            < relative_rotation_error_deg([E[s] for s in others], [truth[s] for s in others]) / 4)
    with pytest.raises(bundle.BundleAdjustmentFailed, match="at most one photo keeps 30 observations"):
        bundle.bundle_adjust(scene, cameras, camera_ids, without(set(range(1, 8)), keep=10), retriangulate=False)


def test_the_command_line_reports_retriangulation_and_refuses_an_adjustment_with_nothing_to_adjust(
        tmp_path, room8, capsys, monkeypatch):
    pytest.importorskip("pycolmap")
    from vggt_ft.colmap import bundle

    path, _, _ = predictions_from_truth(room8, tmp_path, photo_scale=2, pose_deg=1.0, shift=0.03, focal=0.03)
    assert exit_code(["colmap", str(path), "--out", str(tmp_path / "ws"), "--ba", "--shared-camera"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"kept \d+ of \d+ observations, \d+ of \d+ points \(\d+ observations re-triangulated\)", out), out
    # Every photo below the observations a pose needs: one line naming the file, and no workspace.
    monkeypatch.setattr(bundle, "MIN_FRAME_OBSERVATIONS", 10**6)
    _fails(capsys, ["colmap", str(path), "--out", str(tmp_path / "none"), "--ba"], "pred.npz",
           "leave --ba off")
    assert not (tmp_path / "none").exists()


# --------------------------------------------------------------------------------------------------------------
# The command line


def test_photos_to_colmap_to_training_scene_from_the_command_line(tmp_path):
    """`vggt-ft infer PHOTOS --colmap DIR` with the shipped weights: a workspace COLMAP's tools read (pycolmap
    here), at the photos' size, which ColmapScenes reads as a scene."""
    photos = need_shared("images") / "kitchen"
    out = tmp_path / "ws"
    done = cli(["infer", str(photos), "--out", str(tmp_path / "p.npz"), "--weights", "tiny-synthetic", "--config",
                "tiny", "--size", "224", "--colmap", str(out), "--camera-model", "SIMPLE_RADIAL", "--text",
                "--no-ply", "--no-glb", "--no-cameras", "--no-maps"], cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    assert f"wrote {out}/sparse/0" in done.stdout
    model = read_model(out / "sparse" / "0")
    first = cv2.imread(str(sorted(photos.iterdir())[0]))
    assert {(c.width, c.height) for c in model.cameras.values()} == {(first.shape[1], first.shape[0])}
    assert (out / "sparse" / "0" / "cameras.txt").is_file() and len(list((out / "images").iterdir())) == len(model.images)
    item = ColmapScenes(roots=[str(out)], num_frames=2, long_side=224)[0]
    assert torch.isfinite(item["extrinsics"]).all()


def test_photos_to_colmap_over_the_track_heads_tracks_from_the_command_line(tmp_path):
    """`vggt-ft infer PHOTOS --colmap DIR --ba --tracks head` with the shipped weights: the track head tracks from
    the query frames, its tracks are in the npz (and `vggt-ft colmap --tracks head` adjusts over them again),
    and bundle adjustment lowers the reprojection error over them. (Matching on the photos finds no match here:
    the stand-in's cameras put the reprojections too far off for Lucas-Kanade; the head needs no camera.)"""
    pytest.importorskip("pycolmap")
    photos = need_shared("images") / "kitchen"
    common = ["--no-ply", "--no-glb", "--no-cameras", "--no-maps"]
    done = cli(["infer", str(photos), "--out", str(tmp_path / "p.npz"), "--weights", "tiny-synthetic", "--config",
                "tiny", "--size", "224", "--colmap", str(tmp_path / "ws"), "--ba", "--tracks", "head", *common],
               cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    found = re.search(r"over tracks of the track head: reprojection error ([\d.]+) -> ([\d.]+) px", done.stdout)
    assert found and float(found[2]) < float(found[1]) / 2, done.stdout
    scene = read_predictions(tmp_path / "p.npz")
    assert scene.head_tracks is not None and len(scene.head_tracks.query_frame) > 100
    assert set(scene.head_tracks.query_frame) == set(range(min(8, scene.num_frames)))
    model = read_model(tmp_path / "ws" / "sparse" / "0")
    assert len(model.images) == scene.num_frames
    again = cli(["colmap", str(tmp_path / "p.npz"), "--out", str(tmp_path / "ws2"), "--ba", "--tracks", "head"],
                cwd=tmp_path)
    assert again.returncode == 0 and "over tracks of the track head" in again.stdout, again.stderr[-3000:]


def _fails(capsys, argv: list[str], *needles: str) -> None:
    assert exit_code(argv) == 2
    assert_one_line_error(capsys.readouterr().err, *needles)


def test_bad_inputs_and_outputs_each_give_one_line(tmp_path, room, capsys):
    path, _, _ = _predictions(tmp_path, room)
    # An npz without cameras
    arrays = dict(np.load(path))
    del arrays["extrinsics"]
    np.savez(tmp_path / "nocams.npz", **arrays)
    _fails(capsys, ["colmap", str(tmp_path / "nocams.npz"), "--out", str(tmp_path / "a")],
                          "no 'extrinsics' array")
    # Masks of the wrong size
    masks = tmp_path / "masks"
    masks.mkdir()
    for s in range(FRAMES):
        cv2.imwrite(str(masks / f"{s:03d}.png"), np.full((10, 10), 255, np.uint8))
    _fails(capsys, ["colmap", str(path), "--out", str(tmp_path / "b"), "--mask-dir", str(masks)],
                          "expected the photo's 294x224")
    # A workspace already there: refused, then replaced with --overwrite
    assert exit_code(["colmap", str(path), "--out", str(tmp_path / "c")]) == 0
    capsys.readouterr()
    _fails(capsys, ["colmap", str(path), "--out", str(tmp_path / "c")], "--overwrite")
    assert exit_code(["colmap", str(path), "--out", str(tmp_path / "c"), "--overwrite"]) == 0
    assert not [p for p in (tmp_path / "c").iterdir() if p.name.startswith(".")]
    # infer --colmap into that workspace: refused before the model runs, nothing written
    _fails(capsys, ["infer", str(tmp_path / "photos"), "--out", str(tmp_path / "again.npz"), "--config", "tiny",
                    "--colmap", str(tmp_path / "c")], "--overwrite")
    assert not (tmp_path / "again.npz").exists()
    # Into the photos' folder: refused, nothing written
    _fails(capsys, ["colmap", str(path), "--out", str(tmp_path / "photos")], "outside the photos")
    assert sorted(p.name for p in (tmp_path / "photos").iterdir()) == [f"{s:03d}.png" for s in range(FRAMES)]
    # image_paths naming something that is not a photo: refused, nothing copied
    arrays = dict(np.load(path))
    arrays["image_paths"] = np.array([str(tmp_path / "nocams.npz")] + list(arrays["image_paths"][1:]))
    np.savez(tmp_path / "stranger.npz", **arrays)
    _fails(capsys, ["colmap", str(tmp_path / "stranger.npz"), "--out", str(tmp_path / "e")], "nocams.npz")
    assert not (tmp_path / "e").exists()
    # Track-head tracks: half of them, none with --tracks head, --tracks head without --ba
    arrays = dict(np.load(path))
    arrays["track_xy"] = np.zeros((5, FRAMES, 2), np.float32)
    np.savez(tmp_path / "halftracks.npz", **arrays)
    _fails(capsys, ["colmap", str(tmp_path / "halftracks.npz"), "--out", str(tmp_path / "f")], "halftracks.npz",
           "'track_query_frame', 'track_vis'")
    _fails(capsys, ["colmap", str(path), "--out", str(tmp_path / "f"), "--ba", "--tracks", "head"], "pred.npz",
           "holds no tracks of VGGT's track head")
    _fails(capsys, ["colmap", str(path), "--out", str(tmp_path / "f"), "--tracks", "head"], "give --ba")
    assert not (tmp_path / "f").exists()
    # A photo gone since the prediction
    shutil.move(tmp_path / "photos" / "003.png", tmp_path / "003.png")
    _fails(capsys, ["colmap", str(path), "--out", str(tmp_path / "d")], "003.png")


def test_masks_keep_points_off_masked_pixels(tmp_path, room):
    path, _, _ = _predictions(tmp_path, room)
    masks = tmp_path / "masks"
    masks.mkdir()
    for s in range(FRAMES):
        mask = np.zeros((H, W), np.uint8)
        mask[:, : W // 2] = 255  # keep the left half only
        cv2.imwrite(str(masks / f"{s:03d}.png"), mask)
    export_colmap(read_predictions(path), tmp_path / "ws", conf_percentile=0, mask_dir=masks, max_points=None)
    model = read_model(tmp_path / "ws" / "sparse" / "0")
    xs = np.concatenate([im.xys[:, 0] for im in model.images.values()])
    assert len(xs) > 0 and xs.max() < W / 2 + 0.5  # COLMAP pixels: the left half ends at W/2


# --------------------------------------------------------------------------------------------------------------
# Fisheye: the fisheye task's Kannala-Brandt lenses as OPENCV_FISHEYE


@pytest.fixture(scope="module")
def fisheye_room():
    # 200 degrees edge to edge: some pixels see past 90 degrees, which OPENCV_FISHEYE cannot represent.
    return render_scene(SceneConfig(num_frames=FRAMES, height=H, width=W, motion="static", texture_noise=0.2,
                                    camera="fisheye", fov_deg=200.0, max_ray_deg=110.0, seed=4))


def test_fisheye_truth_exports_as_opencv_fisheye(tmp_path, fisheye_room):
    """The lens is written as it is (COLMAP's principal point +0.5); every point's observation is where pycolmap's
    OPENCV_FISHEYE projects it (0.01 px); pixels 85 degrees or more off the axis give no point, and the report counts
    them."""
    path, E, K = fisheye_predictions_from_truth(fisheye_room, tmp_path)
    report = export_colmap(read_predictions(path), tmp_path / "ws", conf_percentile=0, max_points=3000)
    assert report.pixels_past_85_deg > 0
    model = read_model(tmp_path / "ws" / "sparse" / "0")
    camera = model.cameras[1]
    assert camera.model == "OPENCV_FISHEYE"
    expected = [K[0, 0, 0], K[0, 1, 1], K[0, 0, 2] + 0.5, K[0, 1, 2] + 0.5, *fisheye_room["distortion"][0].tolist()]
    assert np.allclose(camera.params, expected, rtol=1e-6)
    pycolmap = pytest.importorskip("pycolmap")
    rec = pycolmap.Reconstruction(str(tmp_path / "ws" / "sparse" / "0"))
    errors = []
    for image in rec.images.values():
        cam = rec.cameras[image.camera_id]
        pose = image.cam_from_world()
        for p2d in image.points2D:
            xyz = pose * rec.points3D[p2d.point3D_id].xyz
            errors.append(np.linalg.norm(cam.img_from_cam(xyz) - p2d.xy))
    assert len(errors) == 3000 and np.max(errors) < 0.01, np.max(errors)


def test_fisheye_bundle_adjustment_brings_noisy_cameras_back(tmp_path, fisheye_room):
    pytest.importorskip("pycolmap")
    path, E, K = fisheye_predictions_from_truth(fisheye_room, tmp_path, pose_deg=1.0, shift=0.03)
    report = export_colmap(read_predictions(path), tmp_path / "ws", conf_percentile=0, ba=True, shared_camera=True)
    _, Eo, _ = _read_cameras_any(tmp_path / "ws")
    truth = list(fisheye_room["extrinsics"].double().numpy())
    before, after = relative_rotation_error_deg(list(E), truth), relative_rotation_error_deg(Eo, truth)
    assert after < before / 4, (before, after)
    assert report.bundle["error_after_px"] < report.bundle["error_before_px"] / 5, report.bundle


def test_a_predictions_folder_gives_a_workspace_per_scene(tmp_path, room, capsys):
    """`vggt-ft colmap FOLDER`: one workspace per npz, a `predict geometry` one (colours, no photo files: the input
    images are written) beside an `infer` one."""
    path, E, K = predictions_from_truth(room, tmp_path / "a")
    arrays = dict(np.load(path))
    geometry = {k: arrays[k] for k in ("extrinsics", "intrinsics", "depth", "depth_conf")}
    geometry["colors"] = (arrays["images"].transpose(0, 2, 3, 1) * 255 + 0.5).astype(np.uint8)
    folder = tmp_path / "predictions"
    folder.mkdir()
    shutil.copy(path, folder / "infer_scene.npz")
    np.savez(folder / "geometry_scene.npz", **geometry)
    assert exit_code(["colmap", str(folder), "--out", str(tmp_path / "ws")]) == 0
    for name in ("infer_scene", "geometry_scene"):
        model = read_model(tmp_path / "ws" / name / "sparse" / "0")
        assert len(model.images) == FRAMES
    written = sorted(p.name for p in (tmp_path / "ws" / "geometry_scene" / "images").iterdir())
    assert written == [f"frame_{s:04d}.png" for s in range(FRAMES)]
    back = cv2.cvtColor(cv2.imread(str(tmp_path / "ws" / "geometry_scene" / "images" / written[2])), cv2.COLOR_BGR2RGB)
    assert np.array_equal(back, geometry["colors"][2])


# --------------------------------------------------------------------------------------------------------------
# COLMAP's own command line reads what the export writes


def _colmap_command() -> str:
    found = shutil.which("colmap")
    if found:
        return found
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail("CI=true but no `colmap` command: .ci/run installs Debian's colmap package")
    pytest.skip("no `colmap` command on this machine (apt-get install colmap); .ci/run installs it")


def test_colmap_command_line_reads_the_export(tmp_path, room8):
    """`colmap model_analyzer` counts what was written (cameras, images, points, observations, the mean of the
    points' reprojection errors), and `colmap model_converter` to text gives back the same cameras and poses."""
    colmap = _colmap_command()
    pycolmap = pytest.importorskip("pycolmap")
    path, _, _ = predictions_from_truth(room8, tmp_path, photo_scale=2, pose_deg=1.0, shift=0.03, focal=0.03)
    report = export_colmap(read_predictions(path), tmp_path / "ws", conf_percentile=0, ba=True, max_points=3000,
                           camera_model="OPENCV", shared_camera=True, refine_distortion=True)
    sparse = tmp_path / "ws" / "sparse" / "0"
    env = {**os.environ, "QT_QPA_PLATFORM": "offscreen"}
    done = subprocess.run([colmap, "model_analyzer", "--path", str(sparse)], capture_output=True, text=True, env=env,
                          timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    text = done.stdout + done.stderr
    counts = {k: float(v) for k, v in re.findall(r"(Cameras|Images|Points|Observations): ([\d.]+)", text)}
    assert counts == {"Cameras": 1, "Images": 8, "Points": report.num_points, "Observations": report.num_observations}
    # COLMAP's mean is over points: the tracked ones' errors, the dense points' (one view each) zeros.
    error = float(re.search(r"Mean reprojection error: ([\d.]+)px", text).group(1))
    stored = [point.error for point in pycolmap.Reconstruction(str(sparse)).points3D.values()]
    assert abs(error - np.mean(stored)) < 1e-5 and 0 < error < report.bundle["error_after_px"], (error, report.bundle)
    converted = tmp_path / "txt"
    converted.mkdir()
    done = subprocess.run([colmap, "model_converter", "--input_path", str(sparse), "--output_path", str(converted),
                           "--output_type", "TXT"], capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    ours, theirs = read_model(sparse), read_model(converted)
    assert np.allclose(theirs.cameras[1].params, ours.cameras[1].params, rtol=1e-9)
    for image_id, image in ours.images.items():
        assert np.allclose(theirs.images[image_id].tvec, image.tvec, atol=1e-9)
        assert np.allclose(np.abs(theirs.images[image_id].qvec @ image.qvec), 1.0, atol=1e-9)


def test_a_failed_overwrite_leaves_the_old_workspace(tmp_path, room, monkeypatch):
    """--overwrite moves the new images/ and sparse/ in only once both are written; when a move fails, the old
    workspace is put back as it was and no staging folder is left."""
    path, _, _ = predictions_from_truth(room, tmp_path)
    scene = read_predictions(path)
    export_colmap(scene, tmp_path / "ws", max_points=100)
    before = {p.relative_to(tmp_path / "ws"): p.read_bytes() for p in (tmp_path / "ws").rglob("*") if p.is_file()}
    import vggt_ft.colmap.export as export_module

    real_replace, calls = os.replace, []

    def failing_replace(src, dst):
        calls.append((src, dst))
        if len(calls) == 4:  # old images and sparse aside, new images in: the new sparse fails
            raise OSError("disk full")
        return real_replace(src, dst)

    monkeypatch.setattr(export_module.os, "replace", failing_replace)
    with pytest.raises(OSError, match="disk full"):
        export_colmap(scene, tmp_path / "ws", max_points=50, overwrite=True)
    after = {p.relative_to(tmp_path / "ws"): p.read_bytes() for p in (tmp_path / "ws").rglob("*") if p.is_file()}
    assert after == before
