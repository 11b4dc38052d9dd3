"""The priors task (issue 28): zero-initialised adapters leave VGGT unchanged, each encoding is invariant to what a
user cannot know (world frame, scale, depth unit) and gives back what it encodes, and training withholds priors."""

from __future__ import annotations

import math

import pytest
import torch

from vggt_ft.backbone import VGGTBackbone
from vggt_ft.cameras import KannalaBrandt, closed_form_inverse_se3, frame_rays
from vggt_ft.data import SyntheticScenes
from vggt_ft.data.synthetic import SceneConfig
from vggt_ft.errors import InputError
from vggt_ft.tasks.priors import PRIORS, PriorsTask
from vggt_ft.tasks.priors.encoder import depth_map, pose_features, ray_map


def _batch(camera: str = "pinhole", frames: int = 3, scenes: int = 2) -> dict:
    cfg = SceneConfig(num_frames=frames, height=56, width=56, num_objects=2, motion="static", num_tracks=0,
                      camera=camera)
    data = SyntheticScenes(scenes, cfg, seed=5)
    items = [data[i] for i in range(scenes)]
    return {k: torch.stack([item[k] for item in items]) for k, v in items[0].items() if isinstance(v, torch.Tensor)}


@pytest.fixture(scope="module")
def task() -> PriorsTask:
    torch.manual_seed(0)
    return PriorsTask(VGGTBackbone("tiny", weights="tiny-synthetic", heads=["camera", "depth", "point"],
                                   verbose=False)).eval()


def _tensors(out: dict) -> list[str]:
    return [k for k, v in out.items() if isinstance(v, torch.Tensor) and k != "images"]


def test_zero_initialised_adapters_leave_vggt_unchanged_bit_for_bit(task):
    batch = _batch()
    with torch.no_grad():
        plain = task.backbone(batch["images"])
        given = task(batch["images"], None, task.batch_priors(batch, PRIORS, drop=False))
        none = task(batch["images"], None, {})
    assert task.prior_encoder({**task.batch_priors(batch, PRIORS, drop=False), "images": batch["images"]},
                              (4, 4)) is not None
    for key in _tensors(plain):
        assert torch.equal(given[key], plain[key]), key
        assert torch.equal(none[key], plain[key]), key


def test_a_frame_without_a_prior_gets_no_offset_and_a_trained_adapter_changes_the_outputs(task):
    batch = _batch()
    encoder = task.prior_encoder
    saved = {k: v.clone() for k, v in encoder.state_dict().items()}
    try:
        with torch.no_grad():
            for p in encoder.parameters():
                p.add_(torch.randn_like(p) * 0.05)
            priors = task.batch_priors(batch, PRIORS, drop=False)
            for prior in PRIORS:
                priors[f"has_{prior}"][:, 1] = False  # frame 1 of each scene: nothing known
            offset = encoder({**priors, "images": batch["images"]}, (4, 4))
            assert torch.equal(offset[:, 1], torch.zeros_like(offset[:, 1]))
            assert offset[:, 0].abs().amax() > 0 and offset[:, 2].abs().amax() > 0
            plain = task.backbone(batch["images"])
            given = task(batch["images"], None, priors)
        assert not torch.equal(given["depth"], plain["depth"])
    finally:
        encoder.load_state_dict(saved)


def test_ray_map_of_pinhole_intrinsics_gives_back_the_intrinsics():
    batch = _batch()
    rays = ray_map(batch, (56, 56)).double()  # [B, S, 3, H, W]
    x, y = rays[:, :, 0] / rays[:, :, 2], rays[:, :, 1] / rays[:, :, 2]
    u, v = torch.meshgrid(torch.arange(56.0, dtype=torch.float64), torch.arange(56.0, dtype=torch.float64),
                          indexing="xy")
    # u = fx x + cx, v = fy y + cy: a least-squares line per frame recovers the four numbers.
    for b in range(x.shape[0]):
        for s in range(x.shape[1]):
            A = torch.stack([x[b, s].flatten(), torch.ones(56 * 56, dtype=torch.float64)], 1)
            fx, cx = torch.linalg.lstsq(A, u.flatten()[:, None]).solution.flatten()
            A = torch.stack([y[b, s].flatten(), torch.ones(56 * 56, dtype=torch.float64)], 1)
            fy, cy = torch.linalg.lstsq(A, v.flatten()[:, None]).solution.flatten()
            K = batch["intrinsics"][b, s].double()
            torch.testing.assert_close(torch.stack([fx, fy, cx, cy]), torch.stack([K[0, 0], K[1, 1], K[0, 2], K[1, 2]]),
                                       rtol=1e-4, atol=1e-3)


