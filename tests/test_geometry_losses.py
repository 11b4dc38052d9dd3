"""Geometry task: ground-truth normalisation and the training losses, on tiny hand-worked tensors."""

from __future__ import annotations

import math

import pytest
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from vggt_ft.cameras import (
    camera_to_world,
    depth_to_camera_points,
    extri_intri_to_pose_encoding,
    world_to_camera,
)
from vggt_ft.supervision.losses import (
    aleatoric_loss,
    camera_loss,
    filter_by_quantile,
    gradient_loss,
    normal_loss,
    regression_loss,
    track_loss,
)
from vggt_ft.supervision.normalize import normalize_scene
from vggt_ft.tasks.geometry import GeometryLoss

H = W = 6


def _random_extrinsics(b: int, s: int) -> torch.Tensor:
    rot = axis_angle_to_rotation_matrix(0.3 * torch.randn(b * s, 3)).reshape(b, s, 3, 3)
    return torch.cat([rot, torch.randn(b, s, 3, 1)], dim=-1)


def _scene(b: int = 2, s: int = 3) -> dict[str, torch.Tensor]:
    """A consistent batch: depth unprojected with the cameras gives the world points."""
    extrinsics = _random_extrinsics(b, s)
    intrinsics = torch.tensor([[5.0, 0, W / 2], [0, 5.0, H / 2], [0, 0, 1]]).expand(b, s, 3, 3).clone()
    depth = torch.rand(b, s, H, W) + 1.0
    valid = torch.rand(b, s, H, W) > 0.3
    depth = torch.where(valid, depth, torch.zeros(()))
    world = camera_to_world(depth_to_camera_points(depth, intrinsics), extrinsics)
    # Garbage where invalid: must never reach the scale or the losses.
    world = torch.where(valid[..., None], world, torch.full((), float("nan")))
    return {"images": torch.rand(b, s, 3, H, W), "depth": depth, "world_points": world, "valid": valid,
            "extrinsics": extrinsics, "intrinsics": intrinsics}


def _perfect_predictions(batch: dict, iterations: int = 2) -> dict[str, torch.Tensor]:
    pose = extri_intri_to_pose_encoding(batch["extrinsics"], batch["intrinsics"], batch["images"].shape[-2:])
    ones = torch.ones(batch["valid"].shape)
    return {"pose_enc_list": [pose.clone() for _ in range(iterations)], "depth": batch["depth"][..., None].clone(),
            "depth_conf": ones, "world_points": torch.nan_to_num(batch["world_points"]), "world_points_conf": ones}


