"""Evaluation loaders of dynamic scenes (vggt_ft.data.sintel / tum_dynamic / bonn) on tiny files written here in
each dataset's format: binary readers, timestamp association, pose conventions (a known world point must land on
its known pixel at its known depth), default frame windows and sequence lists, and clear errors."""

from __future__ import annotations

import importlib
import inspect
import itertools
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml

from conftest import REPO
from vggt_ft.cameras import mat_to_quat
from vggt_ft.data.bonn import (
    BONN_DISTORTION, BONN_INTRINSICS, BONN_SEQUENCES, BONN_T_M, BONN_T_M_RIGID, BONN_T_ROS, BonnScenes,
    bonn_camera_pose, nearest_rotation,
)
from vggt_ft.data.sequences import frame_windows, pick_frames
from vggt_ft.data.sintel import SINTEL_SEQUENCES, SintelScenes, read_sintel_cam, read_sintel_depth
from vggt_ft.data.tum_dynamic import (
    TUM_DYNAMIC_SEQUENCES, TUM_FR3_INTRINSICS, TumDynamicScenes, associate, read_tum_list,
)

H, W = 28, 42
X_WORLD = np.array([0.3, -0.2, 4.0])
PIXELS = [(10, 7), (30, 20), (21, 14)]  # (u, v) of X_WORLD in frames 0, 1, 2
DEPTHS = [2.5, 3.0, 3.5]  # its z in those frames (multiples of 1/5000: exact in TUM's 16-bit PNGs)
RVECS = [(0.05, -0.1, 0.02), (-0.08, 0.15, -0.05), (0.1, 0.05, 0.2)]


def _K(fx=40.0, fy=38.0, cx=(W - 1) / 2, cy=(H - 1) / 2) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _camera_from_world(K, pixel, z, rvec) -> np.ndarray:
    """``[3, 4]`` OpenCV camera-from-world that sees X_WORLD at ``pixel`` with z-depth ``z``."""
    R = cv2.Rodrigues(np.array(rvec, dtype=np.float64))[0]
    p = z * np.linalg.inv(K) @ np.array([pixel[0], pixel[1], 1.0])
    return np.concatenate([R, (p - R @ X_WORLD)[:, None]], axis=1)


def _world_from_camera(E) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = E[:3, :3].T, -E[:3, :3].T @ E[:3, 3]
    return T


def _depth_map(pixel, z, background=6.0) -> np.ndarray:
    depth = np.full((H, W), background, dtype=np.float32)
    u, v = pixel
    depth[max(v - 2, 0):v + 3, max(u - 2, 0):u + 3] = z  # a patch, so it survives resampling
    return depth


def _image(seed) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (H, W, 3), dtype=np.uint8)


def _check_point(out, K_used=None, frames=range(3)):
    """X_WORLD lands on its pixel at its depth in every frame, and that pixel's world point is X_WORLD."""
    for s in frames:
        E, K = out["extrinsics"][s].double().numpy(), out["intrinsics"][s].double().numpy()
        if K_used is not None:
            assert np.allclose(K, K_used, atol=1e-6)
        p = E[:, :3] @ X_WORLD + E[:, 3]
        uv = (K @ p)[:2] / p[2]
        assert np.allclose(uv, PIXELS[s], atol=1e-4) and p[2] == pytest.approx(DEPTHS[s], abs=1e-4)
        u, v = PIXELS[s]
        assert out["valid"][s, v, u] and out["depth"][s, v, u] == pytest.approx(DEPTHS[s], abs=1e-5)
        assert np.allclose(out["world_points"][s, v, u].double().numpy(), X_WORLD, atol=1e-4)


# --------------------------------------------------------------------------------------------------------------
# Sintel
# --------------------------------------------------------------------------------------------------------------