def test_ray_map_of_a_fisheye_lens_is_its_cameras_rays():
    batch = _batch(camera="fisheye")
    rays = ray_map(batch, (56, 56))
    expected, _ = KannalaBrandt.from_matrix(batch["intrinsics"], batch["distortion"]).rays(56, 56)
    torch.testing.assert_close(rays, expected.permute(0, 1, 4, 2, 3))
    same, _ = frame_rays(batch["camera_model"], batch["intrinsics"], batch["distortion"], 56, 56)
    torch.testing.assert_close(rays, same.permute(0, 1, 4, 2, 3))


def _random_rotation(generator: torch.Generator) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=generator, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r))
    return q if torch.det(q) > 0 else -q


@pytest.mark.parametrize("posed", [(True, True, True), (False, True, True), (True, False, True)])
def test_pose_features_do_not_depend_on_the_world_frame_or_its_scale(posed):
    batch = _batch()
    extrinsics = batch["extrinsics"].double()
    has_pose = torch.tensor([posed, posed])
    g = torch.Generator().manual_seed(0)
    # A new world: X' = s Q X + b. Camera-from-world' = [R Q^T | s t - R Q^T b] / (scale on translation only).
    Q, s, b = _random_rotation(g), 3.7, torch.randn(3, generator=g, dtype=torch.float64)
    R, t = extrinsics[..., :3], extrinsics[..., 3]
    R2 = R @ Q.T
    t2 = s * t - (R2 @ b)
    moved = torch.cat([R2, t2[..., None]], dim=-1)
    torch.testing.assert_close(pose_features(moved, has_pose), pose_features(extrinsics, has_pose).to(torch.float32),
                               rtol=1e-5, atol=1e-5)
    features = pose_features(extrinsics, has_pose)
    reference = posed.index(True)
    assert features[:, reference, 7].eq(1).all() and features[:, reference, 4:7].abs().max() < 1e-5
    # The reference camera's pose relative to itself is the identity: quaternion (0, 0, 0, 1).
    torch.testing.assert_close(features[:, reference, :4], torch.tensor([0.0, 0, 0, 1]).expand(2, 4), atol=1e-5, rtol=0)
    for frame, known in enumerate(posed):
        if not known:
            assert features[:, frame].eq(0).all()
    # Translations come out at unit mean distance of the other posed centres from the reference's.
    relative = extrinsics @ closed_form_inverse_se3(torch.cat(
        [extrinsics[:, reference], torch.tensor([[[0.0, 0, 0, 1]]], dtype=torch.float64).expand(2, 1, 4)], 1))[:, None]
    distances = relative[..., 3].norm(dim=-1)[:, [f for f, k in enumerate(posed) if k and f != reference]]
    scaled = features[..., 4:7].norm(dim=-1)[:, [f for f, k in enumerate(posed) if k and f != reference]]
    torch.testing.assert_close(scaled.double(), distances / distances.mean(dim=1, keepdim=True), rtol=1e-4, atol=1e-5)


def test_depth_encoding_does_not_depend_on_the_depth_unit():
    batch = _batch()
    valid = batch["valid"].bool()
    encoded = depth_map(batch["depth"], valid, 14)
    assert encoded.shape == (*valid.shape[:2], 4, *valid.shape[2:])
    torch.testing.assert_close(depth_map(batch["depth"] * 1000.0, valid, 14), encoded, atol=1e-5, rtol=0)
    assert torch.equal(encoded[:, :, 1].bool(), valid & (batch["depth"] > 0))
    assert encoded[:, :, 0][~valid].eq(0).all()
    assert math.isclose(float(encoded[0, :, 0][valid[0]].median()), 0.0, abs_tol=1e-6)


def test_depth_encodings_patch_mean_does_not_depend_on_the_density():
    # A fronto-parallel plane per patch: every pixel of a patch has one depth, so 2 of its pixels or all 196 give
    # the same patch mean; the per-pixel channel differs only in where it is set.
    patches = torch.rand(1, 2, 4, 4) * 5 + 1
    depth = patches.repeat_interleave(14, dim=2).repeat_interleave(14, dim=3)
    dense = torch.ones_like(depth, dtype=torch.bool)
    sparse = torch.rand(depth.shape, generator=torch.Generator().manual_seed(0)) < 0.01
    sparse[..., ::14, ::14] = True  # every patch keeps at least one pixel
    a, b = depth_map(depth, dense, 14), depth_map(depth, sparse, 14)
    # Both logs are relative to their own scene median (of the pixels given), so compare up to that offset.
    offset = (a[:, :, 2] - b[:, :, 2]).mean()
    torch.testing.assert_close(a[:, :, 2] - offset, b[:, :, 2], atol=1e-5, rtol=0)
    assert a[:, :, 3].eq(1).all() and b[:, :, 3].eq(1).all()
    empty = depth_map(depth, torch.zeros_like(dense), 14)
    assert empty.eq(0).all(), "no depth given: every channel zero"


