"""The fisheye task: released-weights invariance, losses that see the lens, ray and range metrics by angle band,
panoramas through the same losses, and the learning check on held-out scenes wider than 180 degrees."""

from __future__ import annotations

import math
from functools import partial

import lightning as L
import pytest
import torch
from safetensors.torch import save_file
from torch.utils.data import default_collate

from vggt_ft.backbone import VGGTBackbone
from vggt_ft.cameras import PINHOLE_AS_KANNALA_BRANDT, KannalaBrandt, Pinhole, ray_angle
from vggt_ft.data import SceneConfig, SceneDataModule, SyntheticScenes
from vggt_ft.optim import WarmupCosine
from vggt_ft.tasks.fisheye import (
    FisheyeLoss,
    FisheyeTask,
    RangeMetrics,
    RayErrorMetrics,
    normalize_wide_scene,
    ray_loss,
)

QUIET = dict(logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
             accelerator="cpu", devices=1)
WIDE = dict(height=56, width=56, num_objects=3, num_tracks=0, camera="fisheye", fov_deg=180.0, fov_deg_max=220.0)


def _batch(n: int = 2, **cfg) -> dict:
    scenes = SyntheticScenes(n, SceneConfig(**{"num_frames": 3, **WIDE, **cfg}))
    return default_collate([scenes[i] for i in range(n)])


def _task(**kwargs) -> FisheyeTask:
    return FisheyeTask(VGGTBackbone("tiny", heads=["camera", "depth", "point"], trainable="full", verbose=False),
                       **kwargs)


def test_released_weights_without_fine_tuning_give_vggt_unchanged(tmp_path):
    """With released weights and zero fine-tuning every VGGT output is the released model's, bit for bit, and the
    predicted lens is VGGT's pinhole camera in Kannala-Brandt form."""
    torch.manual_seed(3)
    released = VGGTBackbone("tiny", heads=["camera", "depth", "point"], verbose=False)
    path = tmp_path / "model.safetensors"
    save_file(released.reference_state_dict(), str(path))
    plain = VGGTBackbone("tiny", weights=str(path), heads=["camera", "depth", "point"], verbose=False).eval()
    task = FisheyeTask(VGGTBackbone("tiny", weights=str(path), heads=["camera", "depth", "point"],
                                    verbose=False)).eval()
    images = _batch(1)["images"]
    with torch.no_grad():
        expected, got = plain(images), task(images)
    for key in ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf"):
        assert torch.equal(expected[key], got[key]), key
    for a, b in zip(expected["pose_enc_list"], got["pose_enc_list"]):
        assert torch.equal(a, b)
    torch.testing.assert_close(got["distortion"], torch.tensor(PINHOLE_AS_KANNALA_BRANDT).expand(1, 3, 4))
    # The lens it predicts sends each pixel where VGGT's pinhole camera does, to 0.1 % of the angle up to 45 deg.
    H, W = images.shape[-2:]
    fx = got["kb_params"][0, 0, 0]
    kb_rays, _ = KannalaBrandt(got["kb_params"][0, :1]).rays(H, W)
    pin_rays, _ = Pinhole(got["kb_params"][0, :1, :4]).rays(H, W)
    angle = ray_angle(pin_rays)
    near = angle < math.radians(45)
    assert near.any() and float(fx) > 0
    assert ((ray_angle(kb_rays) - angle).abs()[near] <= 1e-3 * angle[near] + 1e-6).all()


def test_the_task_needs_its_heads_and_a_teacher_for_teacher_supervision():
    with pytest.raises(ValueError, match="camera, depth and point"):
        FisheyeTask(VGGTBackbone("tiny", heads=["camera", "depth"], verbose=False))
    with pytest.raises(ValueError, match="needs a teacher"):
        _task(supervision="teacher")
    with pytest.raises(ValueError, match="supervision must be one of"):
        _task(supervision="labels")