def _write_dpt(path: Path, depth: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = depth.shape
    path.write_bytes(b"PIEH" + struct.pack("<ii", w, h) + depth.astype("<f4").tobytes())


def _write_cam(path: Path, M: np.ndarray, N: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"PIEH" + M.astype("<f8").tobytes() + N.astype("<f8").tobytes())


def _write_sintel(root: Path, seq="alley_2", num=3, render_pass="final", masks=False, sky=True) -> Path:
    training = root / "training"
    K = _K()
    for s in range(num):
        stem = f"frame_{s + 1:04d}"
        k = s % 3
        image_path = training / render_pass / seq / f"{stem}.png"
        image_path.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(image_path), _image(s))
        depth = _depth_map(PIXELS[k], DEPTHS[k])
        if sky:
            depth[0, 0] = 1e11  # Sintel's sky
        _write_dpt(training / "depth" / seq / f"{stem}.dpt", depth)
        _write_cam(training / "camdata_left" / seq / f"{stem}.cam", K,
                   _camera_from_world(K, PIXELS[k], DEPTHS[k], RVECS[k]))
        if masks and s < num - 1:  # as MonST3R's labels: none for the last frame
            mask = np.zeros((H, W), np.uint8)
            mask[:, : W // 2] = 255
            (training / "dynamic_label_perfect" / seq).mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(training / "dynamic_label_perfect" / seq / f"{stem}.png"), mask)
    return root


def test_sintel_binary_readers_round_trip_and_fail_naming_the_file(tmp_path):
    depth = np.random.default_rng(0).random((5, 7)).astype(np.float32)
    _write_dpt(tmp_path / "a.dpt", depth)
    assert np.array_equal(read_sintel_depth(tmp_path / "a.dpt"), depth)
    M, N = _K(), _camera_from_world(_K(), (3, 4), 2.0, RVECS[0])
    _write_cam(tmp_path / "a.cam", M, N)
    M2, N2 = read_sintel_cam(tmp_path / "a.cam")
    assert np.array_equal(M2, M) and np.array_equal(N2, N)

    bad_tag = tmp_path / "tag.dpt"
    bad_tag.write_bytes(b"XIEH" + (tmp_path / "a.dpt").read_bytes()[4:])
    with pytest.raises(ValueError, match=r"tag\.dpt.*tag.*202021\.25"):
        read_sintel_depth(bad_tag)
    short = tmp_path / "short.dpt"
    short.write_bytes((tmp_path / "a.dpt").read_bytes()[:-4])
    with pytest.raises(ValueError, match=r"short\.dpt: truncated .* 7x5 .* 152"):
        read_sintel_depth(short)
    header = tmp_path / "header.dpt"
    header.write_bytes(b"PIEH" + struct.pack("<i", 7))
    with pytest.raises(ValueError, match=r"header\.dpt: truncated.*header needs 12"):
        read_sintel_depth(header)
    cam_short = tmp_path / "short.cam"
    cam_short.write_bytes((tmp_path / "a.cam").read_bytes()[:100])
    with pytest.raises(ValueError, match=r"short\.cam: truncated .*172"):
        read_sintel_cam(cam_short)
    cam_tag = tmp_path / "tag.cam"
    cam_tag.write_bytes(b"\0\0\0\0" + (tmp_path / "a.cam").read_bytes()[4:])
    with pytest.raises(ValueError, match=r"tag\.cam: not a Sintel camera file"):
        read_sintel_cam(cam_tag)
    scaled = tmp_path / "scaled.cam"
    _write_cam(scaled, M, np.concatenate([2 * N[:, :3], N[:, 3:]], axis=1))
    with pytest.raises(ValueError, match=r"scaled\.cam: .*not a rotation"):
        read_sintel_cam(scaled)
    with pytest.raises(FileNotFoundError, match="none.cam"):
        read_sintel_cam(tmp_path / "none.cam")


