"""CoTracker2's tracking losses against hand-computed values."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from vggt_ft.tasks.tracking.losses import (
    balanced_bce,
    correspondence_loss,
    cotracker2_losses,
    query_frame_mask,
    sequence_loss,
    sliding_windows,
)


def _seq_case():
    gt = torch.zeros(1, 2, 2, 2)  # B=1, T=2, N=2
    valid = torch.tensor([[[True, False], [True, True]]])  # 3 supervised entries
    pred0 = torch.zeros_like(gt)
    pred0[..., 0] = 2.0  # mean |err| over x/y = 1 everywhere
    pred1 = torch.tensor([[[[0.0, 0.6], [100.0, 100.0]], [[0.3, 0.3], [0.6, 0.0]]]])  # 0.3 where valid
    return [pred0, pred1], gt, valid


def test_sequence_loss_hand_computed():
    preds, gt, valid = _seq_case()
    # iteration weights 0.8 ** 1 and 0.8 ** 0; masked means 1.0 and 0.3; / 2 iterations; / N = 2 tracks.
    expected = (0.8 * 1.0 + 1.0 * 0.3) / 2 / 2
    assert sequence_loss(preds, gt, valid).item() == pytest.approx(expected, rel=1e-5)
    assert sequence_loss(preds, gt, valid, divide_by_num_tracks=False).item() == pytest.approx(2 * expected, rel=1e-5)
    assert sequence_loss(preds, gt, valid, gamma=0.5).item() == pytest.approx((0.5 + 0.3) / 4, rel=1e-5)


def test_sequence_loss_ignores_masked_entries_and_has_gradients():
    preds, gt, valid = _seq_case()
    preds = [p.clone().requires_grad_(True) for p in preds]
    sequence_loss(preds, gt, valid).backward()
    assert preds[1].grad[0, 0, 1].abs().sum() == 0  # the masked (100, 100) entry
    assert preds[1].grad[0, 1, 1].abs().sum() > 0
    assert sequence_loss(preds, gt, torch.zeros_like(valid)).item() == 0.0  # nothing supervised: 0, not NaN


def test_sequence_loss_errors():
    preds, gt, valid = _seq_case()
    with pytest.raises(ValueError, match="empty"):
        sequence_loss([], gt, valid)
    with pytest.raises(ValueError, match=r"pred_list\[1\]"):
        sequence_loss([preds[0], preds[1][:, :1]], gt, valid)
    with pytest.raises(ValueError, match="valid"):
        sequence_loss(preds, gt, valid[:, :1])


def test_balanced_bce_from_logits_hand_computed():
    logits = torch.tensor([[[0.0, 2.0, -1.0, 5.0]]])
    gt = torch.tensor([[[1.0, 1.0, 0.0, 0.5]]])  # 0.5: neither positive nor negative, ignored
    valid = torch.ones(1, 1, 4)
    pos = (math.log(2.0) + math.log(1 + math.exp(-2.0))) / 2
    neg = math.log(1 + math.exp(-1.0))
    assert balanced_bce(logits, gt, valid).item() == pytest.approx((pos + neg) / 4, rel=1e-5)
    # The same as torch's BCE-with-logits, balanced.
    ref = F.binary_cross_entropy_with_logits(logits, (gt > 0.5).float(), reduction="none")
    ref = ref[gt > 0.95].mean() + ref[gt < 0.05].mean()
    assert balanced_bce(logits, gt, valid, divide_by_num_tracks=False).item() == pytest.approx(ref.item(), rel=1e-5)


def test_balanced_bce_probabilities_and_mask():
    probs = torch.tensor([[[0.5, 0.9, 0.2, 0.7]]])
    gt = torch.tensor([[[True, True, False, False]]])
    valid = torch.tensor([[[True, True, True, False]]])  # the last negative is not supervised
    expected = ((math.log(2.0) - math.log(0.9)) / 2 - math.log(0.8)) / 4
    assert balanced_bce(probs, gt, valid, from_logits=False).item() == pytest.approx(expected, rel=1e-5)
    # CoTracker2 feeds probabilities through the logit formula: softplus(-label * p).
    v2 = ((F.softplus(torch.tensor(-0.5)) + F.softplus(torch.tensor(-0.9))) / 2 + F.softplus(torch.tensor(0.2))) / 4
    assert balanced_bce(probs, gt, valid, from_logits=True).item() == pytest.approx(v2.item(), rel=1e-5)


def test_query_frame_mask_includes_the_query_frame():
    mask = query_frame_mask(torch.tensor([[0.0, 2.0]]), 3)
    assert mask.tolist() == [[[True, False], [True, False], [True, True]]]


def test_sliding_windows_as_cotracker2_trains():
    assert [(w.start, w.stop) for w in sliding_windows(24, 8)] == [(0, 8), (4, 12), (8, 16), (12, 20), (16, 24)]
    assert [(w.start, w.stop) for w in sliding_windows(8, 8)] == [(0, 8)]
    assert [(w.start, w.stop) for w in sliding_windows(10, 8)] == [(0, 8), (4, 10)]


def test_cotracker2_losses_sum_windows_with_the_query_mask():
    g = torch.Generator().manual_seed(0)
    B, T, N, S = 2, 6, 3, 4
    gt = torch.rand(B, T, N, 2, generator=g) * 50
    vis = torch.rand(B, T, N, generator=g) > 0.5
    valid = torch.ones(B, T, N, dtype=torch.bool)
    valid[1, :, 2] = False
    q = torch.tensor([[0, 1, 3], [2, 0, 0]])
    windows = sliding_windows(T, S)  # [0:4], [2:6]
    coords = [[torch.rand(B, w.stop - w.start, N, 2, generator=g) * 50 for _ in range(3)] for w in windows]
    logits = [torch.randn(B, w.stop - w.start, N, generator=g) for w in windows]
    out = cotracker2_losses(coords, logits, gt, vis, valid, q, window_len=S)

    mask = valid & (torch.arange(T)[None, :, None] >= q[:, None, :])
    flow = vis_loss = 0.0
    for w, preds, lg in zip(windows, coords, logits):
        m = mask[:, w].float()
        per_iter = [((p - gt[:, w]).abs().mean(-1) * m).sum() / (m.sum() + 1e-6) for p in preds]
        flow += sum(0.8 ** (2 - i) * x for i, x in enumerate(per_iter)) / 3 / N
        bce = F.softplus(-(2 * vis[:, w].float() - 1) * lg)
        pos, neg = vis[:, w].float() * m, (~vis[:, w]).float() * m
        vis_loss += ((bce * pos).sum() / (pos.sum() + 1e-6) + (bce * neg).sum() / (neg.sum() + 1e-6)) / N
    assert out["flow"].item() == pytest.approx(float(flow), rel=1e-5)
    assert out["visibility"].item() == pytest.approx(10 * float(vis_loss), rel=1e-5)
    assert out["total"].item() == pytest.approx(float(flow) + 10 * float(vis_loss), rel=1e-5)
    with pytest.raises(ValueError, match="2 windows"):
        cotracker2_losses(coords[:1], logits, gt, vis, valid, q, window_len=S)


# ------------------------------------------------------------------------------ correspondence (auxiliary)

def _cell_features(h: int, w: int, shift_x: list[int]) -> torch.Tensor:
    """``[1, T, h*w, h, w]``: one-hot features naming a scene cell; frame t shows the scene moved shift_x[t] cells."""
    ident = torch.eye(h * w).view(h * w, h, w)
    return torch.stack([torch.roll(ident, shifts=s, dims=2) for s in shift_x])[None]


def _tracks_on_cells(h: int, w: int, shift_x: list[int], stride: int):
    """Every scene cell as a track, queried on frame 0 (pixels at cell positions, CoTracker's convention)."""
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    xy = torch.stack([xs.flatten(), ys.flatten()], -1).float() * stride  # [N, 2]
    tracks = torch.stack([xy + torch.tensor([s * stride, 0.0]) for s in shift_x])[None]  # [1, T, N, 2]
    queries = torch.cat([torch.zeros(len(xy), 1), xy], -1)[None]
    visible = (tracks[..., 0] < w * stride)  # a cell moved off the right edge is out of view
    return queries, tracks, visible


def test_correspondence_loss_is_low_when_features_follow_the_points_and_high_when_they_do_not():
    h, w, stride, shift = 4, 6, 4, [0, 1, 2]
    queries, tracks, visible = _tracks_on_cells(h, w, shift, stride)
    assert visible.sum() > h * w * 2  # some cells leave the view, most stay
    following = correspondence_loss(_cell_features(h, w, shift), queries, tracks, visible, stride, temperature=0.05)
    static = correspondence_loss(_cell_features(h, w, [0, 0, 0]), queries, tracks, visible, stride, temperature=0.05)
    # Cosine 1 at the true cell, 0 elsewhere (roll wraps, so the cell that wrapped is not the target either):
    # -log(e^20 / (e^20 + (hw - 1))) and, when the features stay put, the target holds another point's feature.
    assert following.item() == pytest.approx(math.log1p((h * w - 1) * math.exp(-20.0)), abs=1e-6)
    assert static.item() == pytest.approx(math.log(math.exp(20.0) + h * w - 1), rel=1e-4)


def test_correspondence_loss_skips_the_query_frame_and_invisible_points_and_flows_gradients():
    h, w, stride, shift = 4, 6, 4, [0, 1, 2]
    queries, tracks, visible = _tracks_on_cells(h, w, shift, stride)
    noise = torch.rand(1, 3, h * w, h, w, generator=torch.Generator().manual_seed(0))
    fmaps = _cell_features(h, w, shift) + 0.3 * noise
    fmaps.requires_grad_()
    loss = correspondence_loss(fmaps, queries, tracks, visible, stride)
    # Frame 0 is every track's query frame: marking it invisible changes nothing.
    no_query_frame = visible.clone()
    no_query_frame[:, 0] = False
    assert torch.equal(loss, correspondence_loss(fmaps, queries, tracks, no_query_frame, stride))
    # Frame 2 marked invisible: its features do not matter (frame 0's still give the queries' features).
    only_frame_1 = visible.clone()
    only_frame_1[:, 2] = False
    scrambled = fmaps.detach().clone()
    scrambled[0, 2] = torch.randn(h * w, h, w)
    assert torch.equal(correspondence_loss(fmaps.detach(), queries, tracks, only_frame_1, stride),
                       correspondence_loss(scrambled, queries, tracks, only_frame_1, stride))
    assert not torch.equal(loss.detach(), correspondence_loss(scrambled, queries, tracks, visible, stride))
    loss.backward()
    assert fmaps.grad is not None and fmaps.grad[0, 1:].abs().sum() > 0
    none = correspondence_loss(fmaps, queries, tracks, torch.zeros_like(visible), stride)
    assert none.item() == 0.0 and none.requires_grad


def test_correspondence_loss_checks_shapes_and_temperature():
    fmaps = torch.rand(1, 3, 8, 4, 4)
    visible = torch.ones(1, 3, 5, dtype=torch.bool)
    with pytest.raises(ValueError, match="gt_tracks"):
        correspondence_loss(fmaps, torch.zeros(1, 5, 3), torch.zeros(1, 2, 5, 2), visible, 4)
    with pytest.raises(ValueError, match="temperature"):
        correspondence_loss(fmaps, torch.zeros(1, 5, 3), torch.zeros(1, 3, 5, 2), visible, 4, temperature=0.0)
