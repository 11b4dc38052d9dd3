"""The dynamic task: the mask head's attention bias, which pixels count as moving, the reweighted losses, the video
metrics on known answers, and the learning check on held-out deforming scenes."""

from __future__ import annotations

import math
from functools import partial

import lightning as L
import pytest
import torch
from torch.utils.data import default_collate

from vggt_ft.backbone import VGGTBackbone
from vggt_ft.cameras import closed_form_inverse_se3, quat_to_mat
from vggt_ft.data import SceneConfig, SceneDataModule, SyntheticScenes
from vggt_ft.optim import WarmupCosine
from vggt_ft.tasks.dynamic import (
    DynamicLoss,
    DynamicMaskHead,
    DynamicTask,
    MaskMetrics,
    RegionPointMetrics,
    TrajectoryMetrics,
    VideoDepthMetrics,
    dynamic_pixels,
)
from vggt_ft.supervision.losses import regression_loss

QUIET = dict(logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
             accelerator="cpu", devices=1)
SMALL = dict(num_frames=4, height=56, width=56, num_objects=3, num_tracks=0)


def _batch(n: int = 2, **cfg) -> dict:
    scenes = SyntheticScenes(n, SceneConfig(**{**SMALL, "motion": "deform", **cfg}))
    return default_collate([scenes[i] for i in range(n)])


def _backbone(**kwargs) -> VGGTBackbone:
    return VGGTBackbone("tiny", heads=["camera", "depth", "point"], trainable="full", verbose=False, **kwargs)


def test_mask_head_bias_starts_neutral_and_then_steers_global_attention():
    torch.manual_seed(0)
    backbone = _backbone().eval()
    images = _batch(1)["images"]
    task = DynamicTask(backbone).eval()
    unbiased = DynamicTask(backbone, bias_blocks=[]).eval()
    with torch.no_grad():
        plain = backbone(images)
        without = unbiased(images)
        neutral = task(images)
        task.mask_head.strength.fill_(20.0)
        steered = task(images)
    assert unbiased.mask_head.strength is None  # no parameter DDP would see unused
    for key in ("pose_enc", "depth", "world_points"):
        assert torch.equal(plain[key], without[key]), key
        torch.testing.assert_close(neutral[key], plain[key], rtol=1e-5, atol=1e-6)
        assert not torch.equal(steered[key], plain[key]), key  # small: the random model's layer scales are 0.01
    assert neutral["dynamic_logits"].shape == (1, 4, 56, 56)


def test_a_key_bias_removes_a_token_from_attention():
    """The mechanism the mask head relies on: a very negative bias on a key is attention without that key."""
    from vggt_ft.backbone.layers import Attention

    torch.manual_seed(0)
    attention = Attention(16, 2).eval()
    x = torch.randn(1, 5, 16)
    bias = torch.zeros(1, 5)
    bias[:, 4] = -1e4
    with torch.no_grad():
        biased = attention(x, key_bias=bias)[:, :4]
        # Without token 4 among the keys: run on the first 4 tokens (queries and keys alike).
        without = attention(x[:, :4])
    torch.testing.assert_close(biased, without, rtol=1e-5, atol=1e-6)
    # And a moderate bias is exactly a bias on the logits (the extra-channel form against the explicit one).
    soft = torch.randn(1, 5, dtype=torch.float64)
    attention = attention.double()
    xd = x.double()
    with torch.no_grad():
        qkv = attention.qkv(xd).reshape(1, 5, 3, 2, 8).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        q, k = attention.q_norm(q), attention.k_norm(k)
        explicit = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(8) + soft[:, None, None, :], -1) @ v
        explicit = attention.proj(explicit.transpose(1, 2).reshape(1, 5, 16))
        torch.testing.assert_close(attention(xd, key_bias=soft), explicit, rtol=1e-10, atol=1e-12)


def test_mask_head_blocks_follow_page4d_scaled_to_the_depth():
    assert (DynamicMaskHead(64, 24, 5).mask_block, DynamicMaskHead(64, 24, 5).bias_blocks) == (10, list(range(10, 20)))
    assert DynamicMaskHead(64, 4, 5).bias_blocks == [1, 2, 3]
    with pytest.raises(ValueError, match="bias_blocks"):
        DynamicMaskHead(64, 24, 5, mask_block=10, bias_blocks=[9])
    with pytest.raises(ValueError, match="mask_block"):
        DynamicMaskHead(64, 4, 5, mask_block=4)