def test_sintel_known_point_lands_on_its_pixel_and_sky_is_invalid(tmp_path):
    root = _write_sintel(tmp_path)
    data = SintelScenes(root, sequences=["alley_2"], out_hw=(H, W), centre_principal_point=False)
    out = data[0]
    assert out["images"].shape == (3, 3, H, W) and out["world_points"].shape == (3, H, W, 3)
    assert out["name"] == "alley_2" and out["frame_indices"].tolist() == [0, 1, 2]
    assert out["frame_indices"].dtype == torch.int64 and "dynamic_mask" not in out
    # The .cam's M is used as it is: the principal point (W - 1) / 2 is the centre in our convention.
    _check_point(out, K_used=_K())
    assert not out["valid"][:, 0, 0].any() and (out["world_points"][:, 0, 0] == 0).all()
    image = cv2.imread(str(root / "training/final/alley_2/frame_0002.png"))[..., ::-1]
    assert torch.allclose(out["images"][1].permute(1, 2, 0), torch.from_numpy(image / 255.0).float())
    kept = SintelScenes(root, sequences=["alley_2"], out_hw=(H, W), centre_principal_point=False, max_depth=None)[0]
    assert kept["valid"][:, 0, 0].all() and kept["depth"][0, 0, 0] == pytest.approx(1e11, rel=1e-6)


def test_sintel_resized_output_keeps_point_on_its_depth(tmp_path):
    root = _write_sintel(tmp_path)
    out = SintelScenes(root, sequences=["alley_2"], long_side=56)[0]  # the reference size rule and crop
    assert out["images"].shape[-2:] == (28, 56)
    for s in range(3):
        E, K = out["extrinsics"][s].double().numpy(), out["intrinsics"][s].double().numpy()
        p = E[:, :3] @ X_WORLD + E[:, 3]
        u, v = np.round((K @ p)[:2] / p[2]).astype(int)
        assert out["depth"][s, v, u] == pytest.approx(DEPTHS[s], abs=1e-5)
        # The principal point lands at the image centre (VGGT's W / 2), within half a pixel.
        assert abs(K[0, 2] - 28) <= 0.5 and abs(K[1, 2] - 14) <= 0.5


def test_sintel_default_sequences_pass_and_frame_windows(tmp_path):
    assert SINTEL_SEQUENCES == ("alley_2", "ambush_4", "ambush_5", "ambush_6", "cave_2", "cave_4", "market_2",
                                "market_5", "market_6", "shaman_3", "sleeping_1", "sleeping_2", "temple_2",
                                "temple_3")
    defaults = {k: p.default for k, p in inspect.signature(SintelScenes).parameters.items()}
    assert defaults["sequences"] == SINTEL_SEQUENCES and defaults["render_pass"] == "final"
    assert (defaults["start"], defaults["num_frames"], defaults["stride"], defaults["chunk"]) == (0, None, 1, None)
    root = _write_sintel(tmp_path, num=7, sky=False)
    with pytest.raises(FileNotFoundError, match=r"ambush_4"):  # the default list is required to exist
        SintelScenes(root)
    assert len(SintelScenes(root, sequences=None)) == 1  # None: every sequence of the pass
    kw = dict(sequences=["alley_2"], out_hw=(H, W), centre_principal_point=False)
    chunked = SintelScenes(root, chunk=3, **kw)
    assert [w for _, w in chunked.items] == [[0, 1, 2], [3, 4, 5], [6]]
    assert chunked[1]["name"] == "alley_2_0003" and chunked[1]["frame_indices"].tolist() == [3, 4, 5]
    strided = SintelScenes(root, start=1, num_frames=3, stride=2, **kw)
    assert strided.items == [(0, [1, 3, 5])]
    assert SintelScenes(root, **kw)[(0, 4)]["frame_indices"].tolist() == [0, 2, 4, 6]  # evenly spaced
    with pytest.raises(ValueError, match=r"8 frames asked of an evaluation item with 7"):
        SintelScenes(root, **kw)[(0, 8)]
    with pytest.raises(ValueError, match=r"alley_2: the window start=2, num_frames=4, stride=2 needs 9 frames, "
                                         r"the sequence has 7"):
        SintelScenes(root, start=2, num_frames=4, stride=2, **kw)