def test_training_withholds_priors_per_frame_and_thins_depth(task):
    batch = _batch(frames=6, scenes=2)
    task.drop_probability, task.depth_density = 0.5, 0.05
    priors = task.batch_priors(batch, PRIORS, drop=True, generator=torch.Generator().manual_seed(0))
    flags = torch.stack([priors[f"has_{p}"] for p in PRIORS])
    assert flags.any() and not flags.all(), "some priors withheld, some given"
    valid = batch["valid"].bool()
    share = priors["prior_depth_valid"].sum() / valid.sum()
    assert 0.02 < float(share) < 0.09
    assert not (priors["prior_depth_valid"] & ~valid).any()
    # Evaluation gives depth at the density the adapter learnt, at the same pixels every time; density 1 is dense.
    first, again = (task.batch_priors(batch, ("depth",), drop=False) for _ in range(2))
    assert first["has_depth"].all() and torch.equal(first["prior_depth_valid"], again["prior_depth_valid"])
    assert 0.02 < float(first["prior_depth_valid"].sum() / valid.sum()) < 0.09
    second = task.batch_priors({k: v[1:] for k, v in batch.items()}, ("depth",), drop=False)
    assert torch.equal(second["prior_depth_valid"][0], first["prior_depth_valid"][1]), "independent of the batching"
    task.depth_density = 1.0
    dense = task.batch_priors(batch, ("depth",), drop=False)
    assert torch.equal(dense["prior_depth_valid"], valid & (batch["depth"] > 0))


def test_one_training_step_reaches_every_adapter(task):
    batch = _batch()
    task.train()
    try:
        task.zero_grad()
        task.drop_probability = 0.0
        losses, _ = task.compute_loss(batch, "train")
        losses["loss"].backward()
        for name in ("rays.out.weight", "depth.out.weight", "pose.2.weight"):
            grad = dict(task.prior_encoder.named_parameters())[name].grad
            assert grad is not None and grad.abs().sum() > 0, name
    finally:
        task.eval()
        task.zero_grad()


@pytest.mark.parametrize("kwargs, match", [
    ({"priors": ["intrinsics", "imu"]}, "priors"),
    ({"priors": ["pose"], "eval_priors": ["depth"]}, "eval_priors"),
    ({"drop_probability": 1.5}, "drop_probability"),
    ({"depth_density": 0.0}, "depth_density"),
])
def test_bad_settings_are_errors_that_name_them(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PriorsTask(VGGTBackbone("tiny", heads=["camera", "depth"], verbose=False), **kwargs)


def test_a_prior_the_dataset_does_not_give_is_an_error_naming_it(task):
    batch = {k: v for k, v in _batch().items() if k != "depth"}
    with pytest.raises(InputError, match="depth prior .* 'depth'"):
        task.batch_priors(batch, PRIORS, drop=False)


@pytest.mark.parametrize("trainable", ["frozen", "lora"])
def test_the_adapters_train_under_the_policies_a_vggt_1b_run_uses(trainable):
    # frozen: the adapters (and heads) alone; lora: the adapters and the aggregator's LoRA factors, its own weights
    # untouched (configs/paper/priors-co3d.yaml).
    torch.manual_seed(0)
    task = PriorsTask(VGGTBackbone("tiny", weights="tiny-synthetic", heads=["camera", "depth"], trainable=trainable,
                                   verbose=False), drop_probability=0.0).train()
    losses, _ = task.compute_loss(_batch(), "train")
    losses["loss"].backward()
    for name in ("rays.out.weight", "depth.out.weight", "pose.2.weight"):
        grad = dict(task.prior_encoder.named_parameters())[name].grad
        assert grad is not None and grad.abs().sum() > 0, name
    aggregator = dict(task.backbone.model.aggregator.named_parameters())
    lora = [n for n in aggregator if "lora" in n]
    assert bool(lora) == (trainable == "lora")
    # B starts at zero (so A's first gradient is zero too): every B has a gradient after one step's backward.
    assert all(aggregator[n].grad is not None and aggregator[n].grad.abs().sum() > 0 for n in lora if n.endswith("lora_B"))
    assert all(p.grad is None for n, p in aggregator.items() if n not in lora), "the aggregator's own weights stay"
