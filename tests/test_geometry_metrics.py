"""Geometry task metrics: pose AUC / RRA / RTA, depth AbsRel / delta, point-map Chamfer after Umeyama."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from vggt_ft.supervision.metrics import (
    CameraPoseAUC,
    DepthMetrics,
    PointMapMetrics,
    nearest_neighbor_distances,
    relative_pose_errors,
    umeyama_alignment,
)


def _rot(axis_angle) -> torch.Tensor:
    return axis_angle_to_rotation_matrix(torch.as_tensor(axis_angle, dtype=torch.float32).reshape(-1, 3))


def _random_cameras(b: int, s: int) -> torch.Tensor:
    rot = _rot(0.5 * torch.randn(b * s, 3)).reshape(b, s, 3, 3)
    return torch.cat([rot, torch.randn(b, s, 3, 1)], dim=-1)


def _two_cameras(rot1=torch.eye(3), t1=(1.0, 0.0, 0.0)) -> torch.Tensor:
    """Frame 0 at the identity, frame 1 ``[rot1 | t1]``: ``[1, 2, 3, 4]``."""
    first = torch.eye(3, 4)
    second = torch.cat([rot1, torch.tensor(t1)[:, None]], dim=-1)
    return torch.stack([first, second])[None]


# ---------------------------------------------------------------------------------------------------------------
# pose
def test_identical_cameras_give_auc_one():
    cams = _random_cameras(2, 5)
    metric = CameraPoseAUC(thresholds=(5, 30))
    metric.update(cams, cams)
    out = metric.compute()
    for key in ("auc@5", "auc@30", "rra@30", "rta@30", "rra@5", "rta@5"):
        assert out[key].item() == pytest.approx(1.0), key
    assert metric.pairs.item() == 2 * 10


def test_known_rotation_error():
    gt = _two_cameras()
    angle = math.radians(10.5)
    rx = _rot([angle, 0.0, 0.0])[0]
    # Rotating camera 1's frame about x (its translation is along x, so it stays): 10.5 degrees of rotation
    # error and none in the translation direction.
    pred = gt.clone()
    pred[0, 1] = rx @ gt[0, 1]
    rra, rta = relative_pose_errors(pred, gt)
    assert rra.item() == pytest.approx(10.5, abs=1e-6)
    assert rta.item() == pytest.approx(0.0, abs=1e-5)
    metric = CameraPoseAUC(thresholds=(10, 30))
    metric.update(pred, gt)
    out = metric.compute()
    # Error 10.5: below every integer threshold t >= 11, i.e. 20 of the 30.
    assert out["auc@30"].item() == pytest.approx(20 / 30)
    assert out["auc@10"].item() == 0.0 and out["rra@10"].item() == 0.0 and out["rta@10"].item() == 1.0
    assert out["rra@30"].item() == 1.0


def test_translation_direction_errors():
    gt = _two_cameras(t1=(1.0, 0.0, 0.0))
    flipped = _two_cameras(t1=(-2.0, 0.0, 0.0))  # opposite direction, other length
    rra, rta = relative_pose_errors(flipped, gt)
    assert rra.item() == pytest.approx(0.0, abs=1e-6)
    assert rta.item() == pytest.approx(0.0, abs=1e-5)  # the reference folds the sign away
    _, rta_signed = relative_pose_errors(flipped, gt, translation_sign_ambiguity=False)
    assert rta_signed.item() == pytest.approx(180.0, abs=1e-4)

    perpendicular = _two_cameras(t1=(0.0, 0.0, 3.0))
    _, rta = relative_pose_errors(perpendicular, gt)
    assert rta.item() == pytest.approx(90.0, abs=1e-5)
    tilted = _two_cameras(t1=(math.cos(0.3), math.sin(0.3), 0.0))
    _, rta = relative_pose_errors(tilted, gt)
    assert rta.item() == pytest.approx(math.degrees(0.3), abs=1e-4)

    metric = CameraPoseAUC()
    metric.update(perpendicular, gt)
    out = metric.compute()
    assert out["auc@30"].item() == 0.0 and out["rta@30"].item() == 0.0 and out["rra@30"].item() == 1.0


def test_errors_do_not_depend_on_the_world_frame_or_scale():
    gt = _random_cameras(1, 4)
    pred = gt.clone()
    pred[..., 3] += 0.1 * torch.randn(1, 4, 3)
    # Re-express the prediction in another world frame at another scale: E -> [R T^T | s t - R T^T c].
    rot, shift, scale = _rot([0.3, 0.2, -0.5])[0], torch.tensor([1.0, 2.0, 3.0]), 4.0
    r, t = pred[..., :3], pred[..., 3]
    moved = torch.cat([r @ rot.T, (scale * t - (r @ rot.T @ shift))[..., None]], dim=-1)
    for a, b in zip(relative_pose_errors(pred, gt), relative_pose_errors(moved, gt)):
        torch.testing.assert_close(a, b, atol=1e-3, rtol=1e-4)


def test_rotation_error_matches_the_trace_formula():
    gt, pred = _random_cameras(3, 4), _random_cameras(3, 4)
    rra, _ = relative_pose_errors(pred, gt)
    i, j = torch.combinations(torch.arange(4), 2).unbind(-1)
    g = gt[..., :3].double()
    p = pred[..., :3].double()
    rel_g = g[:, i] @ g[:, j].transpose(-1, -2)
    rel_p = p[:, i] @ p[:, j].transpose(-1, -2)
    trace = (rel_g.transpose(-1, -2) @ rel_p).diagonal(dim1=-2, dim2=-1).sum(-1)
    expected = torch.rad2deg(torch.acos(((trace - 1) / 2).clamp(-1, 1)))
    torch.testing.assert_close(rra, expected, atol=1e-3, rtol=1e-4)


def test_auc_follows_the_numpy_histogram_definition():
    gt = _random_cameras(4, 6)
    pred = gt.clone()
    pred[..., :3] = _rot(0.4 * torch.randn(24, 3)).reshape(4, 6, 3, 3) @ gt[..., :3]
    pred[..., 3] += 0.5 * torch.randn(4, 6, 3)
    rra, rta = relative_pose_errors(pred, gt)
    errors = torch.maximum(rra, rta).reshape(-1).numpy()
    metric = CameraPoseAUC(thresholds=(10, 30))
    metric.update(pred, gt)
    out = metric.compute()
    for T in (10, 30):
        histogram, _ = np.histogram(errors, bins=np.arange(T + 1))
        expected = np.mean(np.cumsum(histogram / errors.size))
        assert out[f"auc@{T}"].item() == pytest.approx(expected, abs=1e-6)
        assert out[f"rra@{T}"].item() == pytest.approx(float((rra < T).float().mean()))


def test_pose_metric_merges_updates():
    gt, pred = _random_cameras(4, 5), _random_cameras(4, 5)
    once, twice = CameraPoseAUC(thresholds=(5, 15, 30)), CameraPoseAUC(thresholds=(5, 15, 30))
    once.update(pred, gt)
    twice.update(pred[:1], gt[:1])
    twice.update(pred[1:], gt[1:])
    for key, value in once.compute().items():
        torch.testing.assert_close(twice.compute()[key], value, msg=key)


# ---------------------------------------------------------------------------------------------------------------
# depth
def test_depth_metrics_known_arrays():
    gt = torch.tensor([1.0, 1.0, 1.0, 1.0, 5.0, 7.0]).reshape(1, 1, 2, 3)
    pred = torch.tensor([1.0, 1.0, 1.0, 2.0, -3.0, 0.0]).reshape(1, 1, 2, 3)
    valid = torch.tensor([True, True, True, True, False, True]).reshape(1, 1, 2, 3)  # pred 0 -> not counted
    raw = DepthMetrics(align="none")
    raw.update(pred, gt, valid)
    out = raw.compute()
    assert out["abs_rel"].item() == pytest.approx(0.25)  # |2 - 1| / 1 on one of four pixels
    assert out["delta_1.25"].item() == pytest.approx(0.75)

    # Median alignment removes a global scale per frame; the medians average the two middle values.
    gt2 = torch.tensor([1.0, 2.0, 4.0, 8.0]).reshape(1, 1, 2, 2)
    both = torch.stack([gt2[0, 0], gt2[0, 0]])[None]  # [1, 2, 2, 2]: two frames
    scaled = torch.stack([3.0 * gt2[0, 0], 0.5 * gt2[0, 0]])[None]
    ones = torch.ones_like(both, dtype=torch.bool)
    aligned = DepthMetrics()
    aligned.update(scaled[..., None], both, ones)  # a trailing channel is accepted
    out = aligned.compute()
    assert out["abs_rel"].item() == pytest.approx(0.0, abs=1e-6)
    assert out["delta_1.25"].item() == 1.0
    # Even count: medians 3 (GT) and 1.5 (pred [1, 1, 2, 4]): scale 2, pred -> [2, 2, 4, 8] vs [1, 2, 4, 8].
    skew = DepthMetrics()
    skew.update(torch.tensor([1.0, 1.0, 2.0, 4.0]).reshape(1, 1, 2, 2), gt2, torch.ones(1, 1, 2, 2, dtype=torch.bool))
    out = skew.compute()
    assert out["abs_rel"].item() == pytest.approx(0.25)
    assert out["delta_1.25"].item() == pytest.approx(0.75)


def test_depth_metrics_merge_updates():
    gt = torch.rand(3, 2, 5, 5) + 0.5
    pred = gt * (1 + 0.2 * torch.randn_like(gt)).abs()
    valid = torch.rand(3, 2, 5, 5) > 0.2
    once, twice = DepthMetrics(), DepthMetrics()
    once.update(pred, gt, valid)
    twice.update(pred[:2], gt[:2], valid[:2])
    twice.update(pred[2:], gt[2:], valid[2:])
    for key, value in once.compute().items():
        torch.testing.assert_close(twice.compute()[key], value, msg=key)


# ---------------------------------------------------------------------------------------------------------------
# point maps
def test_umeyama_recovers_a_similarity():
    src = torch.randn(50, 3, dtype=torch.float64)
    rot = _rot([0.7, -1.2, 0.4])[0].double()
    scale, shift = 2.7, torch.tensor([0.5, -3.0, 1.5], dtype=torch.float64)
    dst = scale * src @ rot.T + shift
    s, R, t = umeyama_alignment(src, dst)
    torch.testing.assert_close(s, torch.tensor(scale, dtype=torch.float64))
    torch.testing.assert_close(R, rot)
    torch.testing.assert_close(t, shift)
    s, R, t = umeyama_alignment(src, src @ rot.T + shift, with_scale=False)
    assert s.item() == 1.0
    torch.testing.assert_close(R, rot)
    # A mirrored target still yields a proper rotation.
    _, R, _ = umeyama_alignment(src, src * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64))
    assert torch.linalg.det(R).item() == pytest.approx(1.0)
    with pytest.raises(ValueError, match="at least 3"):
        umeyama_alignment(src[:2], dst[:2])


def test_nearest_neighbor_distances_chunked():
    query, reference = torch.randn(37, 3), torch.randn(23, 3)
    expected = torch.cdist(query, reference).min(dim=1).values
    torch.testing.assert_close(nearest_neighbor_distances(query, reference, chunk_size=5), expected)


def _grid_points(b: int = 1, s: int = 2, h: int = 4, w: int = 5) -> torch.Tensor:
    """Points on a unit-spaced 3D grid (distinct per frame), ``[b, s, h, w, 3]``."""
    zs, ys, xs = torch.meshgrid(torch.arange(float(s)), torch.arange(float(h)), torch.arange(float(w)), indexing="ij")
    grid = torch.stack([xs, ys, zs], dim=-1)
    return grid[None].expand(b, -1, -1, -1, -1).clone()


def test_point_metrics_zero_after_alignment_and_known_offset():
    gt = _grid_points()
    valid = torch.ones(gt.shape[:-1], dtype=torch.bool)
    rot = _rot([0.2, 0.5, -0.3])[0]
    pred = 0.3 * gt @ rot.T + torch.tensor([1.0, 2.0, 3.0])
    metric = PointMapMetrics()
    metric.update(pred, gt, valid)
    for key, value in metric.compute().items():
        assert value.item() == pytest.approx(0.0, abs=1e-4), key

    # Without alignment, an offset of 0.1 (less than half the grid spacing) is the distance both ways.
    offset = PointMapMetrics(align=False)
    offset.update(gt + torch.tensor([0.1, 0.0, 0.0]), gt, valid)
    for key, value in offset.compute().items():
        assert value.item() == pytest.approx(0.1, abs=1e-5), key

    # Invalid pixels are ignored: corrupt them and nothing changes.
    partial = valid.clone()
    partial[0, 1, 0] = False
    corrupted = pred.clone()
    corrupted[~partial] = 1e3
    check = PointMapMetrics()
    check.update(corrupted, gt, partial)
    assert check.compute()["overall"].item() == pytest.approx(0.0, abs=1e-4)


def test_point_metrics_subsampling_and_merge():
    gt = torch.randn(3, 2, 6, 6, 3)
    pred = gt + 0.05 * torch.randn_like(gt)
    valid = torch.rand(3, 2, 6, 6) > 0.1
    once, twice = PointMapMetrics(max_points=40, seed=3), PointMapMetrics(max_points=40, seed=3)
    once.update(pred, gt, valid)
    twice.update(pred[:1], gt[:1], valid[:1])
    twice.update(pred[1:], gt[1:], valid[1:])
    for key, value in once.compute().items():
        torch.testing.assert_close(twice.compute()[key], value, msg=key)
    again = PointMapMetrics(max_points=40, seed=3)
    again.update(pred, gt, valid)
    torch.testing.assert_close(again.compute()["overall"], once.compute()["overall"])
    full = PointMapMetrics(max_points=None)
    full.update(pred, gt, valid)
    assert full.compute()["overall"].item() > 0