def test_sintel_clean_pass_dynamic_masks_and_missing_files(tmp_path):
    root = _write_sintel(tmp_path, render_pass="clean", masks=True)
    with pytest.raises(FileNotFoundError, match=r"training/final"):
        SintelScenes(root, sequences=["alley_2"])
    data = SintelScenes(root, sequences=["alley_2"], render_pass="clean", dynamic_masks="dynamic_label_perfect",
                        out_hw=(14, 21))
    out = data[0]
    assert out["dynamic_mask"].shape == (3, 14, 21) and out["dynamic_mask"].dtype == torch.bool
    assert out["dynamic_mask_valid"].tolist() == [True, True, False]
    assert out["dynamic_mask"][:2, :, :9].all() and not out["dynamic_mask"][:2, :, 12:].any()
    assert not out["dynamic_mask"][2].any()
    with pytest.raises(FileNotFoundError, match=r"dynamic masks folder not found: .*no_masks/alley_2"):
        SintelScenes(root, sequences=["alley_2"], render_pass="clean", dynamic_masks="no_masks")
    (root / "training/camdata_left/alley_2/frame_0002.cam").unlink()
    with pytest.raises(FileNotFoundError, match=r"camdata_left/alley_2/frame_0002\.cam"):
        SintelScenes(root, sequences=["alley_2"], render_pass="clean")
    with pytest.raises(ValueError, match="render_pass"):
        SintelScenes(root, render_pass="albedo")


def test_frame_windows_and_pick_frames():
    assert frame_windows(10) == [list(range(10))]
    assert frame_windows(10, 2, None, 3) == [[2, 5, 8]]
    assert frame_windows(10, 0, 7, 1, chunk=3) == [[0, 1, 2], [3, 4, 5], [6]]
    with pytest.raises(ValueError, match="start=10, but the sequence has 10 frames"):
        frame_windows(10, 10)
    with pytest.raises(ValueError, match="stride must be an integer >= 1"):
        frame_windows(10, 0, None, 0)
    assert pick_frames([4, 5, 6, 7, 8], 3) == [4, 6, 8] and pick_frames([1, 2], None) == [1, 2]


# --------------------------------------------------------------------------------------------------------------
# Timestamp association (TUM's associate.py rule)
# --------------------------------------------------------------------------------------------------------------


def _associate_by_rule(first, second, max_difference, offset=0.0):
    """associate.py's rule written out: every candidate pair, sorted by (difference, a, b), taken greedily."""
    pairs = itertools.product(enumerate(first), enumerate(second))
    candidates = sorted((abs(a - (b + offset)), a, b, i, j) for (i, a), (j, b) in pairs
                        if abs(a - (b + offset)) < max_difference)
    used_a, used_b, pairs = set(), set(), []
    for _, _, _, i, j in candidates:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    return sorted(pairs)


def test_association_is_greedy_nearest_with_a_strict_cut():
    # Greedy by difference, not left to right: 0.010-0.008 (2 ms) is taken first, so 0.000 pairs with 0.019.
    assert associate([0.000, 0.010], [0.008, 0.019]) == [(0, 1), (1, 0)]
    # Each timestamp once: the second rgb frame wins the only depth frame, the first stays unmatched.
    assert associate([0.000, 0.010], [0.012]) == [(1, 0)]
    # max_difference is a strict bound, as associate.py's `<`.
    assert associate([0.0], [0.0199]) == [(0, 0)] and associate([0.0], [0.02]) == []
    assert associate([0.0, 1.0], [0.03, 1.025], max_difference=0.05) == [(0, 0), (1, 1)]
    assert associate([0.0, 1.0], [0.03, 1.025]) == []
    assert associate([0.1], [0.0], offset=0.1) == [(0, 0)]
    rng = np.random.default_rng(3)
    first = np.round(np.sort(rng.uniform(0, 1, 60)), 4).tolist()
    second = np.round(np.sort(rng.uniform(0, 1, 90)), 4).tolist()
    for max_difference in (0.005, 0.02, 0.1):
        assert associate(first, second, max_difference) == _associate_by_rule(first, second, max_difference)