def test_ray_loss_is_zero_for_the_true_lens_and_pulls_a_wrong_one():
    target, _ = normalize_wide_scene(_batch())
    K, k = target["intrinsics"], target["distortion"]
    true = torch.cat([K[..., 0, 0:1], K[..., 1, 1:2], K[..., 0, 2:3], K[..., 1, 2:3], k], dim=-1)
    assert float(ray_loss(true, target["rays"], target["valid"])) < 1e-5
    wrong = true.clone()
    wrong[..., 4] += 0.05
    wrong.requires_grad_(True)
    loss = ray_loss(wrong, target["rays"], target["valid"])
    loss.backward()
    assert float(loss.detach()) > 1e-3
    assert (wrong.grad[..., 4] > 0).all()  # k1 too large: the gradient says lower it
    # A lens that cannot reach the image's outer rays (max_angle ~ 35 deg) still gets a finite, pulling loss.
    short = true.clone().detach()
    short[..., 4] = -0.9
    short.requires_grad_(True)
    loss = ray_loss(short, target["rays"], target["valid"])
    loss.backward()
    assert math.isfinite(float(loss.detach())) and float(loss.detach()) > 0.1 and torch.isfinite(short.grad).all()


def test_loss_terms_and_gradients_reach_the_distortion_head():
    task = _task()
    losses, _ = task.compute_loss(_batch(), "train")
    expected = {"loss_camera", "loss_distortion", "loss_ray", "loss_range", "loss_point", "loss"}
    assert expected <= set(losses) and all(torch.isfinite(v) for v in losses.values())
    losses["loss"].backward()
    assert task.distortion_head.mlp[-1].weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="no term could be computed"):
        FisheyeLoss(0, 0, 0, 0, 0)({}, normalize_wide_scene(_batch(1))[0])


def test_known_lenses_enter_through_zero_initialised_adapters():
    """With priors the task starts as without them, bit for bit; one training step reaches the adapters; depth,
    which fisheye scenes give as range, is refused."""
    torch.manual_seed(0)
    plain = _task().eval()
    torch.manual_seed(0)
    known = _task(priors=["intrinsics", "pose"]).eval()
    known.load_state_dict(plain.state_dict(), strict=False)
    batch = _batch()
    with torch.no_grad():
        a, _ = plain.compute_loss(batch, "val")
        b, _ = known.compute_loss(batch, "val")
    assert all(torch.equal(a[k], b[k]) for k in a), "zero adapters change nothing"
    known.train()
    losses, _ = known.compute_loss(batch, "train")
    losses["loss"].backward()
    assert known.prior_encoder.rays.out.weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="range, not z-depth"):
        _task(priors=["depth"])
    with pytest.raises(ValueError, match="eval_priors among priors"):
        _task(priors=["intrinsics"], eval_priors=["pose"])


def test_panoramas_go_through_the_same_losses_and_metrics():
    """Equirectangular frames: their rays are known, so the ray and distortion terms leave them out; range, points
    and pose are supervised as for any lens."""
    pano = _batch(1, camera="panorama", height=28, width=56, fov_deg=60.0, fov_deg_max=None)
    target, _ = normalize_wide_scene(pano)
    assert target["valid"].all()
    torch.testing.assert_close(target["rays"].norm(dim=-1), torch.ones(1, 3, 28, 56))
    task = _task()
    with torch.no_grad():
        losses, outputs = task.compute_loss(pano, "val")
    assert float(losses["loss_ray"]) == 0 and float(losses["loss_distortion"]) == 0
    assert float(losses["loss_range"]) > 0 and float(losses["loss_point"]) > 0
    task.update_metrics(pano, outputs, "val")
    range_metrics = task.metrics["val"]["range"].compute()
    assert {"abs_rel", "abs_rel/90-180"} <= set(range_metrics)  # the back half of the sphere is scored too
    assert task.metrics["val"]["rays"].compute() == {}  # no lens frame to score