def test_which_pixels_are_dynamic():
    batch = _batch(1)
    mask = dynamic_pixels(batch, "mask")
    assert torch.equal(mask, batch["dynamic_mask"] & batch["valid"])
    motion = batch["motion"]
    mean_rule = dynamic_pixels(batch, "mean")
    threshold = motion[batch["valid"]].mean()
    assert torch.equal(mean_rule, batch["valid"] & (motion > threshold))
    p75 = dynamic_pixels(batch, "p75")
    assert p75.sum() <= (batch["valid"].sum() * 0.25 + 1)
    # Frames whose mask is unknown count as static for reweighting; without masks or motion nothing is known.
    unknown = {**batch, "dynamic_mask_valid": torch.tensor([[True, False, True, True]])}
    assert not dynamic_pixels(unknown, "mask")[0, 1].any()
    bare = {k: v for k, v in batch.items() if k not in ("dynamic_mask", "motion")}
    assert dynamic_pixels(bare, "mask") is None
    with pytest.raises(ValueError, match="dynamic rule"):
        dynamic_pixels(batch, "flow")


def test_reweighting_is_vggts_loss_at_weight_one_and_raises_moving_pixels_otherwise():
    torch.manual_seed(0)
    pred, gt = torch.rand(1, 2, 8, 8, 3), torch.rand(1, 2, 8, 8, 3)
    valid = torch.ones(1, 2, 8, 8, dtype=torch.bool)
    conf = 1 + torch.rand(1, 2, 8, 8)
    plain = regression_loss(pred, gt, valid, conf, gradient=None)
    ones = regression_loss(pred, gt, valid, conf, gradient=None, conf_weight=torch.ones(1, 2, 8, 8))
    torch.testing.assert_close(plain[0], ones[0])
    hard = torch.zeros(1, 2, 8, 8, dtype=torch.bool)
    hard[..., :2] = True
    pred_hard = torch.where(hard[..., None], gt + 2.0, gt + 0.01)  # moving pixels badly predicted
    flat = regression_loss(pred_hard, gt, valid, conf, gradient=None, valid_range=0)[0]
    weighted = regression_loss(pred_hard, gt, valid, conf, gradient=None, valid_range=0,
                               conf_weight=torch.where(hard, 3.0, 1.0))[0]
    assert float(weighted) > float(flat)


def test_loss_terms_and_gradients_reach_the_mask_head():
    task = DynamicTask(_backbone())
    losses, _ = task.compute_loss(_batch(), "train")
    assert {"loss_camera", "loss_depth", "loss_point", "loss_mask", "loss"} <= set(losses)
    losses["loss"].backward()
    assert task.mask_head.mlp[0].weight.grad.abs().sum() > 0
    assert task.mask_head.strength.grad is not None
    with pytest.raises(ValueError, match="needs the backbone heads"):
        DynamicTask(VGGTBackbone("tiny", heads=["camera", "depth"], verbose=False))
    with pytest.raises(ValueError, match="no term could be computed"):
        DynamicLoss(0, 0, 0, 0)({}, {"valid": torch.ones(1, 1, 2, 2, dtype=torch.bool)})


def _similar(extrinsics: torch.Tensor, scale: float, rotation: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """The same cameras in a world moved by x' = scale R x + shift (their centres move so; their views do not)."""
    world_from_cam = closed_form_inverse_se3(extrinsics)
    R = rotation @ world_from_cam[..., :3, :3]
    centre = scale * world_from_cam[..., :3, 3] @ rotation.T + shift
    return closed_form_inverse_se3(torch.cat([R, centre[..., None]], -1))


def test_trajectory_metrics_are_invariant_to_a_similarity_and_see_drift():
    gt = _batch(1, num_frames=6)["extrinsics"].double()
    rotation = quat_to_mat(torch.tensor([0.2, -0.1, 0.3, 0.9], dtype=torch.float64))
    moved = _similar(gt, 2.5, rotation, torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64))
    metric = TrajectoryMetrics()
    metric.update(moved, gt)
    out = metric.compute()
    assert all(float(v) < 1e-5 for v in out.values()), out
    drift = gt.clone()
    drift[:, 3:, :, 3] += 0.3  # the last frames' cameras jump
    metric = TrajectoryMetrics()
    metric.update(drift, gt)
    out = metric.compute()
    assert float(out["ate"]) > 0.05 and float(out["rpe_trans"]) > 0.01


def test_video_depth_aligns_once_per_sequence():
    gt = 1 + torch.rand(1, 3, 8, 8) * 10
    valid = torch.ones_like(gt, dtype=torch.bool)
    metric = VideoDepthMetrics("scale")
    metric.update(2 * gt, gt, valid)
    assert float(metric.compute()["video_abs_rel"]) < 1e-6
    shifted = VideoDepthMetrics("scale_shift")
    shifted.update(2 * gt + 1, gt, valid)
    assert float(shifted.compute()["video_abs_rel"]) < 1e-6
    # One scale for the whole video: a prediction whose scale drifts per frame is penalised.
    drifting = gt * torch.tensor([1.0, 1.5, 2.0])[None, :, None, None]
    per_video = VideoDepthMetrics("scale")
    per_video.update(drifting, gt, valid)
    assert float(per_video.compute()["video_abs_rel"]) > 0.1
    far = VideoDepthMetrics("scale", max_depth=5.0)
    far.update(gt, gt.clone().fill_(80.0), valid)
    assert int(far.sequences) == 0  # nothing under max_depth