def test_tum_lists_fail_naming_file_and_line(tmp_path):
    path = tmp_path / "rgb.txt"
    path.write_text("# comment\n1.0 rgb/1.png\n1.5 rgb/2.png extra\n")
    with pytest.raises(ValueError, match=r"rgb\.txt:3: expected 'timestamp filename'"):
        read_tum_list(path, 1)
    path.write_text("1.0 rgb/1.png\n1.0 rgb/2.png\n")
    with pytest.raises(ValueError, match=r"lines 1 and 2 have the same timestamp"):
        read_tum_list(path, 1)
    path.write_text("2.0 rgb/1.png\n1.0 rgb/2.png\n")
    assert read_tum_list(path, 1).fields == [["rgb/1.png"], ["rgb/2.png"]]
    with pytest.raises(ValueError, match=r"rgb\.txt:2: timestamp 1\.0 is earlier"):
        read_tum_list(path, 1, increasing=True)
    gt = tmp_path / "groundtruth.txt"
    gt.write_text("1.0,0,0,0,0,0,0,1\n2.0\t0 0 0 0 0 0\n")  # commas and tabs separate fields, as associate.py
    with pytest.raises(ValueError, match=r"groundtruth\.txt:2: expected 'timestamp tx ty tz qx qy qz qw'"):
        read_tum_list(gt, 7)


# --------------------------------------------------------------------------------------------------------------
# TUM RGB-D and Bonn
# --------------------------------------------------------------------------------------------------------------


def _pose_row(T) -> str:
    q = mat_to_quat(torch.from_numpy(T[:3, :3])).numpy()
    return " ".join(f"{v:.9f}" for v in (*T[:3, 3], *q))


def _write_tum(folder: Path, K, num=3, marker=None, skip_pose=(), skip_depth=(), images=True, t0=1000.0) -> Path:
    """A TUM-format sequence: frame s at t0 + s / 30 seeing X_WORLD as frame s % 3 of PIXELS / DEPTHS; depth 4 ms
    later; the true pose 1 ms after the frame and a decoy pose 12 ms before it (farther, and over 20 ms from
    the frame before, so never chosen)."""
    (folder / "rgb").mkdir(parents=True, exist_ok=True)
    (folder / "depth").mkdir(parents=True, exist_ok=True)
    rgb, depth, truth = ["# timestamp filename"], ["# timestamp filename"], ["# timestamp tx ty tz qx qy qz qw"]
    for s in range(num):
        t, k = t0 + s / 30, s % 3
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        if images:
            cv2.imwrite(str(folder / "rgb" / f"{t:.6f}.png"), _image(s))
        if s not in skip_depth:
            depth.append(f"{t + 0.004:.6f} depth/{t + 0.004:.6f}.png")
            if images:
                value = np.round(_depth_map(PIXELS[k], DEPTHS[k]) * 5000).astype(np.uint16)
                cv2.imwrite(str(folder / "depth" / f"{t + 0.004:.6f}.png"), value)
        if s not in skip_pose:
            T = _world_from_camera(_camera_from_world(K, PIXELS[k], DEPTHS[k], RVECS[k]))
            if marker is not None:
                T = marker(T)
            truth.append(f"{t + 0.001:.6f} {_pose_row(T)}")
            truth.append(f"{t - 0.012:.6f} {_pose_row(np.eye(4))}")
    for name, lines in (("rgb.txt", rgb), ("depth.txt", depth), ("groundtruth.txt", truth)):
        (folder / name).write_text("\n".join(lines) + "\n")
    return folder


TUM_SEQ = "rgbd_dataset_freiburg3_walking_xyz"


def _tum_K():
    fx, fy, cx, cy = TUM_FR3_INTRINSICS
    return _K(fx, fy, cx, cy)


