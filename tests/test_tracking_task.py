"""TrackingTask and VGGT as CoTracker's fnet: shapes, chunking, the official calling convention, trainable
policies, the predict path (npz + mp4) and a learning check against the "points do not move" baseline."""

from __future__ import annotations

import csv
import importlib.util
import math
from functools import partial

import cv2
import lightning as L
import numpy as np
import pytest
import torch
import yaml
from torch import Tensor
from torch.utils.data import default_collate

from conftest import IMAGES, REPO
from vggt_ft.backbone import VGGTBackbone
from vggt_ft.backbone.trainable import LoRAConfig
from vggt_ft.cli import main
from vggt_ft.data import SceneDataModule
from vggt_ft.optim import WarmupCosine
from vggt_ft.tasks.tracking import (
    CoTracker2Tracker, CoTrackerConfig, CoTrackerFnetAdapter, SyntheticTracks, TrackingTask,
    VGGTTrackingFeatures, write_mp4,
)
from vggt_ft.tasks.tracking.features import chunk_frame_indices
from vggt_ft.tasks.tracking.metrics import static_baseline

SMALL_TRACKER = dict(window_len=4, model_resolution=(56, 56), num_virtual_tracks=8, hidden_size=64, num_heads=4,
                     space_depth=1, time_depth=1, latent_dim=32)


def tiny_backbone(**kwargs) -> VGGTBackbone:
    return VGGTBackbone("tiny", heads=["track_features"], verbose=False, **{"trainable": "full", **kwargs})


@pytest.fixture(scope="module")
def features() -> VGGTTrackingFeatures:
    torch.manual_seed(0)
    return VGGTTrackingFeatures(tiny_backbone(), latent_dim=128, stride=4).eval()


# ----------------------------------------------------------------------------------------------- features

