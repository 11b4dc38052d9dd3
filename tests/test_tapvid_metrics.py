"""TAP-Vid metrics on hand-worked cases, in TAP-Vid's layout and through the torchmetrics wrapper."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vggt_ft.tasks.tracking.metrics import TapVidMetrics, compute_tapvid_metrics

# One video, N=2 tracks, T=4 frames (TAP-Vid layout [B, N, T]).
# Track 0: queried at t=0, visible everywhere at (10, 10); predicted visible everywhere, exact at t=1, 3 px off
#   at t=2, 20 px off at t=3.
# Track 1: queried at t=2, visible at t=0 and t=2 only (never visible after its query); predicted visible (and
#   exact) at t=0 and t=3, occluded at t=1.
# "first" evaluates track 0 at t=1,2,3 and track 1 at t=3; "strided" track 0 at t=1,2,3, track 1 at t=0,1,3.


def _case():
    gt_tracks = np.full((1, 2, 4, 2), 10.0)
    pred_tracks = gt_tracks.copy()
    pred_tracks[0, 0, 2, 0] += 3.0
    pred_tracks[0, 0, 3, 0] += 20.0
    gt_occluded = np.array([[[False, False, False, False], [False, True, False, True]]])
    pred_occluded = np.array([[[False, False, False, False], [False, True, False, False]]])
    query_points = np.array([[[0, 10.0, 10.0], [2, 10.0, 10.0]]])  # (t, y, x)
    return query_points, gt_occluded, gt_tracks, pred_occluded, pred_tracks


# Hand-computed. first: visible evaluated points = track 0 at t=1,2,3; distances 0, 3, 20; track 1's t=3 is a
# false positive (occluded in gt, predicted visible).
#   within: d=1,2 -> 1/3; d=4,8,16 -> 2/3.  Jaccard: d=1,2 -> 1 / (3 + 3); d=4,8,16 -> 2 / (3 + 2).
#   OA: 3 of 4 evaluated entries.
FIRST = {
    "occlusion_accuracy": 3 / 4,
    "pts_within_1": 1 / 3, "pts_within_2": 1 / 3, "pts_within_4": 2 / 3, "pts_within_8": 2 / 3,
    "pts_within_16": 2 / 3,
    "jaccard_1": 1 / 6, "jaccard_2": 1 / 6, "jaccard_4": 2 / 5, "jaccard_8": 2 / 5, "jaccard_16": 2 / 5,
    "average_pts_within_thresh": 8 / 15, "average_jaccard": 23 / 75,
}
# strided adds track 1 at t=0 (visible, exact, predicted visible: a true positive) and t=1 (occluded, predicted
# occluded: only occlusion accuracy).
#   within: d=1,2 -> 2/4; d=4,8,16 -> 3/4.  Jaccard: d=1,2 -> 2 / (4 + 3); d=4,8,16 -> 3 / (4 + 2).  OA: 5/6.
STRIDED = {
    "occlusion_accuracy": 5 / 6,
    "pts_within_1": 2 / 4, "pts_within_2": 2 / 4, "pts_within_4": 3 / 4, "pts_within_8": 3 / 4,
    "pts_within_16": 3 / 4,
    "jaccard_1": 2 / 7, "jaccard_2": 2 / 7, "jaccard_4": 1 / 2, "jaccard_8": 1 / 2, "jaccard_16": 1 / 2,
    "average_pts_within_thresh": 0.65, "average_jaccard": 29 / 70,
}


@pytest.mark.parametrize("mode,expected", [("first", FIRST), ("strided", STRIDED)])
def test_hand_worked_case(mode, expected):
    out = compute_tapvid_metrics(*_case(), query_mode=mode)
    assert sorted(out) == sorted(expected)
    for key, value in expected.items():
        assert out[key].shape == (1,)
        np.testing.assert_allclose(out[key][0], value, rtol=0, atol=1e-12, err_msg=key)


@pytest.mark.parametrize("mode", ["first", "strided"])
def test_perfect_prediction(mode):
    q, gt_occ, gt_tracks, _, _ = _case()
    out = compute_tapvid_metrics(q, gt_occ, gt_tracks, gt_occ, gt_tracks + 0.5, query_mode=mode)
    for key, value in out.items():
        assert value[0] == pytest.approx(1.0), key


def test_per_video_arrays_and_trackwise():
    q, gt_occ, gt_tracks, pred_occ, pred_tracks = (np.concatenate([a, a]) for a in _case())
    pred_tracks[1], pred_occ[1] = gt_tracks[1], gt_occ[1]  # video 1 perfect
    out = compute_tapvid_metrics(q, gt_occ, gt_tracks, pred_occ, pred_tracks, "first")
    np.testing.assert_allclose(out["average_jaccard"], [23 / 75, 1.0])
    per_track = compute_tapvid_metrics(q, gt_occ, gt_tracks, pred_occ, pred_tracks, "first",
                                       get_trackwise_metrics=True)
    assert per_track["occlusion_accuracy"].shape == (2, 2)
    np.testing.assert_allclose(per_track["occlusion_accuracy"][0], [1.0, 0.0])  # track 1: its only frame wrong
    assert np.isnan(per_track["pts_within_1"][0, 1])  # track 1 has no visible evaluated frame


def test_threshold_is_strict():
    q = np.zeros((1, 1, 3))
    occ = np.zeros((1, 1, 2), dtype=bool)
    gt = np.zeros((1, 1, 2, 2))
    pred = gt.copy()
    pred[0, 0, 1] = [1.0, 0.0]  # exactly 1 px: not within 1, within 2
    out = compute_tapvid_metrics(q, occ, gt, occ, pred, "first")
    assert out["pts_within_1"][0] == 0.0 and out["pts_within_2"][0] == 1.0


def test_first_mode_excludes_the_query_frame_and_earlier():
    # A wrong prediction on and before the query frame does not count in "first", it does in "strided".
    q = np.array([[[1, 0.0, 0.0]]])
    occ = np.zeros((1, 1, 3), dtype=bool)
    gt = np.zeros((1, 1, 3, 2))
    pred = gt.copy()
    pred[0, 0, 0] = [50.0, 0.0]
    pred[0, 0, 1] = [50.0, 0.0]
    assert compute_tapvid_metrics(q, occ, gt, occ, pred, "first")["average_jaccard"][0] == 1.0
    # strided: t=0 wrong (a false positive and a missed point), t=2 right -> 1 / (2 + 1) at every threshold.
    assert compute_tapvid_metrics(q, occ, gt, occ, pred, "strided")["average_jaccard"][0] == pytest.approx(1 / 3)


def test_bad_inputs():
    q, gt_occ, gt_tracks, pred_occ, pred_tracks = _case()
    with pytest.raises(ValueError, match="query_mode"):
        compute_tapvid_metrics(q, gt_occ, gt_tracks, pred_occ, pred_tracks, "middle")
    with pytest.raises(ValueError, match="pred_tracks"):
        compute_tapvid_metrics(q, gt_occ, gt_tracks, pred_occ, pred_tracks[:, :, :3], "first")


def _to_toolkit(q, gt_occ, gt_tracks, pred_occ, pred_tracks, scale):
    """TAP-Vid layout -> toolkit layout ([B, T, N], queries (t, x, y)) at ``scale`` x the 256 grid."""
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a))  # noqa: E731
    queries = t(q[..., [0, 2, 1]] * np.array([1.0, scale, scale])).float()
    return (queries, t(gt_tracks.transpose(0, 2, 1, 3) * scale).float(), t(~gt_occ.transpose(0, 2, 1)),
            t(pred_tracks.transpose(0, 2, 1, 3) * scale).float(), t(~pred_occ.transpose(0, 2, 1)))


@pytest.mark.parametrize("mode,expected", [("first", FIRST), ("strided", STRIDED)])
def test_torchmetrics_wrapper_rescales_and_averages_videos(mode, expected):
    case = _case()
    metric = TapVidMetrics(query_mode=mode, image_size=(512, 512))
    queries, gt, gt_vis, pred, pred_vis = _to_toolkit(*case, scale=2.0)  # 512x512 pixels: 6 px and 40 px errors
    metric.update(queries, gt, gt_vis, pred, pred_vis.float() * 0.9 + 0.05)  # probabilities 0.95 / 0.05 (> 0.9)
    metric.update(queries, gt, gt_vis, gt, gt_vis)  # a perfect second video
    out = metric.compute()
    for key, value in expected.items():
        assert out[key].item() == pytest.approx((value + 1.0) / 2, abs=1e-9), key
    assert out["AJ"] == out["average_jaccard"]
    assert out["delta_avg"] == out["average_pts_within_thresh"]
    assert out["OA"] == out["occlusion_accuracy"]


def test_torchmetrics_wrapper_per_call_size_and_empty_video():
    metric = TapVidMetrics("first")
    queries, gt, gt_vis, pred, pred_vis = _to_toolkit(*_case(), scale=0.5)  # a 128x128 grid
    metric.update(queries, gt, gt_vis, pred, pred_vis, image_size=(128, 128))
    # A video with nothing visible: Jaccard 0 (all its predicted-visible points are false positives),
    # <delta NaN (no visible point) and left out of that mean.
    metric.update(queries, gt, torch.zeros_like(gt_vis), pred, pred_vis, image_size=(128, 128))
    out = metric.compute()
    assert out["AJ"].item() == pytest.approx(23 / 75 / 2)
    assert out["delta_avg"].item() == pytest.approx(8 / 15)
    with pytest.raises(ValueError, match="gt_visible"):
        metric.update(queries, gt, gt_vis[:, :2], pred, pred_vis)
    metric.reset()
    with pytest.warns(UserWarning, match="before the ``update``"):
        assert torch.isnan(metric.compute()["AJ"])


def test_visibility_threshold_defaults_to_cotracker2s_0_9():
    # CoTracker2's TAP-Vid evaluator (co-tracker, cotracker2v1_release, evaluation/core/evaluator.py) counts a
    # point visible where p > 0.9: a 0.7 is occluded by default, visible at threshold 0.5.
    case = _case()
    queries, gt, gt_vis, pred, pred_vis = _to_toolkit(*case, scale=1.0)
    probs = torch.where(pred_vis, torch.tensor(0.7), torch.tensor(0.05))
    default = TapVidMetrics("first")
    assert default.visibility_threshold == 0.9
    default.update(queries, gt, gt_vis, pred, probs)
    everything_occluded = compute_tapvid_metrics(case[0], case[1], case[2], np.ones_like(case[3]), case[4], "first")
    out = default.compute()
    assert out["OA"].item() == pytest.approx(everything_occluded["occlusion_accuracy"][0])
    assert out["AJ"].item() == 0.0  # no predicted-visible point: no true positive
    half = TapVidMetrics("first", visibility_threshold=0.5)
    half.update(queries, gt, gt_vis, pred, probs)
    assert half.compute()["AJ"].item() == pytest.approx(FIRST["average_jaccard"])
    # Exactly at the threshold is not visible (strictly above, as the evaluator's ``>``).
    at = TapVidMetrics("first", visibility_threshold=0.7)
    at.update(queries, gt, gt_vis, pred, probs)
    assert at.compute()["AJ"].item() == 0.0
    for bad in (1.0, -0.1):
        with pytest.raises(ValueError, match="visibility_threshold"):
            TapVidMetrics("first", visibility_threshold=bad)