def test_tum_known_point_lands_on_its_pixel(tmp_path):
    _write_tum(tmp_path / TUM_SEQ, _tum_K())
    data = TumDynamicScenes(tmp_path, sequences=[TUM_SEQ], num_frames=3, stride=1, out_hw=(H, W),
                            centre_principal_point=False)
    out = data[0]
    assert out["name"] == TUM_SEQ and out["frame_indices"].tolist() == [0, 1, 2]
    _check_point(out, K_used=_tum_K())  # groundtruth rows are world-from-camera: inverted, decoys not taken
    assert out["depth"][0, 0, 0] == pytest.approx(6.0)


def test_tum_window_counts_posed_frames_and_missing_depth(tmp_path):
    _write_tum(tmp_path / TUM_SEQ, _tum_K(), num=7, skip_pose=(1,), skip_depth=(4,))
    kw = dict(sequences=[TUM_SEQ], out_hw=(H, W), centre_principal_point=False)
    data = TumDynamicScenes(tmp_path, num_frames=3, stride=2, **kw)
    # Posed rgb frames are 0, 2, 3, 4, 5, 6 (frame 1 has no pose within 0.02 s); every 2nd of them.
    assert data.items == [(0, [0, 3, 5])]
    out = TumDynamicScenes(tmp_path, start=3, num_frames=1, **kw)[0]
    assert out["frame_indices"].tolist() == [4] and not out["valid"].any() and (out["depth"] == 0).all()
    with pytest.raises(ValueError, match=r"rgb\.txt:6 .*no depth image within 0\.02 s"):
        TumDynamicScenes(tmp_path, start=3, num_frames=1, missing_depth="error", **kw)
    with pytest.raises(ValueError, match=r"TUM sequence .*walking_xyz \(posed rgb frames\): the window start=0, "
                                         r"num_frames=90, stride=3 needs 268 frames, the sequence has 6"):
        TumDynamicScenes(tmp_path, **kw)


def test_tum_defaults_and_clear_errors(tmp_path):
    assert TUM_DYNAMIC_SEQUENCES == tuple(f"rgbd_dataset_freiburg3_{a}_{b}" for a in ("sitting", "walking")
                                          for b in ("static", "xyz", "halfsphere", "rpy"))
    defaults = {k: p.default for k, p in inspect.signature(TumDynamicScenes).parameters.items()}
    assert (defaults["start"], defaults["num_frames"], defaults["stride"]) == (0, 90, 3)  # MonST3R's [::3][:90]
    assert defaults["intrinsics"] == (535.4, 539.2, 320.1, 247.6) and defaults["max_difference"] == 0.02
    fr1 = "rgbd_dataset_freiburg1_xyz"
    _write_tum(tmp_path / fr1, _tum_K(), images=False)
    with pytest.raises(ValueError, match=r"freiburg1_xyz.*not a Freiburg 3 recording"):
        TumDynamicScenes(tmp_path, sequences=[fr1], num_frames=3, stride=1)
    with pytest.raises(FileNotFoundError, match=r"image file not found: .*freiburg1_xyz/rgb/1000\.000000\.png"):
        TumDynamicScenes(tmp_path, sequences=[fr1], num_frames=3, stride=1, intrinsics=(517.3, 516.5, 318.6, 255.3))
    with pytest.raises(FileNotFoundError, match=r"sequence folder not found: .*freiburg3_sitting_static"):
        TumDynamicScenes(tmp_path)
    folder = _write_tum(tmp_path / TUM_SEQ, _tum_K())
    depth_png = folder / (folder / "depth.txt").read_text().splitlines()[1].split()[1]
    cv2.imwrite(str(depth_png), np.zeros((H, W), np.uint8))
    data = TumDynamicScenes(tmp_path, sequences=[TUM_SEQ], num_frames=3, stride=1, out_hw=(H, W))
    with pytest.raises(ValueError, match=r"1000\.004000\.png: expected a single-channel 16-bit depth PNG"):
        data[0]
    truth = folder / "groundtruth.txt"
    lines = truth.read_text().splitlines()
    lines[1] = " ".join(lines[1].split()[:-1] + ["2.0"])  # frame 0's true pose, qw = 2
    truth.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"groundtruth\.txt:\d+: quaternion .* has norm"):
        TumDynamicScenes(tmp_path, sequences=[TUM_SEQ], num_frames=3, stride=1)