def test_region_point_and_mask_metrics():
    gt = torch.zeros(1, 1, 2, 2, 3)
    pred = gt.clone()
    pred[0, 0, 0, 0, 0] = 1.0  # the dynamic pixel is 1 off
    pred[0, 0, 1, 1, 0] = 0.5  # a static pixel is 0.5 off
    dynamic = torch.tensor([[[[True, False], [False, False]]]])
    metric = RegionPointMetrics()
    metric.update(pred, gt, torch.ones(1, 1, 2, 2, dtype=torch.bool), dynamic)
    out = metric.compute()
    assert float(out["point_error_dynamic"]) == pytest.approx(1.0)
    assert float(out["point_error_static"]) == pytest.approx(0.5 / 3)
    masks = MaskMetrics()
    logits = torch.tensor([[[[3.0, 2.0], [-1.0, -1.0]]]])
    masks.update(logits, dynamic, torch.ones_like(dynamic))
    out = masks.compute()
    assert float(out["mask_iou"]) == pytest.approx(0.5) and float(out["mask_accuracy"]) == pytest.approx(0.75)


def _fit(train, val, steps: int) -> tuple[dict, dict, DynamicTask]:
    L.seed_everything(0)
    data = SceneDataModule(train=train, val=val, frames=None, batch_size=4)
    task = DynamicTask(_backbone(), optimizer=partial(torch.optim.AdamW, lr=2e-3, weight_decay=0.0),
                       lr_scheduler=partial(WarmupCosine, warmup_steps=10, min_lr_ratio=0.05),
                       log_images_every_n_epochs=0)
    before = L.Trainer(**QUIET).validate(task, datamodule=data, verbose=False)[0]
    L.Trainer(max_steps=steps, limit_val_batches=0, **QUIET).fit(task, datamodule=data)
    after = L.Trainer(**QUIET).validate(task, datamodule=data, verbose=False)[0]
    return before, after, task


def test_learning_check_dynamic_region_improves_on_held_out_deforming_scenes():
    """40 steps on deforming scenes: the dynamic-region point error and camera ATE of held-out deforming scenes fall
    below the step-0 model's (the comparison with a static-trained baseline is benchmarks/dynamic_learning.py)."""
    train = SyntheticScenes(16, SceneConfig(**SMALL, motion="deform"), seed=0)
    val = SyntheticScenes(4, SceneConfig(**SMALL, motion="deform"), seed=100000)
    before, after, _ = _fit(train, val, 40)
    assert after["val/point_error_dynamic"] < before["val/point_error_dynamic"], (before, after)
    assert after["val/ate"] < before["val/ate"] or math.isclose(after["val/ate"], before["val/ate"]), (before, after)


def test_predict_dynamic_on_a_video_writes_npz_ply_and_mp4(tmp_path, monkeypatch):
    """`vggt-ft predict dynamic` end to end on a video file: the writer's npz, a PLY per frame and an MP4."""
    import cv2
    import numpy as np

    from test_recipes import fast_overrides
    from vggt_ft.cli import main
    from vggt_ft.io import write_mp4

    monkeypatch.chdir(tmp_path)
    assert main(["fit", "dynamic", fast_overrides(tmp_path)]) == 0
    clip = tmp_path / "clip.mp4"
    write_mp4(clip, (np.random.default_rng(0).random((6, 42, 56, 3)) * 255).astype(np.uint8))
    out = tmp_path / "predictions"
    writer = ('[{"class_path": "vggt_ft.tasks.dynamic.DynamicPredictionWriter", '
              f'"init_args": {{"output_dir": "{out}"}}}}]')
    assert main(["predict", "dynamic", f"--ckpt_path={tmp_path / 'run' / 'checkpoints' / 'last.ckpt'}",
                 f"--trainer.callbacks={writer}", "--trainer.logger=false",
                 "--data.init_args.predict=vggt_ft.data.ImageFolders",
                 f"--data.init_args.predict.init_args.folders=[{clip}]", "--data.init_args.predict.init_args.size=56",
                 "--data.init_args.predict.init_args.video_stride=2"]) == 0
    data = np.load(out / "clip.npz")
    assert data["depth"].shape[0] == 3 and data["dynamic_mask"].dtype == bool
    assert len(list((out / "clip").glob("points_*.ply"))) == 3
    video = cv2.VideoCapture(str(out / "clip.mp4"))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 3
    video.release()