# ---------------------------------------------------------------------------------------------------------------
# normalisation
def test_normalize_scene_frame_and_scale():
    batch = _scene()
    original = {k: v.clone() for k, v in batch.items()}
    out, scale = normalize_scene(batch)

    # Frame 0 becomes the identity camera.
    eye = torch.eye(3, 4).expand(2, 3, 4)
    torch.testing.assert_close(out["extrinsics"][:, 0], eye, atol=1e-5, rtol=0)
    # The scale is the mean distance of the valid points of all frames to frame 0's camera centre.
    valid = batch["valid"]
    for b in range(2):
        cam0 = world_to_camera(batch["world_points"][b][valid[b]], batch["extrinsics"][b, 0])
        torch.testing.assert_close(scale[b], cam0.norm(dim=-1).mean())
        torch.testing.assert_close(out["world_points"][b][valid[b]].norm(dim=-1).mean(), torch.tensor(1.0))
    # Still consistent: normalised depth unprojected with normalised cameras gives the normalised points.
    rebuilt = camera_to_world(depth_to_camera_points(out["depth"], out["intrinsics"]), out["extrinsics"])
    torch.testing.assert_close(rebuilt[valid], out["world_points"][valid], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(out["depth"], batch["depth"] / scale.view(-1, 1, 1, 1))
    # Pixels untouched, input not modified.
    assert out["intrinsics"] is batch["intrinsics"]
    for key, value in original.items():
        torch.testing.assert_close(batch[key], value, equal_nan=True)


def test_normalize_scene_is_invariant_to_the_world_frame():
    batch = _scene(b=1)
    # Move the world by a similarity: cameras E -> E T^{-1}, points -> T p, depth scaled.
    rot = axis_angle_to_rotation_matrix(torch.tensor([[0.4, -0.2, 0.7]]))[0]
    shift, factor = torch.tensor([3.0, -1.0, 2.0]), 2.5
    moved = dict(batch)
    moved["world_points"] = factor * (batch["world_points"] @ rot.T + shift)
    r, t = batch["extrinsics"][..., :3], batch["extrinsics"][..., 3]
    moved["extrinsics"] = torch.cat([r @ rot.T, factor * (t - (r @ rot.T @ shift[:, None])[..., 0])[..., None]], -1)
    moved["depth"] = factor * batch["depth"]
    a, scale_a = normalize_scene(batch)
    b, scale_b = normalize_scene(moved)
    torch.testing.assert_close(scale_b, factor * scale_a)
    torch.testing.assert_close(b["extrinsics"], a["extrinsics"], atol=1e-4, rtol=1e-4)
    v = batch["valid"]
    torch.testing.assert_close(b["world_points"][v], a["world_points"][v], atol=1e-4, rtol=1e-4)


def test_normalize_scene_rejects_a_scene_without_valid_points():
    batch = _scene()
    batch["valid"] = batch["valid"].clone()
    batch["valid"][1] = False
    with pytest.raises(ValueError, match=r"scene\(s\) \[1\]"):
        normalize_scene(batch)
    with pytest.raises(KeyError, match="world_points"):
        normalize_scene({"extrinsics": batch["extrinsics"], "valid": batch["valid"]})


# ---------------------------------------------------------------------------------------------------------------
# camera
def test_camera_loss_iteration_weights_and_component_weights():
    batch = _scene(b=1, s=2)
    gt = extri_intri_to_pose_encoding(batch["extrinsics"], batch["intrinsics"], (H, W))
    offsets = torch.tensor([0.1, 0.2, 0.4])  # iteration i has error offsets[i] on every entry
    preds = [gt + d for d in offsets]
    out = camera_loss(preds, batch["extrinsics"], batch["intrinsics"], (H, W))
    expected = (0.6**2 * 0.1 + 0.6 * 0.2 + 1.0 * 0.4) / 3
    for key in ("loss_T", "loss_R", "loss_FL"):
        torch.testing.assert_close(out[key], torch.tensor(expected), atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(out["loss_camera"], torch.tensor(2.5 * expected), atol=1e-6, rtol=1e-5)

    # Errors on single components (each part is the mean over its entries): weights 1, 1, 0.5.
    for sl, weight in ((slice(0, 3), 1.0), (slice(3, 7), 1.0), (slice(7, 9), 0.5)):
        pred = gt.clone()
        pred[..., sl] += 0.3
        loss = camera_loss([pred], batch["extrinsics"], batch["intrinsics"], (H, W))["loss_camera"]
        torch.testing.assert_close(loss, torch.tensor(weight * 0.3), atol=1e-6, rtol=1e-5)

    assert camera_loss([gt], batch["extrinsics"], batch["intrinsics"], (H, W))["loss_camera"].item() < 1e-6


def test_camera_loss_huber_and_scene_mask():
    batch = _scene(b=2, s=2)
    gt = extri_intri_to_pose_encoding(batch["extrinsics"], batch["intrinsics"], (H, W))
    pred = gt + 0.5
    huber = camera_loss([pred], batch["extrinsics"], batch["intrinsics"], (H, W), loss_type="huber")
    torch.testing.assert_close(huber["loss_T"], torch.tensor(0.5 * 0.5**2))  # quadratic zone, delta 1
    pred2 = pred.clone()
    pred2[1] += 10.0  # scene 1 is masked out: its error must not count
    masked = camera_loss([pred2], batch["extrinsics"], batch["intrinsics"], (H, W),
                         scene_mask=torch.tensor([True, False]))
    torch.testing.assert_close(masked["loss_T"], torch.tensor(0.5))
    none = camera_loss([pred2.requires_grad_()], batch["extrinsics"], batch["intrinsics"], (H, W),
                       scene_mask=torch.tensor([False, False]))
    assert none["loss_camera"].item() == 0.0 and none["loss_camera"].requires_grad


# ---------------------------------------------------------------------------------------------------------------
# dense terms
def test_aleatoric_minimum():
    alpha, r = 0.2, torch.tensor(0.05)
    conf = torch.linspace(1.0, 10.0, 9001)
    values = aleatoric_loss(r, conf, alpha)
    best = conf[values.argmin()]
    torch.testing.assert_close(best, alpha / r, atol=2e-3, rtol=0)  # c* = alpha / r = 4
    torch.testing.assert_close(values.min(), alpha * (1 - torch.log(alpha / r)), atol=1e-6, rtol=1e-6)
    # With r >= alpha the minimum over VGGT's range c > 1 is at c = 1, where the loss is r.
    assert aleatoric_loss(torch.tensor(0.5), conf, alpha).argmin() == 0


def test_regression_loss_hand_computed_and_masked():
    gt = torch.tensor([1.0, 2.0, 3.0, 4.0]).reshape(1, 1, 2, 2, 1)
    pred = torch.tensor([1.5, 2.0, 2.0, 100.0]).reshape(1, 1, 2, 2, 1)
    conf = torch.tensor([2.0, 1.0, 3.0, 5.0]).reshape(1, 1, 2, 2)
    valid = torch.tensor([True, True, True, False]).reshape(1, 1, 2, 2)
    gt_nan = gt.clone()
    gt_nan[0, 0, 1, 1] = float("nan")  # invalid ground truth may be garbage
    conf_l, reg_l, grad_l = regression_loss(pred, gt_nan, valid, conf, gradient=None, valid_range=-1)
    r, c = torch.tensor([0.5, 0.0, 1.0]), torch.tensor([2.0, 1.0, 3.0])
    torch.testing.assert_close(conf_l, (r * c - 0.2 * torch.log(c)).mean())
    torch.testing.assert_close(reg_l, r.mean())
    assert grad_l.item() == 0.0
    # Points: the residual is the L2 norm over channels.
    gt3, pred3 = torch.zeros(1, 1, 1, 2, 3), torch.tensor([[3.0, 4.0, 0.0], [0.0, 0.0, 1.0]]).reshape(1, 1, 1, 2, 3)
    _, reg3, _ = regression_loss(pred3, gt3, torch.ones(1, 1, 1, 2, dtype=torch.bool), torch.ones(1, 1, 1, 2),
                                 gradient=None, valid_range=-1)
    torch.testing.assert_close(reg3, torch.tensor(3.0))


def test_gradient_loss_hand_computed():
    gt = torch.zeros(1, 2, 2, 1)
    pred = torch.tensor([[0.0, 1.0], [0.0, 0.0]]).reshape(1, 2, 2, 1)
    full = torch.ones(1, 2, 2, dtype=torch.bool)
    # x: |1 - 0| in row 0; y: |0 - 1| in column 1 -> 2 / 4 valid pixels.
    torch.testing.assert_close(gradient_loss(pred, gt, full), torch.tensor(0.5))
    # Masking pixel (1, 1) keeps only the x pair of row 0: 1 / 3.
    part = torch.tensor([[True, True], [True, False]]).reshape(1, 2, 2)
    torch.testing.assert_close(gradient_loss(pred, gt, part), torch.tensor(1 / 3))
    # A constant offset has no gradient.
    assert gradient_loss(gt + 3.0, gt, full).item() == 0.0


def test_normal_loss_known_tilt():
    ys, xs = torch.meshgrid(torch.arange(5.0), torch.arange(5.0), indexing="ij")
    plane = torch.stack([xs, ys, torch.zeros_like(xs)], dim=-1)[None]  # z = 0
    mask = torch.ones(1, 5, 5, dtype=torch.bool)
    assert normal_loss(plane, plane, mask).item() < 1e-6
    theta = 0.3
    rot = axis_angle_to_rotation_matrix(torch.tensor([[theta, 0.0, 0.0]]))[0]
    tilted = plane @ rot.T
    torch.testing.assert_close(normal_loss(tilted, plane, mask), torch.tensor(1 - math.cos(theta)), atol=1e-5, rtol=0)


def test_quantile_filter_removes_outliers():
    values = torch.rand(2000)
    outliers = torch.cat([values, torch.full((30,), 1e4)])
    kept = filter_by_quantile(outliers, 0.98)
    assert kept.max() < 1.0  # every outlier gone (they are above the 98th percentile)
    assert 0.97 * 2030 < kept.numel() < 0.99 * 2030
    assert filter_by_quantile(torch.rand(500), 0.98).numel() == 500  # too few values: left alone

    # Inside the dense loss: the filter runs over the valid pixels of the whole batch.
    gt = torch.ones(1, 2, 40, 30, 1)
    pred = gt + 0.1
    pred[0, 1, :2, :] = 50.0  # 60 outlier pixels of 2400 (2.5%): the threshold lands on them, ties are dropped
    pred[0, 0, 0, :3] = 1e3  # and a few huge ones, clamped at 100 first
    valid = torch.ones(1, 2, 40, 30, dtype=torch.bool)
    conf = torch.ones(1, 2, 40, 30)
    _, reg_filtered, _ = regression_loss(pred, gt, valid, conf, gradient=None, valid_range=0.98)
    _, reg_raw, _ = regression_loss(pred, gt, valid, conf, gradient=None, valid_range=-1)
    assert reg_raw > 1.0  # the raw mean is dominated by the outliers
    torch.testing.assert_close(reg_filtered, torch.tensor(0.1))


# ---------------------------------------------------------------------------------------------------------------
# tracks
def test_track_loss_hand_computed():
    gt = torch.zeros(1, 2, 3, 2)
    visibility = torch.tensor([[[True, True, False], [True, False, True]]])  # track 2 not visible in frame 0
    first, last = gt + 1.0, gt.clone()
    last[0, 1, 0] = torch.tensor([2.0, 4.0])  # one supervised error of 3 px (mean of |2|, |4|)
    last[0, 1, 2] = 100.0  # unsupervised track: ignored
    vis = torch.full((1, 2, 3), 0.8)
    conf = torch.full((1, 2, 3), 0.5)
    out = track_loss([first, last], gt, visibility, vis, conf)
    # Supervised (visible in frame 0 and in the frame): (0,0,0), (0,0,1), (0,1,0).
    expected = (0.8 * 1.0 + 1.0 * (0 + 0 + 3) / 3) / 2
    torch.testing.assert_close(out["loss_track_l1"], torch.tensor(expected))
    # Visibility BCE over tracks 0, 1 in both frames: targets 1, 1, 1, 0.
    bce = -(3 * math.log(0.8) + math.log(0.2)) / 4
    torch.testing.assert_close(out["loss_vis"], torch.tensor(bce), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out["loss_track_conf"], torch.tensor(math.log(2.0)), atol=1e-5, rtol=1e-5)


# ---------------------------------------------------------------------------------------------------------------
# the module
def test_geometry_loss_perfect_predictions_are_zero():
    batch, _ = normalize_scene(_scene())
    loss = GeometryLoss(min_valid_pixels=1)
    out = loss(_perfect_predictions(batch), batch)
    for key in ("loss_camera", "loss_depth", "loss_point", "loss"):
        assert abs(out[key].item()) < 1e-5, key
    assert "loss_track" not in out


def test_geometry_loss_total_is_the_weighted_sum_and_skips_absent_terms():
    batch, _ = normalize_scene(_scene())
    preds = _perfect_predictions(batch)
    preds["pose_enc_list"] = [p + 0.2 for p in preds["pose_enc_list"]]
    preds["depth"] = preds["depth"] * 1.1
    preds["world_points"] = preds["world_points"] + 0.05
    out = GeometryLoss(2.0, 3.0, 0.5, min_valid_pixels=1)(preds, batch)
    expected = 2.0 * out["loss_camera"] + 3.0 * out["loss_depth"] + 0.5 * out["loss_point"]
    torch.testing.assert_close(out["loss"], expected)
    parts = out["loss_conf_depth"] + out["loss_reg_depth"] + out["loss_grad_depth"]
    torch.testing.assert_close(out["loss_depth"], parts)

    only_depth = GeometryLoss(min_valid_pixels=1)({"depth": preds["depth"], "depth_conf": preds["depth_conf"]}, batch)
    assert set(only_depth) == {"loss_conf_depth", "loss_reg_depth", "loss_grad_depth", "loss_depth", "loss"}
    torch.testing.assert_close(only_depth["loss"], only_depth["loss_depth"])
    no_point = GeometryLoss(point_weight=0, min_valid_pixels=1)(preds, batch)
    assert "loss_point" not in no_point
    with pytest.raises(ValueError, match="no term"):
        GeometryLoss()({"depth": preds["depth"]}, batch)


def test_geometry_loss_gradients_flow_and_are_finite():
    batch, _ = normalize_scene(_scene())
    b, s = batch["valid"].shape[:2]
    batch["tracks"] = torch.rand(b, s, 4, 2) * W
    batch["track_visibility"] = torch.rand(b, s, 4) > 0.2
    batch["track_visibility"][:, 0] = True
    leaves = {
        "pose": torch.randn(b, s, 9, requires_grad=True),
        "depth": (torch.rand(b, s, H, W, 1) + 0.5).requires_grad_(),
        "depth_conf": (torch.rand(b, s, H, W) + 1.0).requires_grad_(),
        "world_points": torch.randn(b, s, H, W, 3, requires_grad=True),
        "world_points_conf": (torch.rand(b, s, H, W) + 1.0).requires_grad_(),
        "track": (torch.rand(b, s, 4, 2) * W).requires_grad_(),
        "vis": torch.rand(b, s, 4).clamp(0.05, 0.95).requires_grad_(),
        "conf": torch.rand(b, s, 4).clamp(0.05, 0.95).requires_grad_(),
    }
    preds = dict(leaves)
    preds["pose_enc_list"] = [leaves.pop("pose") * 1.0, preds.pop("pose") * 2.0]
    preds["track_list"] = [preds["track"] * 0.9, preds["track"]]
    out = GeometryLoss(min_valid_pixels=1)(preds, batch)
    assert {"loss_camera", "loss_depth", "loss_point", "loss_track"} <= set(out)
    out["loss"].backward()
    for name, leaf in leaves.items():
        assert leaf.grad is not None and torch.isfinite(leaf.grad).all(), name
        assert leaf.grad.abs().sum() > 0, name


def test_geometry_loss_invalid_pixels_do_not_contribute():
    batch, _ = normalize_scene(_scene())
    preds = _perfect_predictions(batch)
    preds["depth"] = preds["depth"] + 0.1
    preds["depth_conf"] = preds["depth_conf"] * 2.0
    reference = GeometryLoss(min_valid_pixels=1)(preds, batch)
    invalid = ~batch["valid"]
    corrupted = dict(preds)
    corrupted["depth"] = torch.where(invalid[..., None], torch.full((), 1e6), preds["depth"])
    corrupted["world_points"] = torch.where(invalid[..., None], torch.full((), -1e6), preds["world_points"])
    corrupted["depth_conf"] = torch.where(invalid, torch.full((), 50.0), preds["depth_conf"])
    out = GeometryLoss(min_valid_pixels=1)(corrupted, batch)
    for key in ("loss_conf_depth", "loss_reg_depth", "loss_grad_depth", "loss_conf_point", "loss_reg_point",
                "loss_grad_point"):
        torch.testing.assert_close(out[key], reference[key], msg=key)


def test_geometry_loss_skips_scenes_and_terms_with_too_few_valid_pixels():
    # Reference thresholds (100): a scene counts for the camera loss when its frame 0 has more valid pixels,
    # a dense term when the whole batch has at least that many.
    batch, _ = normalize_scene(_scene(b=1, s=2))  # 2 frames of 6 x 6: fewer than 100 valid pixels in all
    preds = _perfect_predictions(batch)
    preds["pose_enc_list"] = [p + 0.3 for p in preds["pose_enc_list"]]
    preds["depth"] = preds["depth"] + 0.3
    preds["depth"].requires_grad_()
    out = GeometryLoss()(preds, batch)
    assert out["loss_camera"].item() == 0.0 and out["loss_depth"].item() == 0.0
    assert out["loss"].requires_grad  # still in the graph (DDP needs every parameter used)