def test_bonn_nearest_rotation_of_the_non_rigid_marker_transform():
    R = cv2.Rodrigues(np.array([0.3, -1.2, 0.7]))[0]
    out = nearest_rotation(1.059 * R)
    assert np.abs(out - R).max() < 1e-12
    assert np.abs(out @ out.T - np.eye(3)).max() < 1e-12 and np.linalg.det(out) == pytest.approx(1.0, abs=1e-12)
    # The published T_m is 1.0593 x a rotation: the rigid one used is orthonormal and keeps its translation.
    assert np.linalg.svd(BONN_T_M[:3, :3])[1] == pytest.approx([1.0593] * 3, abs=2e-4)
    rigid = BONN_T_M_RIGID[:3, :3]
    assert np.abs(rigid @ rigid.T - np.eye(3)).max() < 1e-12 and np.linalg.det(rigid) == pytest.approx(1.0)
    assert np.abs(rigid - BONN_T_M[:3, :3] / 1.0593).max() < 1e-4
    assert np.array_equal(BONN_T_M_RIGID[:3, 3], BONN_T_M[:3, 3])
    with pytest.raises(ValueError, match="not a scaled rotation"):
        nearest_rotation(np.diag([1.0, 1.0, -1.0]))
    # T_ROS^-1 T_0 T_ROS T_m: the identity marker pose leaves the camera at T_ROS^-1 T_ROS T_m = T_m (rigid).
    assert np.allclose(bonn_camera_pose(np.eye(4)), BONN_T_M_RIGID)
    assert np.allclose(BONN_T_ROS @ BONN_T_ROS, np.eye(4))


def _marker_of(T_camera):
    """The marker pose whose camera is ``T_camera``: inverts ``T_ROS^-1 T_0 T_ROS T_m``."""
    return BONN_T_ROS @ T_camera @ np.linalg.inv(BONN_T_M_RIGID) @ np.linalg.inv(BONN_T_ROS)


def _bonn_K():
    fx, fy, cx, cy = BONN_INTRINSICS
    return _K(fx, fy, cx, cy)


def test_bonn_known_point_lands_on_its_pixel(tmp_path):
    seq = BONN_SEQUENCES[0]
    _write_tum(tmp_path / seq, _bonn_K(), marker=_marker_of)
    data = BonnScenes(tmp_path, sequences=[seq], start=0, num_frames=3, out_hw=(H, W), centre_principal_point=False)
    _check_point(data[0], K_used=_bonn_K())
    # Undistortion is off by default (as the community evaluates); with zero distortion it changes nothing.
    flat = BonnScenes(tmp_path, sequences=[seq], start=0, num_frames=3, out_hw=(H, W), centre_principal_point=False,
                      undistort=True, distortion=(0, 0, 0, 0, 0))[0]
    assert torch.allclose(flat["depth"], data[0]["depth"])
    assert torch.allclose(flat["images"], data[0]["images"], atol=1e-4)


def test_bonn_undistort_moves_depth_where_opencv_says(tmp_path):
    seq = BONN_SEQUENCES[0]
    K = _K()  # the principal point inside the tiny image
    _write_tum(tmp_path / seq, K, marker=_marker_of)
    distortion = (3.0, 0.0, 0.0, 0.0, 0.0)  # strong, so the patch moves by pixels on a 42 px wide image
    out = BonnScenes(tmp_path, sequences=[seq], start=0, num_frames=3, out_hw=(H, W), centre_principal_point=False,
                     intrinsics=(K[0, 0], K[1, 1], K[0, 2], K[1, 2]), undistort=True, distortion=distortion)[0]
    u, v = PIXELS[1]  # the patch centre in the distorted image; where is it undistorted?
    target = cv2.undistortPoints(np.array([[[u, v]]], np.float64), K, np.array(distortion), P=K)[0, 0]
    tu, tv = np.round(target).astype(int)
    assert (tu, tv) != (u, v) and out["depth"][1, tv, tu] == pytest.approx(DEPTHS[1], abs=1e-5)