def test_ray_metrics_by_angle_band():
    metric = RayErrorMetrics()
    theta = torch.deg2rad(torch.tensor([10.0, 40.0, 70.0, 100.0, 110.0]))
    gt = torch.stack([torch.sin(theta), torch.zeros(5), torch.cos(theta)], -1)
    tilt = torch.deg2rad(torch.tensor([1.0, 2.0, 3.0, 4.0, 6.0]))
    pred = torch.stack([torch.sin(theta + tilt), torch.zeros(5), torch.cos(theta + tilt)], -1)
    has_ray = torch.tensor([True, True, True, True, False])
    metric.update(pred[None], has_ray[None], gt[None], torch.ones(1, 5, dtype=torch.bool))
    out = metric.compute()
    assert out["ray_error_mean"] == pytest.approx(2.5, abs=1e-4)
    assert out["ray_error_median/0-30"] == pytest.approx(1.0, abs=0.01)
    assert out["ray_error_mean/90-180"] == pytest.approx(4.0, abs=1e-4)
    assert out["ray_missing/90-180"] == pytest.approx(0.5) and out["ray_missing"] == pytest.approx(0.2)
    assert out["ray_error_median"] == pytest.approx(2.0, abs=0.01)


def test_range_metrics_by_angle_band():
    theta = torch.deg2rad(torch.tensor([10.0, 40.0, 70.0, 100.0]))
    rays = torch.stack([torch.sin(theta), torch.zeros(4), torch.cos(theta)], -1)[None, None, None]
    gt = torch.tensor([[[[1.0, 2.0, 3.0, 4.0]]]])
    pred = gt * torch.tensor([1.0, 1.0, 1.0, 1.5])
    metric = RangeMetrics(align="none")
    metric.update(pred, gt, torch.ones_like(gt, dtype=torch.bool), rays)
    out = metric.compute()
    assert out["abs_rel/90-180"] == pytest.approx(0.5) and out["abs_rel/0-30"] == pytest.approx(0.0)
    assert out["abs_rel"] == pytest.approx(0.125) and out["delta_1.25"] == pytest.approx(0.75)
    aligned = RangeMetrics()
    aligned.update(2 * gt, gt, torch.ones_like(gt, dtype=torch.bool), rays)
    assert aligned.compute()["abs_rel"] == pytest.approx(0.0, abs=1e-9)


def test_learning_check_on_held_out_scenes_wider_than_180_degrees():
    """100 steps on 32 scenes (fields of view 150-220 degrees), validated on 6 unseen ones (180-220 degrees): the
    median ray error and range AbsRel fall well below the step-0 model's. Beating the best constant prediction
    (the training set's mean ray field) takes longer: benchmarks/fisheye_learning.py (600 steps) measures it."""
    L.seed_everything(0)
    cfg = dict(WIDE, num_frames=3, fov_deg=150.0)
    train = SyntheticScenes(32, SceneConfig(**cfg), seed=0)
    val = SyntheticScenes(6, SceneConfig(**{**cfg, "fov_deg": 180.0}), seed=100000)
    data = SceneDataModule(train=train, val=val, frames=None, batch_size=4)
    task = _task(optimizer=partial(torch.optim.AdamW, lr=2e-3, weight_decay=0.0),
                 lr_scheduler=partial(WarmupCosine, warmup_steps=10, min_lr_ratio=0.05), log_images_every_n_epochs=0)
    before = L.Trainer(**QUIET).validate(task, datamodule=data, verbose=False)[0]
    L.Trainer(max_steps=100, limit_val_batches=0, **QUIET).fit(task, datamodule=data)
    after = L.Trainer(**QUIET).validate(task, datamodule=data, verbose=False)[0]
    assert after["val/ray_error_median"] < 0.5 * before["val/ray_error_median"], (before, after)
    assert after["val/ray_error_median/90-180"] < 0.5 * before["val/ray_error_median/90-180"], (before, after)
    assert after["val/abs_rel"] < before["val/abs_rel"], (before, after)


class _OracleTeacher(torch.nn.Module):
    """A 'pinhole VGGT' that predicts the source scenes' true cameras, depth and points: the teacher target must
    then be the warp's ground truth (up to bilinear vs nearest sampling)."""

    def __init__(self, scenes: list[dict]) -> None:
        super().__init__()
        from vggt_ft.cameras import extri_intri_to_pose_encoding
        from vggt_ft.supervision.normalize import normalize_scene

        batch = default_collate(scenes)
        target, _ = normalize_scene(batch)
        self.out = {"pose_enc": extri_intri_to_pose_encoding(target["extrinsics"], batch["intrinsics"],
                                                             batch["images"].shape[-2:]),
                    "depth": target["depth"][..., None], "world_points": target["world_points"]}

    def forward(self, images):
        return self.out