def test_features_shapes_at_sizes_not_multiple_of_14(features):
    video = torch.rand(2, 3, 3, 50, 66)
    with torch.no_grad():
        out = features(video)
    assert out.shape == (2, 3, 128, 50 // 4, 66 // 4)
    assert features.vggt_input_size((50, 66)) == (56, 70)
    assert features.vggt_input_size((384, 512)) == (378, 518)
    assert features.feature_dim == 32  # tiny's track-head features, projected to 128


def test_adapter_starts_as_identity_when_channels_match():
    feats = VGGTTrackingFeatures(tiny_backbone(), latent_dim=32)
    assert torch.equal(feats.proj.weight[:, :, 0, 0], torch.eye(32)) and not feats.proj.bias.any()


def test_normalize_standardises_each_channel_over_each_frame():
    torch.manual_seed(0)
    feats = VGGTTrackingFeatures(tiny_backbone(), latent_dim=32, normalize=True).eval()  # identity 1x1 conv
    with torch.no_grad():
        out = feats(torch.rand(1, 3, 3, 56, 56))  # [1, 3, 32, 14, 14]
        plain = VGGTTrackingFeatures(feats.vggt, latent_dim=32).eval()(torch.rand(1, 3, 3, 56, 56))
    mean, std = out.mean(dim=(-2, -1)), out.std(dim=(-2, -1), unbiased=False)
    assert mean.abs().max() < 1e-5 and (std - 1).abs().max() < 1e-3
    assert plain.std(dim=(-2, -1)).mean() < 0.1  # what it fixes: untrained features hardly vary over a frame
    task = TrackingTask(feats.vggt, tracker=SMALL_TRACKER, feature_norm=True)
    assert task.features.normalize


def test_bad_arguments_name_the_field():
    with pytest.raises(ValueError, match="vggt_size"):
        VGGTTrackingFeatures(tiny_backbone(), vggt_size=(50, 66))
    with pytest.raises(ValueError, match="track_features"):
        VGGTTrackingFeatures(VGGTBackbone("tiny", heads=["depth"], verbose=False))
    with pytest.raises(ValueError, match="video"):
        VGGTTrackingFeatures(tiny_backbone())(torch.rand(3, 3, 56, 56))


def test_chunk_indices_share_frame_zero():
    assert chunk_frame_indices(7, None) == [list(range(7))]
    assert chunk_frame_indices(7, 7) == [list(range(7))]
    assert chunk_frame_indices(7, 3) == [[0, 1, 2], [0, 3, 4], [0, 5, 6]]
    assert chunk_frame_indices(6, 3) == [[0, 1, 2], [0, 3, 4], [0, 5]]


def test_chunking_matches_one_chunk_and_runs_when_split(features):
    video = torch.rand(1, 7, 3, 56, 56)
    with torch.no_grad():
        whole = features(video)
        features.max_frames_per_chunk = 7  # one chunk holding the clip: the same computation
        same = features(video)
        features.max_frames_per_chunk = 3
        split = features(video)
        first = features(video[:, :3])
        second = features(video[:, [0, 3, 4]])
    features.max_frames_per_chunk = None
    assert torch.equal(whole, same)
    assert split.shape == whole.shape and torch.isfinite(split).all()
    # Each chunk is VGGT on frame 0 plus its own frames; frame 0's features come from the first chunk.
    torch.testing.assert_close(split[:, :3], first, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(split[:, 3:5], second[:, 1:], rtol=1e-5, atol=1e-5)


def test_used_as_fnet_of_our_cotracker(features):
    tracker = CoTracker2Tracker(CoTrackerConfig(**{**SMALL_TRACKER, "latent_dim": 128})).eval()
    video = torch.rand(1, 6, 3, 56, 56)
    queries = torch.tensor([[[0.0, 10.0, 12.0], [2.0, 30.0, 40.0]]])
    with torch.no_grad():
        tracks, vis = tracker(video, queries, fnet=features)
    assert tracks.shape == (1, 6, 2, 2) and vis.shape == (1, 6, 2)
    assert torch.isfinite(tracks).all() and ((vis >= 0) & (vis <= 1)).all()


def test_cotracker_fnet_adapter_calling_convention(features):
    B, T, H, W = 2, 4, 56, 56
    video = torch.rand(B, T, 3, H, W)
    signed = 2 * video - 1  # the official code's 2 * (video / 255) - 1
    with torch.no_grad():
        # What the official CoTracker2 does: fnet(video.reshape(-1, C, H, W)).reshape(B, -1, 128, H//4, W//4)
        out = CoTrackerFnetAdapter(features, num_clips=B)(signed.reshape(-1, 3, H, W))
        by_len = CoTrackerFnetAdapter(features, clip_len=T)(signed.reshape(-1, 3, H, W))
        expected = torch.cat([features(video[:1]), features(video[1:])], dim=1)  # each clip seen whole
    assert out.shape == (B * T, 128, H // 4, W // 4)
    torch.testing.assert_close(out.reshape(B, T, 128, H // 4, W // 4), expected.reshape(B, T, 128, 14, 14),
                               rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(by_len, out)
    with pytest.raises(ValueError, match="clip_len=3"):
        CoTrackerFnetAdapter(features, clip_len=3)(signed.reshape(-1, 3, H, W))
    with pytest.raises(ValueError, match="frames"):
        CoTrackerFnetAdapter(features)(video)


# -------------------------------------------------------------------------------------------------- task

def _task(**kwargs) -> TrackingTask:
    return TrackingTask(tiny_backbone(**kwargs.pop("backbone", {})), tracker=dict(SMALL_TRACKER), **kwargs)


@pytest.mark.parametrize("policy", ["frozen", "lora"])
def test_trainable_policies(policy):
    task = _task(backbone={"trainable": policy, **({"lora": LoRAConfig(rank=2)} if policy == "lora" else {})})
    named = dict(task.named_parameters())
    assert not any(k.startswith("features.backbone") for k in task.state_dict()), "backbone registered twice"
    agg = {k: p for k, p in named.items() if k.startswith("backbone.model.aggregator.")}
    trainable_agg = sorted(k for k, p in agg.items() if p.requires_grad)
    if policy == "frozen":
        assert not trainable_agg
    else:
        assert trainable_agg and all(".lora_" in k for k in trainable_agg)
    for prefix in ("backbone.model.track_head.feature_extractor.", "features.proj.", "tracker."):
        params = [p for k, p in named.items() if k.startswith(prefix)]
        assert params and all(p.requires_grad for p in params), prefix
    batch = default_collate([SyntheticTracks(1, num_frames=4, height=56, width=56, num_tracks=8)[0]])
    losses, _ = task.compute_loss(batch, "train")
    losses["loss"].backward()
    assert all(p.grad is None for k, p in agg.items() if not p.requires_grad)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for k, p in agg.items() if p.requires_grad) \
        or policy == "frozen"


def test_task_rescales_videos_to_the_model_resolution():
    task = _task().eval()
    video = torch.rand(1, 4, 3, 42, 70)  # not the tracker's 56x56
    queries = torch.tensor([[[0.0, 69.0, 41.0], [0.0, 0.0, 0.0]]])
    with torch.no_grad():
        tracks, vis = task(video, queries)
    assert tracks.shape == (1, 4, 2, 2) and vis.shape == (1, 4, 2)
    scale = task._scale((42, 70), "cpu")
    torch.testing.assert_close(scale, torch.tensor([55 / 69, 55 / 41]))


def test_correspondence_weight_adds_the_feature_loss_to_cotracker2s():
    batch = default_collate([SyntheticTracks(1, num_frames=4, height=56, width=56, num_tracks=8)[0]])
    torch.manual_seed(0)
    plain = _task()
    torch.manual_seed(0)
    with_aux = _task(correspondence_weight=0.5)
    assert "correspondence" not in plain.compute_loss(batch, "train")[0]
    losses, _ = with_aux.compute_loss(batch, "train")
    base, _ = plain.compute_loss(batch, "train")  # the same weights: CoTracker2's terms are the same
    torch.testing.assert_close(losses["flow"], base["flow"])
    assert losses["correspondence"] > 0
    torch.testing.assert_close(losses["loss"], base["loss"] + losses["correspondence"])
    losses["correspondence"].backward()  # it reaches the backbone, not the tracker
    head = with_aux.backbone.model.track_head.feature_extractor
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in head.parameters())
    assert all(p.grad is None for p in with_aux.tracker.parameters())
    for bad in (dict(correspondence_weight=-1.0), dict(correspondence_temperature=0.0),
                dict(feature_warmup_steps=-1)):
        with pytest.raises(ValueError, match="correspondence"):
            _task(**bad)


def test_feature_warmup_trains_the_features_alone_first(tmp_path):
    """``feature_warmup_steps``: the correspondence loss alone (the tracker untouched), then CoTracker2's losses."""
    scenes = [SyntheticTracks(2, num_frames=4, height=56, width=56, num_tracks=8)[i] for i in range(2)]
    torch.manual_seed(0)
    task = _task(feature_warmup_steps=2, optimizer=partial(torch.optim.AdamW, lr=1e-3, weight_decay=0.1),
                 log_images_every_n_epochs=0)
    tracker0 = {k: v.clone() for k, v in task.tracker.state_dict().items()}
    head0 = {k: v.clone() for k, v in task.backbone.model.track_head.state_dict().items()}
    logged = []

    class Record(L.Callback):
        def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
            logged.append(set(trainer.callback_metrics))

    def fit(steps: int, ckpt: str | None = None) -> None:
        trainer = L.Trainer(max_steps=steps, accelerator="cpu", logger=False, enable_progress_bar=False,
                            enable_model_summary=False, limit_val_batches=0, num_sanity_val_steps=0,
                            default_root_dir=str(tmp_path), callbacks=[Record()], enable_checkpointing=False)
        trainer.fit(task, SceneDataModule(train=scenes, val=scenes, frames=None, batch_size=1))

    fit(2)
    # Weight decay 0.1 would move any parameter the optimiser touched: the tracker got no gradient at all.
    assert all(torch.equal(v, tracker0[k]) for k, v in task.tracker.state_dict().items())
    assert any(not torch.equal(v, head0[k]) for k, v in task.backbone.model.track_head.state_dict().items())
    assert all("train/loss/correspondence" in keys and "train/loss/flow" not in keys for keys in logged)
    task.feature_warmup_steps = 0  # past the warm-up: CoTracker2's losses train the tracker
    fit(1)
    assert "train/loss/flow" in logged[-1]
    assert any(not torch.equal(v, tracker0[k]) for k, v in task.tracker.state_dict().items())


def test_visibility_threshold_passes_to_the_metrics():
    assert all(m.visibility_threshold == 0.9 for m in _task().metrics.values())  # CoTracker2's evaluator
    assert all(m.visibility_threshold == 0.5 for m in _task(visibility_threshold=0.5).metrics.values())
    task = _task()
    task.visibility_threshold = 0.25  # e.g. a benchmark scoring other thresholds: metrics and overlays alike
    assert task.visibility_threshold == 0.25 and all(m.visibility_threshold == 0.25 for m in task.metrics.values())
    with pytest.raises(ValueError, match="visibility_threshold"):
        task.visibility_threshold = 1.0


def _moving_task() -> TrackingTask:
    """An untrained tracker whose updates move points (not the zero-initialised "do not move" head)."""
    torch.manual_seed(0)
    return _task(zero_init_updates=False).eval()


def _cotracker_generators():
    """The seeded weight generator of ``tests/fixtures/make_cotracker_fixtures.py`` (no reference code needed)."""
    path = REPO / "tests" / "fixtures" / "make_cotracker_fixtures.py"
    spec = importlib.util.spec_from_file_location("make_cotracker_fixtures", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# The padded-tracks test's tracker weights: the CoTracker fixtures' generator (integer draws times powers of two,
# the same bits on every machine; its scales keep CoTracker2 from amplifying rounding) for SMALL_TRACKER's shapes.
SEEDED_TRACKER_SHA256 = "7306fd734b30805d289a4e71e59237303b0e8fd6edb6edd93392901549cb3f50"
PROBE_EPS = 1e-7  # the chaos probe: a relative change of the tracker's inputs of ~1 float32 ulp (2^-23)
MAX_ULPS = 128  # not chaotic: after every update the probe has moved the tracks by at most this many ulps
MARGIN = 16  # bound = MARGIN x the largest change of a few draws (the compared runs' rounding is one draw)


def _seeded_task() -> TrackingTask:
    """A task whose tracker moves points (tens of pixels) but does not amplify rounding (checked by the test)."""
    torch.manual_seed(0)
    task = _task(zero_init_updates=False).eval()
    gen = _cotracker_generators()
    weights = gen.seeded_weights({k: tuple(v.shape) for k, v in task.tracker.state_dict().items()}, 0)
    assert gen.sha256(weights) == SEEDED_TRACKER_SHA256, "the seeded generator's weights changed"
    missing, unexpected = task.tracker.load_state_dict(weights, strict=False)
    assert sorted(missing) == ["pos_emb", "time_emb"] and not unexpected  # the buffers are built, not drawn
    return task


def _ulp32(t: Tensor) -> float:
    top = t.detach().abs().max().float()
    return (torch.nextafter(top, torch.tensor(math.inf)) - top).item()


def _tracker_inputs(task: TrackingTask, video: Tensor) -> Tensor:
    """The fmaps ``task(video, ...)`` hands its tracker (the clip padded to whole windows, through VGGT)."""
    T = video.shape[1]
    pad = task.tracker.padded_length(T) - T
    return task.features(torch.cat([video, video[:, -1:].expand(-1, pad, -1, -1, -1)], dim=1)).float()


def _rounding_response(tracker, fmaps: Tensor, queries: Tensor, T: int, iters: int, eps: float, draws: int = 3):
    """The largest change, over ``draws`` draws of ``eps`` relative noise on ``fmaps``, of the tracks after every
    update of every window, of the output tracks and of the visibilities."""
    clean_tracks, clean_vis, clean = tracker.forward_fmaps(fmaps, queries, T, iters=iters, return_all=True)
    gen = torch.Generator().manual_seed(0)
    updates, tracks, vis = None, 0.0, 0.0
    for _ in range(draws):
        noisy = fmaps * (1 + eps * torch.randn(fmaps.shape, generator=gen))
        out_tracks, out_vis, out = tracker.forward_fmaps(noisy, queries, T, iters=iters, return_all=True)
        moved = [(a - b).abs().max().item() for wa, wb in zip(clean.coords, out.coords) for a, b in zip(wa, wb)]
        updates = moved if updates is None else [max(x, y) for x, y in zip(updates, moved)]
        tracks = max(tracks, (out_tracks - clean_tracks).abs().max().item())
        vis = max(vis, (out_vis - clean_vis).abs().max().item())
    return updates, tracks, vis, clean_tracks


def test_padded_tracks_do_not_change_real_tracks():
    """Padding a batch with invalid tracks (``track_valid`` False) changes the real tracks by rounding only.

    Asked of a tracker whose updates move points (median 27 px) but do not amplify rounding: a 1e-7 relative
    change of its input fmaps moves the tracks by at most ~25 ulps over the 2 windows x 6 updates (measured
    here: 3.8e-6 px after the first update, <= 1e-4 px after any). With PyTorch's default init
    (``_moving_task``) the same probe moves them by 35 px, so comparing two runs that round differently measures
    luck: it gave 0 px here and 37.5 px on an AMD EPYC.

    The compared runs differ in the tracker's inputs (VGGT's features of a batch of 2 or of 1 video: identical
    at this machine's defaults, up to 2.7e-7 relative through MKL's AVX2 / SSE4.2 code paths) and in the
    rounding of kernels run at other batch sizes. The bound is derived from both: ``MARGIN`` x the tracker's
    largest change under relative input noise as large as the measured input difference (at least 1e-7), or
    ``MARGIN`` ulps. Measured across 1 and 2 threads, ATen's AVX512 / AVX2 / scalar kernels and MKL's default /
    AVX2 / SSE4.2 / CBWR=COMPATIBLE code paths: bounds 5.5e-4 .. 1.2e-3 px and 1.4e-5 .. 3.5e-5 (vis); the real
    tracks moved by at most 9.3e-5 px and 2.2e-6 (0 px at this machine's defaults, and bit for bit nothing
    with the same padding in every video, where the tracker gets the unpadded call); the phantom points of
    unmasked padding move them by 1.34 px. Answer: padding, as TrackingTask masks it, changes nothing beyond
    rounding.
    """
    task = _seeded_task()
    torch.manual_seed(1)
    video = torch.rand(2, 6, 3, 56, 56)  # the tracker's 56x56 already: queries are not rescaled
    real = torch.tensor([[[0.0, 10.0, 12.0], [1.0, 30.0, 40.0], [3.0, 44.0, 20.0]],
                         [[0.0, 20.0, 22.0], [2.0, 15.0, 35.0], [0.0, 50.0, 5.0]]])
    padded = torch.cat([real, torch.zeros(2, 2, 3)], dim=1)  # the datasets' padding: query (0, 0, 0)
    T, iters = video.shape[1], task.eval_iters
    with torch.no_grad():
        fmaps = _tracker_inputs(task, video)
        updates, _, _, tracks = _rounding_response(task.tracker, fmaps, real, T, iters, PROBE_EPS)
        # Not chaotic: the probe stays at float32 rounding through every update.
        ulp = _ulp32(tracks)
        print("1e-7 probe, px moved after each update:", [f"{m:.2g}" for m in updates])
        assert max(updates) <= MAX_ULPS * ulp, f"the seeded tracker amplifies rounding: {updates} (ulp {ulp:.2g})"
        assert (tracks - real[:, None, :, 1:]).norm(dim=-1).median() > 5, "the tracker should move points"
        # The bound, from how much the compared runs' inputs differ and what the tracker makes of that.
        delta = max(((fmaps[b:b + 1] - _tracker_inputs(task, video[b:b + 1])).abs().max() / fmaps.abs().max()).item()
                    for b in range(2))
        _, track_change, vis_change, _ = _rounding_response(task.tracker, fmaps, real, T, iters, max(PROBE_EPS, delta))
        track_bound = MARGIN * max(track_change, ulp)
        vis_bound = MARGIN * max(vis_change, _ulp32(torch.ones(1)))

        unpadded = task(video, real)
        alone = [task(video[b:b + 1], real[b:b + 1]) for b in range(2)]
        # The same padding in every video (one tracker call) and different padding per video (one per video).
        same = task(video, padded, track_valid=torch.tensor([[True] * 3 + [False] * 2] * 2))
        mixed_q = torch.cat([padded[:1], torch.cat([real[1:], real[1:, :2]], dim=1)])
        mixed = task(video, mixed_q, track_valid=torch.tensor([[True] * 3 + [False] * 2, [True] * 5]))
        mixed_alone = task(video[1:], mixed_q[1:])
        phantom = task(video, padded)  # what the tracker did before: padded queries attended to

    errors = {}

    def check(name: str, got: tuple, want: tuple) -> None:
        errors[name] = ((got[0] - want[0]).abs().max().item(), (got[1] - want[1]).abs().max().item())
        assert errors[name][0] <= track_bound, f"{name}: tracks moved {errors[name][0]:.3g} px > {track_bound:.3g}"
        assert errors[name][1] <= vis_bound, f"{name}: visibility moved {errors[name][1]:.3g} > {vis_bound:.3g}"

    real_part = lambda out, rows=slice(None): (out[0][rows, :, :3], out[1][rows, :, :3])  # noqa: E731
    check("same padding vs unpadded batch", real_part(same), unpadded)  # the tracker gets the same call
    for b in range(2):
        check(f"same padding vs video {b} alone", real_part(same, slice(b, b + 1)), alone[b])
    check("mixed padding vs video 0 alone", real_part(mixed, slice(0, 1)), alone[0])
    check("unpadded row of a mixed batch vs alone", (mixed[0][1:], mixed[1][1:]), mixed_alone)
    print(f"input difference {delta:.2g}, bounds {track_bound:.2g} px / {vis_bound:.2g}; errors (px, vis):",
          {k: f"{t:.2g}, {v:.2g}" for k, (t, v) in errors.items()})
    # Padded tracks come back at their query position, invisible.
    assert (same[0][:, :, 3:] == 0).all() and (same[1][:, :, 3:] == 0).all()
    # The test has teeth: phantom corner points do move the real tracks when they take part in attention,
    # by far more than the bound.
    phantom_moved = (phantom[0][:, :, :3] - same[0][:, :, :3]).abs().max().item()
    assert phantom_moved > 100 * track_bound, f"phantom points moved real tracks by {phantom_moved:.3g} px only"

    # Training: the losses of a batch with padded tracks are those of the batch without them, up to CoTracker2's
    # division by the number of tracks N (padded ones included). The tracker gets the same call either way (the
    # padded tracks are dropped), so only the losses' reductions round differently: 1e-5 is ~80 ulps.
    sample = SyntheticTracks(2, num_frames=6, height=56, width=56, num_tracks=5, seed=3)
    batch = default_collate([sample[0], sample[1]])
    k = int(batch["valid"].any(1).sum(-1).min())
    keys = ("tracks", "visibility", "valid")
    trimmed = {**batch, "queries": batch["queries"][:, :k - 1], **{key: batch[key][:, :, :k - 1] for key in keys}}
    extra = {**batch, "queries": torch.cat([trimmed["queries"], torch.zeros(2, 3, 3)], dim=1),
             **{key: torch.cat([trimmed[key], torch.zeros_like(batch[key][:, :, :3])], dim=2) for key in keys}}
    with torch.no_grad():
        l_trim, _ = task.compute_loss(trimmed, "train")
        l_pad, _ = task.compute_loss(extra, "train")
    for key in ("loss", "flow", "visibility"):
        torch.testing.assert_close(l_pad[key] * (k + 2), l_trim[key] * (k - 1), rtol=1e-5, atol=1e-5)


class _FrameIdFeatures(torch.nn.Module):
    """A stub fnet: every feature of frame t is the frame's (constant) pixel value."""

    def forward(self, video):
        B, T = video.shape[:2]
        return video.mean(dim=(2, 3, 4)).reshape(B, T, 1, 1, 1).expand(B, T, 32, 14, 14)


def test_strided_backward_tracking_bookkeeping(monkeypatch):
    # A stub tracker: x = the frame's id as its features show it, y = the query frame it was given, visibility
    # 0.5 on the forward pass and 0.25 on the backward one (told apart by the first frame's id).
    task = _task(query_mode="strided").eval()
    T = 7
    video = (torch.arange(T, dtype=torch.float32) / 10).reshape(1, T, 1, 1, 1).expand(1, T, 3, 56, 56)

    def stub(fmaps, queries, num_frames, iters=None, return_all=False):
        frame_id = torch.round(fmaps[:, :num_frames, 0, 0, 0] * 10)  # [B, T]
        B, N = queries.shape[:2]
        x = frame_id[:, :, None].expand(B, num_frames, N)
        y = queries[:, None, :, 0].expand(B, num_frames, N)
        backward = frame_id[:, :1, None] > 0
        vis = torch.where(backward, 0.25, 0.5).expand(B, num_frames, N)
        return torch.stack([x, y], dim=-1), vis

    task.features = _FrameIdFeatures()
    monkeypatch.setattr(task.tracker, "forward_fmaps", stub)
    queries = torch.tensor([[[0.0, 5.0, 5.0], [3.0, 5.0, 5.0], [5.0, 5.0, 5.0], [6.0, 5.0, 5.0]]])
    tracks, vis = task(video, queries, backward_tracking=True)
    forward, _ = task(video, queries)
    t = torch.arange(T, dtype=torch.float32)[:, None]
    q = queries[0, :, 0][None]
    before = t < q
    # Re-reversed: every frame's prediction is the one made at that frame (x = its id) ...
    torch.testing.assert_close(tracks[0, :, :, 0], t.expand(T, 4))
    # ... from the backward pass (queried at T - 1 - t) strictly before the query frame, the forward one after.
    torch.testing.assert_close(tracks[0, :, :, 1], torch.where(before, T - 1 - q, q))
    torch.testing.assert_close(vis[0], torch.where(before, 0.25, 0.5))
    assert torch.equal(forward[0, :, :, 1], q.expand(T, 4))  # without it, the forward pass everywhere


def test_strided_evaluation_tracks_backward_and_checks_the_query_mode():
    task = _moving_task()
    task.query_mode = "strided"
    sample = SyntheticTracks(1, num_frames=8, height=56, width=56, num_tracks=6, seed=4, motion="rigid")[0]
    sample["query_mode"] = "strided"
    # Strided-style queries: every track queried at frame 4, where it is (assumed) seen.
    sample["queries"] = torch.cat([torch.full((6, 1), 4.0), sample["tracks"][4]], dim=1)
    batch = default_collate([sample])
    with torch.no_grad():
        _, out = task.compute_loss(batch, "test")
        forward = task(batch["video"], batch["queries"])
        inv_q = torch.cat([7 - batch["queries"][..., :1], batch["queries"][..., 1:]], dim=-1)
        backward = task(batch["video"].flip(1), inv_q)
    torch.testing.assert_close(out["tracks"][:, 4:], forward[0][:, 4:])
    torch.testing.assert_close(out["tracks"][:, :4], backward[0].flip(1)[:, :4])
    torch.testing.assert_close(out["visibility"][:, :4], backward[1].flip(1)[:, :4])
    # Frames before the query are tracked (they move), not the query position copied, nor the forward pass's.
    query_xy = batch["queries"][:, None, :, 1:]
    assert (out["tracks"][:, :4] - query_xy).abs().max() > 0.1
    assert (out["tracks"][:, :4] - forward[0][:, :4]).abs().max() > 0.1
    # The dataset's query mode must be the task's: an error naming both.
    with pytest.raises(ValueError, match=r"query_mode.*'first'.*'strided'"):
        task.compute_loss({**batch, "query_mode": ["first"]}, "val")
    task.compute_loss({**batch, "query_mode": ["first"]}, "train")  # training batches are not evaluated


# ------------------------------------------------------------------------------------------------ predict

def _small_overrides(tmp_path, extra: dict) -> str:
    """The tracking recipe made small (56x56, few tracks), a few steps, logs under ``tmp_path``."""
    run = tmp_path / "run"
    synth = lambda seed, n: {"class_path": "vggt_ft.tasks.tracking.SyntheticTracks",  # noqa: E731
                             "init_args": {"num_scenes": n, "num_frames": 4, "height": 56, "width": 56,
                                           "num_tracks": 8, "motion": "rigid", "seed": seed}}
    config = {
        "model": {"init_args": {"tracker": dict(SMALL_TRACKER, model_resolution=[56, 56])}},
        "data": {"init_args": {"train": synth(0, 4), "val": synth(100, 2)}},
        "trainer": {"max_steps": 2, "val_check_interval": 2, "limit_val_batches": 1, "log_every_n_steps": 1,
                    "enable_progress_bar": False, "default_root_dir": str(run),
                    "logger": [{"class_path": "lightning.pytorch.loggers.CSVLogger",
                                "init_args": {"save_dir": str(run), "name": "csv"}}],
                    "callbacks": [{"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                                   "init_args": {"dirpath": str(run / "checkpoints"), "save_last": True}}]},
    }
    for key, value in extra.items():
        node = config
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    path = tmp_path / f"small{len(list(tmp_path.glob('small*.yaml')))}.yaml"
    path.write_text(yaml.safe_dump(config))
    return str(path)


def test_predict_writes_npz_and_mp4(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    recipe = str(REPO / "recipes" / "tracking.yaml")
    assert main(["fit", recipe, _small_overrides(tmp_path, {})]) == 0
    ckpt = tmp_path / "run" / "checkpoints" / "last.ckpt"
    assert ckpt.is_file()

    # A user video: an MP4 at another size than the tracker's, tracked on a 3x3 query grid.
    frames = (np.random.default_rng(0).random((5, 48, 64, 3)) * 255).astype(np.uint8)
    write_mp4(tmp_path / "clip.mp4", frames, fps=5)
    out = tmp_path / "pred"
    predict = {"data.init_args.predict": {"class_path": "vggt_ft.tasks.tracking.VideoQueries",
                                          "init_args": {"paths": str(tmp_path / "clip.mp4"), "grid_size": 3}},
               "trainer.callbacks": [{"class_path": "vggt_ft.tasks.tracking.TrackWriter",
                                      "init_args": {"out_dir": str(out), "fps": 5}}]}
    assert main(["predict", recipe, _small_overrides(tmp_path, predict), "--ckpt_path", str(ckpt)]) == 0
    arrays = np.load(out / "clip.npz")
    assert arrays["tracks"].shape == (5, 9, 2) and arrays["visibility"].shape == (5, 9)
    assert arrays["queries"].shape == (9, 3) and np.isfinite(arrays["tracks"]).all()
    cap = cv2.VideoCapture(str(out / "clip.mp4"))
    count = 0
    while cap.read()[0]:
        count += 1
    assert count == 5 and cap.get(cv2.CAP_PROP_FRAME_WIDTH) >= 64


# The recipe's from-scratch aids and what each preset layered on it sets instead (a preset that inherited a
# from-scratch setting would train or score differently from what it says).
PRESET_SETTINGS = {
    "configs/paper/tracking-kubric.yaml": {"vis_weight": 10.0, "feature_norm": False, "feature_warmup_steps": 0,
                                           "correspondence_weight": 0.0, "visibility_threshold": 0.9,
                                           "lr_scheduler": "torch.optim.lr_scheduler.OneCycleLR"},
    "configs/cache/tracking-frozen.yaml": {"feature_warmup_steps": 0, "restarts": []},
}


def test_recipe_visibility_threshold_is_its_training_datas_occluded_fraction():
    """The recipe's threshold, derived (its header): under CoTracker2's balanced visibility loss a probability above
    the training entries' occluded fraction is a posterior above 1/2. Its training scenes, its loss's entries
    (valid, from each query's frame on): if the data changes, so must the threshold."""
    from vggt_ft.tasks.tracking.losses import query_frame_mask

    def build(node):  # the recipe's class_path / init_args node, as LightningCLI builds it
        if isinstance(node, list):
            return [build(v) for v in node]
        if not (isinstance(node, dict) and "class_path" in node):
            return node
        module, name = node["class_path"].rsplit(".", 1)
        kwargs = {k: build(v) for k, v in node.get("init_args", {}).items()}
        return getattr(importlib.import_module(module), name)(**kwargs)

    recipe = yaml.safe_load((REPO / "recipes" / "tracking.yaml").read_text())
    data = build(recipe["data"]["init_args"]["train"])
    visible = entries = 0
    for i in range(0, len(data), 8):  # every 8th scene: each generator in the recipe's proportion
        item = data[i]
        mask = query_frame_mask(item["queries"][None, :, 0], item["visibility"].shape[0])[0] & item["valid"]
        visible += int((item["visibility"] & mask).sum())
        entries += int(mask.sum())
    occluded = 1 - visible / entries  # measured: 0.25
    assert recipe["model"]["init_args"]["visibility_threshold"] == pytest.approx(occluded, abs=0.02)


def test_recipe_restarts_its_schedule_where_the_tracker_starts():
    model = yaml.safe_load((REPO / "recipes" / "tracking.yaml").read_text())["model"]["init_args"]
    assert model["feature_warmup_steps"] > 0
    assert model["lr_scheduler"]["init_args"]["restarts"] == [model["feature_warmup_steps"]]


@pytest.mark.parametrize("preset", sorted(PRESET_SETTINGS))
def test_presets_undo_the_recipes_from_scratch_phases(preset, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["fit", "tracking", preset, "--print_config"])
    assert exit_info.value.code in (0, None)
    model = yaml.safe_load(capsys.readouterr().out)["model"]["init_args"]
    scheduler = model["lr_scheduler"]
    got = {**model, "lr_scheduler": scheduler["class_path"], **scheduler.get("init_args", {})}
    for key, value in PRESET_SETTINGS[preset].items():
        assert got[key] == value, (preset, key, got[key])


# ------------------------------------------------------------------------------------------ learning check

HELD_OUT = dict(num_frames=8, height=112, width=112, num_tracks=64, texture_noise=0.2, seed=100000)  # 100000..
HELD_OUT_MARGIN = 0.05  # delta_avg above "points do not move": the "clear margin"
# Held-out test sets, each a dataset of `num_scenes` videos: the recipe's own generator (rigid, deforming),
# SpriteTracks (issue 30): the recipe's second generator, its all-identical frames and its constant shift, and
# PhotoWarpTracks: a third it never trains on, real photos under a moving camera (where ../shared/images is there:
# a bare clone has no photos).
HELD_OUT_SETS = {
    "rigid": ("SyntheticTracks", dict(HELD_OUT, motion="rigid")),
    "deform": ("SyntheticTracks", dict(HELD_OUT, motion="deform")),
    "sprites": ("SpriteTracks", dict(num_frames=24, seed=500000)),
    "identical": ("SpriteTracks", dict(num_frames=24, motion="identical", seed=600000)),
    "shift": ("SpriteTracks", dict(num_frames=24, motion="shift", shift=[1.5, 0.5], seed=700000)),
} | ({"photos": ("PhotoWarpTracks", dict(images=str(IMAGES), num_frames=24, seed=800000))} if IMAGES.is_dir() else {})
IDENTICAL_DRIFT_PX = 0.5  # issue 30: on identical frames every track stays within this of its query


def held_out(name: str, num_scenes: int):
    cls, kwargs = HELD_OUT_SETS[name]
    return getattr(__import__("vggt_ft.tasks.tracking", fromlist=[cls]), cls)(num_scenes, **kwargs)


def fit_recipe_and_score_held_out(tmp_path, num_scenes: int, *fit_flags: str) -> dict[str, tuple[dict, dict]]:
    """``vggt-ft fit tracking [fit_flags]``, then ``vggt-ft test`` of its last checkpoint on ``num_scenes`` videos
    of each of :data:`HELD_OUT_SETS`, never trained on; per set (its metrics, "points do not move"'s)."""
    run = tmp_path / "run"
    assert main(["fit", "tracking", f"--trainer.default_root_dir={run}", "--trainer.enable_progress_bar=false",
                 *fit_flags]) == 0
    results = {}
    for name, (cls, kwargs) in HELD_OUT_SETS.items():
        test_set = {"class_path": f"vggt_ft.tasks.tracking.{cls}", "init_args": dict(kwargs, num_scenes=num_scenes)}
        logs = tmp_path / f"test-{name}"
        overrides = tmp_path / f"{name}.yaml"
        overrides.write_text(yaml.safe_dump({
            "data": {"init_args": {"test": test_set}},
            "trainer": {"default_root_dir": str(run), "enable_progress_bar": False,
                        "logger": [{"class_path": "lightning.pytorch.loggers.CSVLogger",
                                    "init_args": {"save_dir": str(logs), "name": "csv"}}]}}))
        assert main(["test", "tracking", str(overrides), "--ckpt_path", str(run / "checkpoints" / "last.ckpt")]) == 0
        (metrics,) = logs.glob("csv/version_*/metrics.csv")
        (row,) = [r for r in csv.DictReader(metrics.open()) if r.get("test/AJ")]
        data = held_out(name, num_scenes)
        results[name] = ({k: float(row[f"test/{k}"]) for k in ("AJ", "delta_avg", "OA")},
                         static_baseline(data[i] for i in range(len(data))))
    return results


@torch.no_grad()
def drift_on_identical_frames(checkpoint, num_scenes: int) -> float:
    """The largest distance (px) of a visible point's predicted track from its query, on identical-frame videos."""
    from vggt_ft.export import load_task

    task = load_task(checkpoint).eval()
    worst = 0.0
    for sample in held_out("identical", num_scenes):
        keep = sample["valid"].any(0)
        queries = sample["queries"][keep]
        tracks, _ = task(sample["video"][None], queries[None])
        visible = sample["visibility"][:, keep]
        worst = max(worst, float((tracks[0] - queries[None, :, 1:]).norm(dim=-1)[visible].max()))
    return worst


def test_held_out_check_runs_the_recipe_and_scores_unseen_scenes(tmp_path, monkeypatch):
    """The harness of the long checks below, in a few steps: fit, test on each held-out set, baseline on the same."""
    monkeypatch.chdir(tmp_path)
    results = fit_recipe_and_score_held_out(tmp_path, 2, "--trainer.max_steps=2",
                                            "--model.init_args.feature_warmup_steps=1")
    assert set(results) == set(HELD_OUT_SETS)
    for name, (result, baseline) in results.items():
        assert all(math.isfinite(v) and 0 <= v <= 1 for v in (*result.values(), *baseline.values())), name
        assert set(result) == {"AJ", "delta_avg", "OA"}
        assert baseline["delta_avg"] == 1.0 if name == "identical" else baseline["delta_avg"] < 1, (name, baseline)
    assert math.isfinite(drift_on_identical_frames(tmp_path / "run" / "checkpoints" / "last.ckpt", 1))


@pytest.fixture(scope="module")
def shipped_recipe(tmp_path_factory):
    """``vggt-ft fit tracking`` exactly as shipped (its 4000 steps, ~77 minutes on 2 CPU cores), scored on 16
    videos of each held-out set: (its folder, the results), shared by the long checks."""
    tmp_path = tmp_path_factory.mktemp("shipped-tracking")
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(tmp_path)
        results = fit_recipe_and_score_held_out(tmp_path, 16)
    report = {m: ({k: round(r[k], 3) for k in ("AJ", "delta_avg", "OA")},
                  {k: round(b[k], 3) for k in ("AJ", "delta_avg", "OA")}) for m, (r, b) in results.items()}
    print(f"held-out (trained, points do not move): {report}")
    return tmp_path, results, report


@pytest.mark.long
def test_recipe_as_shipped_tracks_held_out_scenes(shipped_recipe):
    """Issue 13's check: on 16 rigid and 16 deforming scenes of its own generator it never trained on, its
    delta_avg beats "points do not move" by :data:`HELD_OUT_MARGIN`, and its AJ and OA beat that baseline's.
    Measured (the recipe's two generators and still clips on `tiny-p7`, issue 30): delta_avg +0.139 / +0.132 (rigid /
    deforming), AJ 0.204 / 0.179 against 0.109 / 0.094, OA 0.755 / 0.701 against 0.735 / 0.673; OA's margin is the
    thinnest. On `tiny`: +0.093 / +0.084.
    Issue 13's one-generator recipe: +0.065 / +0.063 (3000 steps fell short: +0.046 rigid)."""
    _, results, report = shipped_recipe
    for motion in ("rigid", "deform"):  # both scored before either is judged
        result, baseline = results[motion]
        assert result["delta_avg"] >= baseline["delta_avg"] + HELD_OUT_MARGIN, report
        assert result["AJ"] > baseline["AJ"], report
        assert result["OA"] > baseline["OA"], report


@pytest.mark.long
def test_recipe_as_shipped_tracks_videos_of_another_generator(shipped_recipe):
    """Issue 30's target: on held-out SpriteTracks videos (the recipe's second generator), their constant-shift
    variant and PhotoWarpTracks videos (a third, never trained on; where ../shared/images is there), delta_avg and
    AJ beat "points do not move" by :data:`HELD_OUT_MARGIN`; on identical frames no track moves more than
    :data:`IDENTICAL_DRIFT_PX` from its query. Not met yet (benchmarks/tracking_generalisation.py, measured on the
    recipe as shipped): shift (+0.451 delta_avg, +0.359 AJ) and photos (+0.249, +0.169) pass; sprites does not
    (delta_avg 0.469 against 0.490, AJ 0.318 against 0.302), nor identical frames (0.62 px median drift, 1.97 px
    95th percentile); the tracking recipe's header has the experiments."""
    folder, results, report = shipped_recipe
    drift = drift_on_identical_frames(folder / "run" / "checkpoints" / "last.ckpt", 16)
    for name in [n for n in ("sprites", "shift", "photos") if n in results]:
        result, baseline = results[name]
        assert result["delta_avg"] >= baseline["delta_avg"] + HELD_OUT_MARGIN, (name, report)
        assert result["AJ"] >= baseline["AJ"] + HELD_OUT_MARGIN, (name, report)
    assert drift <= IDENTICAL_DRIFT_PX, (drift, report)


@pytest.mark.slow
def test_learning_beats_points_do_not_move(tmp_path):
    """The issue's check: on a fixed synthetic set, delta_avg^vis after training beats "points do not move".

    Scored on the 8 scenes it trains on: this shows the whole pipeline (features, tracker, losses, optimiser)
    learns, not that it generalises. The held-out check (seeds never trained on, rigid and deforming scenes) is
    ``benchmarks/tracking_learning.py`` with the recipe's settings: 27 minutes on one CPU thread for +0.05
    delta_avg (the recipe's header has the numbers), too long for this suite, so this test keeps the fixed set.
    """
    L.seed_everything(0)
    rendered = SyntheticTracks(8, num_frames=8, height=56, width=56, num_tracks=16, motion="rigid", seed=0)
    scenes = [rendered[i] for i in range(len(rendered))]  # rendered once: a list serves as the dataset
    baseline = static_baseline(scenes)
    task = TrackingTask(tiny_backbone(), tracker=dict(SMALL_TRACKER, window_len=8), vis_weight=1.0,
                        optimizer=partial(torch.optim.AdamW, lr=2e-3, weight_decay=1e-5),
                        lr_scheduler=partial(WarmupCosine, warmup_steps=10, min_lr_ratio=0.05),
                        grad_clip={"*": 10.0}, log_images_every_n_epochs=0)
    dm = SceneDataModule(train=scenes, val=scenes, test=scenes, frames=None, batch_size=2)
    trainer = L.Trainer(max_steps=250, accelerator="cpu", logger=False, enable_checkpointing=False,
                        enable_progress_bar=False, enable_model_summary=False, limit_val_batches=0,
                        num_sanity_val_steps=0, default_root_dir=str(tmp_path))
    trainer.fit(task, dm)
    (result,) = trainer.test(task, datamodule=dm, verbose=False)
    assert {"test/AJ", "test/delta_avg", "test/OA"} <= set(result)
    print(f"learning check (fixed set): delta_avg {result['test/delta_avg']:.3f} "
          f"(static {baseline['delta_avg']:.3f}), AJ {result['test/AJ']:.3f} (static {baseline['AJ']:.3f}), "
          f"OA {result['test/OA']:.3f} (static {baseline['OA']:.3f})")
    assert result["test/delta_avg"] > baseline["delta_avg"] + 0.02, (result, baseline)