def test_bonn_default_window_and_missing_matches(tmp_path):
    assert BONN_SEQUENCES == ("rgbd_bonn_balloon2", "rgbd_bonn_crowd2", "rgbd_bonn_crowd3",
                              "rgbd_bonn_person_tracking2", "rgbd_bonn_synchronous")
    defaults = {k: p.default for k, p in inspect.signature(BonnScenes).parameters.items()}
    assert (defaults["start"], defaults["num_frames"], defaults["stride"]) == (30, 110, 1)  # rgb[30:140]
    assert defaults["distortion"] == BONN_DISTORTION and defaults["undistort"] is False
    seq = BONN_SEQUENCES[1]
    _write_tum(tmp_path / seq, _bonn_K(), num=140, marker=_marker_of, images=False)
    for s in range(30, 140):  # only the window's files must exist
        rgb = (tmp_path / seq / "rgb" / f"{1000.0 + s / 30:.6f}.png")
        rgb.write_bytes(b"")
        (tmp_path / seq / "depth" / f"{1000.0 + s / 30 + 0.004:.6f}.png").write_bytes(b"")
    data = BonnScenes(tmp_path, sequences=[seq])
    assert data.items == [(0, list(range(30, 140)))]
    _write_tum(tmp_path / "short", _bonn_K(), num=139, marker=_marker_of, images=False)
    with pytest.raises(ValueError, match=r"Bonn sequence short \(rgb frames\): the window start=30, num_frames=110, "
                                         r"stride=1 needs 140 frames, the sequence has 139"):
        BonnScenes(tmp_path, sequences=["short"])
    _write_tum(tmp_path / "gaps", _bonn_K(), num=5, marker=_marker_of, skip_pose=(2,), skip_depth=(3,))
    with pytest.raises(ValueError, match=r"gaps/rgb\.txt:4 .*no ground-truth pose within 0\.02 s"):
        BonnScenes(tmp_path, sequences=["gaps"], start=0, num_frames=3)
    with pytest.raises(ValueError, match=r"gaps/rgb\.txt:5 .*no depth image within 0\.02 s"):
        BonnScenes(tmp_path, sequences=["gaps"], start=3, num_frames=1)
    out = BonnScenes(tmp_path, sequences=["gaps"], start=3, num_frames=1, missing_depth="invalid", out_hw=(H, W),
                     centre_principal_point=False)[0]
    assert out["frame_indices"].tolist() == [3] and not out["valid"].any()


# --------------------------------------------------------------------------------------------------------------
# Presets
# --------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["sintel", "bonn", "tum-dynamic"])
def test_presets_name_their_usage_and_fit_their_loader(name):
    path = REPO / "configs" / "data" / f"{name}.yaml"
    lines = path.read_text().splitlines()
    assert lines[0].startswith(f"# vggt-ft test dynamic configs/data/{name}.yaml --data.root ") \
        and lines[0].endswith("--ckpt_path CKPT")
    fits = [line for line in lines if line.lstrip("# ").split()[:3] == ["vggt-ft", "fit", "dynamic"]]
    assert fits and f"configs/data/{name}.yaml" in fits[0]
    test = yaml.safe_load(path.read_text())["data"]["init_args"]["test"]
    module, _, cls = test["class_path"].rpartition(".")
    loader = getattr(importlib.import_module(module), cls)
    inspect.signature(loader).bind(**test["init_args"])  # every key is an argument of the loader