def test_teacher_supervision_labels_fisheye_views_from_the_perspective_originals():
    from vggt_ft.data import FisheyeViews

    source = SyntheticScenes(2, SceneConfig(num_frames=2, height=56, width=56, num_objects=3, num_tracks=0,
                                            fov_deg=90.0))
    views = FisheyeViews(source, keep_source=True)
    batch = default_collate([views[0], views[1]])
    task = _task(supervision="teacher", teacher=_OracleTeacher([source[0], source[1]]))
    unlabelled = {k: v for k, v in batch.items() if k not in ("ray_depth", "depth", "world_points", "extrinsics")}
    pseudo, _ = normalize_wide_scene(task._teacher_target(unlabelled))
    truth, _ = normalize_wide_scene(batch)
    torch.testing.assert_close(pseudo["extrinsics"][..., :3], truth["extrinsics"][..., :3], atol=1e-4, rtol=0)
    # Translations carry the scene scale, a mean over slightly different valid pixels: equal within 1 %.
    torch.testing.assert_close(pseudo["extrinsics"][..., 3], truth["extrinsics"][..., 3], atol=1e-3, rtol=1e-2)
    both = pseudo["valid"] & truth["valid"]
    assert both.float().mean() > 0.8
    relative = (pseudo["ray_depth"][both] - truth["ray_depth"][both]).abs() / truth["ray_depth"][both]
    assert relative.median() < 0.01  # bilinear teacher depth vs the nearest source pixel's exact range
    # Without ground truth the loss runs on teacher labels; with it (validation) on the ground truth.
    losses, outputs = task.compute_loss(unlabelled, "train")
    assert torch.isfinite(losses["loss"])
    _, outputs = task.compute_loss(batch, "val")
    assert torch.equal(outputs["target"]["valid"], truth["valid"])
    with pytest.raises(KeyError, match="keep_source: true"):
        task._teacher_target({k: v for k, v in unlabelled.items() if not k.startswith("source_")})


def test_predict_fisheye_on_a_folder_writes_npz_ply_and_rectified_views(tmp_path, monkeypatch):
    """`vggt-ft predict fisheye` end to end on a folder of images."""
    import numpy as np

    from test_recipes import fast_overrides
    from vggt_ft.cli import main
    from vggt_ft.io import write_png

    monkeypatch.chdir(tmp_path)
    assert main(["fit", "fisheye", fast_overrides(tmp_path)]) == 0
    folder = tmp_path / "photos"
    folder.mkdir()
    scene = render_scene_for_predict()
    for s, image in enumerate(scene):
        write_png(folder / f"{s:03d}.png", image)
    out = tmp_path / "predictions"
    writer = ('[{"class_path": "vggt_ft.tasks.fisheye.FisheyePredictionWriter", '
              f'"init_args": {{"output_dir": "{out}"}}}}]')
    assert main(["predict", "fisheye", f"--ckpt_path={tmp_path / 'run' / 'checkpoints' / 'last.ckpt'}",
                 f"--trainer.callbacks={writer}", "--trainer.logger=false",
                 "--data.init_args.predict=vggt_ft.data.ImageFolders",
                 f"--data.init_args.predict.init_args.folders=[{folder}]",
                 "--data.init_args.predict.init_args.size=56"]) == 0
    data = np.load(out / "photos.npz")
    assert data["distortion"].shape == (2, 4) and data["ray_depth"].shape[0] == 2
    assert (out / "photos.ply").is_file() and len(list((out / "photos").glob("rectified_*.png"))) == 2


def render_scene_for_predict():
    from vggt_ft.data import render_scene
    from vggt_ft.loggers import to_uint8

    scene = render_scene(SceneConfig(num_frames=2, **{**WIDE, "fov_deg_max": None}))
    return [to_uint8(image.numpy()) for image in scene["images"]]
