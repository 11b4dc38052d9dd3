"""The CoTracker2 tracker: released state-dict layout, reference fixture, shapes, the video path, errors, loading."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from torch import nn

from conftest import need_shared
from vggt_ft.tasks.tracking.cotracker import (
    CheckpointMismatchError, CoTracker2Tracker, CoTrackerConfig, PerFrameEncoder, load_cotracker2_weights,
)


def tiny_file(name: str) -> Path:
    """A file of the shared ``cotracker2-tiny`` fixture (skips the test without ``../shared``)."""
    return need_shared("reference", "cotracker2-tiny", name)


CASES = Path(__file__).resolve().parent / "fixtures" / "cotracker"


def _fixture_generators():
    """The seeded generators of ``tests/fixtures/make_cotracker_fixtures.py`` (importable without the reference)."""
    path = CASES.parent / "make_cotracker_fixtures.py"
    spec = importlib.util.spec_from_file_location("make_cotracker_fixtures", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


GEN = _fixture_generators()


@pytest.fixture(scope="module")
def tiny_tracker():
    tracker = CoTracker2Tracker(CoTrackerConfig.from_file(tiny_file("config.json"))).eval()
    return load_cotracker2_weights(tracker, tiny_file("weights.safetensors"))


@pytest.fixture(scope="module")
def tiny_inputs():
    return load_file(str(tiny_file("inputs.safetensors")))


# ----------------------------------------------------------------------------------------------- config


def test_config_defaults_are_the_released_model_and_files_load():
    cfg = CoTrackerConfig()
    assert (cfg.window_len, cfg.stride, cfg.model_resolution, cfg.num_virtual_tracks) == (8, 4, (384, 512), 64)
    assert (cfg.hidden_size, cfg.space_depth, cfg.time_depth, cfg.num_heads, cfg.latent_dim) == (384, 6, 6, 8, 128)
    assert cfg.input_dim == 456


def test_shared_tiny_config_loads():
    tiny = CoTrackerConfig.from_file(tiny_file("config.json"))
    assert (tiny.model_resolution, tiny.num_virtual_tracks, tiny.time_depth, tiny.space_depth) == ((96, 128), 16, 1, 1)


def test_config_rejects_unknown_fields_and_bad_depths(tmp_path):
    path = tmp_path / "cfg.json"
    path.write_text(json.dumps({"window_len": 8, "windw_len": 8}))
    with pytest.raises(ValueError, match="windw_len"):
        CoTrackerConfig.from_file(path)
    with pytest.raises(ValueError, match="space_depth"):
        CoTrackerConfig(time_depth=6, space_depth=4)


# ------------------------------------------------------------------------------------- reference parity

# Measured here (torch 2.13 CPU, float32): coords max error 16.93 px, vis 0.067 (2 threads); 13.93 px / 0.096
# (1 thread); across thread counts 1..16, MKL_CBWR branches and ATen CPU capabilities the best is 9.9 px.
# Run side by side with the reference code (branch cotracker2v1_release) on the same machine and thread count,
# this tracker is bit-identical (max error 0.0 for coords, vis and every per-iteration training output,
# tiny and full-size configs). The fixture cannot be met because the seeded tiny tracker is chaotic
# (test below): a 1e-5 px float-rounding difference after the first update grows ~300x per update. So no test
# compares with its stored coords / vis (an expected failure that may pass proves nothing): the fixture is
# checked as one draw of our chaotic spread instead, and parity is proved on the non-chaotic cases below.


def test_tiny_fixture_tracker_is_chaotic(tiny_tracker, tiny_inputs):
    """Why the fixture is out of reach: 1e-7 relative noise on fmaps is invisible after the first window's
    first update (measured ~1e-5 px) and is pixels after its fourth."""
    fmaps, queries = tiny_inputs["fmaps"], tiny_inputs["queries"]
    noisy = fmaps * (1 + 1e-7 * torch.randn(fmaps.shape, generator=torch.Generator().manual_seed(0)))
    with torch.no_grad():
        clean, perturbed = (tiny_tracker.forward_fmaps(f, queries, 12, iters=4, return_all=True)[2].coords[0]
                            for f in (fmaps, noisy))
    growth = [(a - b).abs().max().item() for a, b in zip(clean, perturbed)]
    print("first window, |clean - perturbed| px per update:", growth)
    assert growth[0] < 1e-3 and growth[-1] > 0.1


def test_fixture_is_a_sample_of_our_chaotic_spread(tiny_tracker, tiny_inputs):
    """What the fixture can still prove: the reference's output is one draw of the spread that 1e-7 noise
    on fmaps gives our tracker. Measured (16 draws): median |z| 0.72 coords / 0.76 vis, max 2.9 / 3.0;
    dropping the time embedding gives median 11.8 (max 111), swapping the correlation window's axes 2.1 (230)."""
    expected = load_file(str(tiny_file("expected.safetensors")))
    fmaps, queries = tiny_inputs["fmaps"], tiny_inputs["queries"]
    gen = torch.Generator().manual_seed(0)
    draws = []
    with torch.no_grad():
        for _ in range(12):
            noisy = fmaps * (1 + 1e-7 * torch.randn(fmaps.shape, generator=gen))
            draws.append(tiny_tracker.forward_fmaps(noisy, queries, 12, iters=4))
    for i, name in enumerate(("coords", "vis")):
        stack = torch.stack([d[i] for d in draws])
        z = ((expected[name] - stack.mean(0)) / stack.std(0)).abs()
        print(f"{name}: median |z| {z.median().item():.2f}, max |z| {z.max().item():.2f}")
        assert z.median() < 1.5 and z.max() < 10, name


# Cases made on this machine by tests/fixtures/make_cotracker_fixtures.py with the reference code (branch
# cotracker2v1_release, eval mode, fnet stubbed to return the fmaps): the released architecture (6 + 6 blocks,
# 64 virtual tracks, 384x512, fmaps 96x128, 12 frames, 2 windows) and the tiny one (batch 2, 15 frames,
# 3 windows, queries up to t = 13, 16 tracks = 16 virtual tracks). Weights and fmaps come from the seeded
# generator (checked against the stored SHA-256), scaled so the tracker is not chaotic. Measured here
# (torch 2.13 CPU, fixtures made with 2 threads): our max error is 0.0 for coords, vis and every per-update
# window output at 2 threads; at 1 thread 9.2e-5 px / 1.1e-6 (full-size) and 0.0 (tiny). A 1e-7 relative
# change of the fmaps moves coords by 9.2e-5 px (full-size, ~3 float32 ulps of ~400 px) and 3.8e-5 px (tiny),
# vis by 1.7e-6 / 7.8e-7. The inputs the generator damps most (the flow-embedding columns) still matter:
# zeroing them moves full-size coords by 7.5e-2 px and vis by 1.1e-3.


def _reference_case(name: str, cache: dict = {}):  # noqa: B006 - one build per case and session
    if name not in cache:
        meta = json.loads((CASES / f"{name}.json").read_text())
        data = load_file(str(CASES / f"{name}.safetensors"))
        case = {k: meta[k] for k in ("config", "batch", "frames", "tracks", "iters", "seed")}
        assert meta["levels"] == GEN.LEVELS and meta["scales"] == GEN.SCALES, "generator settings changed"
        tracker = CoTracker2Tracker(CoTrackerConfig.from_dict(case["config"])).eval()
        shapes = {k: tuple(v.shape) for k, v in tracker.state_dict().items()}
        weights = GEN.seeded_weights(shapes, case["seed"])
        assert GEN.sha256(weights) == meta["weights_sha256"], f"{name}: regenerated weights differ from the fixture's"
        tracker.load_state_dict(weights, strict=False)  # the two buffers are our own
        fmaps = GEN.case_fmaps(case)
        assert GEN.sha256({"fmaps": fmaps}) == meta["fmaps_sha256"], f"{name}: regenerated fmaps differ"
        assert torch.equal(GEN.case_queries(case), data["queries"])
        with torch.no_grad():
            out = tracker.forward_fmaps(fmaps, data["queries"], case["frames"], iters=case["iters"], return_all=True)
        cache[name] = tracker, fmaps, case, data, out
    return cache[name]


REFERENCE_CASES = sorted(p.stem for p in CASES.glob("*.json"))


def test_reference_cases_cover_the_released_and_a_three_window_clip():
    assert REFERENCE_CASES == ["full-size", "tiny-3windows"]
    assert CoTrackerConfig.from_dict(json.loads((CASES / "full-size.json").read_text())["config"]) == CoTrackerConfig()
    tiny = json.loads((CASES / "tiny-3windows.json").read_text())
    assert CoTrackerConfig.from_dict(tiny["config"]).model_resolution == (96, 128)


@pytest.mark.parametrize("name", REFERENCE_CASES)
def test_parity_with_reference_cases(name):
    _, _, case, data, (coords, vis, windows) = _reference_case(name)
    errors = {"coords": (coords - data["coords"]).abs().max().item(), "vis": (vis - data["vis"]).abs().max().item()}
    assert torch.equal(windows.valid, data["valid"].bool())
    assert len(windows.coords) == len({k.split(".")[0] for k in data if k.startswith("window")})
    for w, (window_coords, window_vis) in enumerate(zip(windows.coords, windows.vis)):
        assert len(window_coords) == case["iters"]
        for i, c in enumerate(window_coords):
            errors[f"window{w}.coords{i}"] = (c - data[f"window{w}.coords{i}"]).abs().max().item()
        errors[f"window{w}.vis"] = (window_vis - data[f"window{w}.vis"]).abs().max().item()
    print(f"{name} parity, max errors:", {k: f"{v:.3g}" for k, v in errors.items()})
    for key, err in errors.items():
        assert err <= (1e-4 if key.endswith("vis") else 1e-3), f"{name}: {key} max error {err:.3g}"
    # The case is not trivial: tracks move and visibilities spread.
    moved = (coords - data["queries"][:, None, :, 1:]).norm(dim=-1)[windows.valid]
    assert moved.median() > 2 and vis[windows.valid].std() > 0.05


@pytest.mark.parametrize("name", REFERENCE_CASES)
def test_reference_cases_are_not_chaotic(name):
    """Unlike the shared tiny fixture, 1e-7 relative noise on the fmaps stays at float32 rounding."""
    tracker, fmaps, case, data, (coords, vis, _) = _reference_case(name)
    noisy = fmaps * (1 + 1e-7 * torch.randn(fmaps.shape, generator=torch.Generator().manual_seed(0)))
    with torch.no_grad():
        coords_n, vis_n = tracker.forward_fmaps(noisy, data["queries"], case["frames"], iters=case["iters"])
    moved, vis_moved = (coords - coords_n).abs().max().item(), (vis - vis_n).abs().max().item()
    print(f"{name}: 1e-7 fmaps noise moves coords {moved:.3g} px, vis {vis_moved:.3g}")
    assert moved < 2e-4 and vis_moved < 1e-5


# --------------------------------------------------------------------------------------- layout, shapes


def test_full_size_state_dict_is_the_released_one_minus_fnet():
    names = need_shared("reference", "cotracker2-state-dict.json")
    released = [(k, s) for k, s in json.loads(names.read_text()) if not k.startswith("fnet.")]
    with torch.device("meta"):
        tracker = CoTracker2Tracker()
    ours = [(k, list(v.shape)) for k, v in tracker.state_dict().items()]
    assert ours == released


def test_tiny_state_dict_is_the_fixture_order_minus_fnet(tiny_tracker):
    order = [k for k, _ in json.loads(tiny_file("state-dict-order.json").read_text()) if not k.startswith("fnet.")]
    assert list(tiny_tracker.state_dict()) == order
    # The embedding buffers we build are exactly the stored ones.
    fresh = CoTracker2Tracker(tiny_tracker.config)
    assert torch.equal(fresh.pos_emb, tiny_tracker.pos_emb) and torch.equal(fresh.time_emb, tiny_tracker.time_emb)


def test_full_size_tracker_runs_and_shapes():
    tracker = CoTracker2Tracker().eval()
    B, T, N = 2, 10, 5  # 10 frames: padded to 16, windows at 0 and 4
    fmaps = torch.randn(B, tracker.padded_length(T), 128, 12, 16)
    queries = torch.cat([torch.randint(0, T, (B, N, 1)).float(), torch.rand(B, N, 2) * torch.tensor([63.0, 47.0])], -1)
    with torch.no_grad():
        coords, vis, windows = tracker.forward_fmaps(fmaps, queries, T, iters=2, return_all=True)
    assert coords.shape == (B, T, N, 2) and vis.shape == (B, T, N)
    assert torch.isfinite(coords).all() and ((vis > 0) & (vis < 1)).all()
    assert windows.starts == [0, 4]
    assert [len(w) for w in windows.coords] == [2, 2]
    assert [tuple(w[-1].shape) for w in windows.coords] == [(B, 8, N, 2), (B, 6, N, 2)]
    assert [tuple(v.shape) for v in windows.vis_logits] == [(B, 8, N), (B, 6, N)]
    assert windows.valid.shape == (B, T, N) and windows.valid.dtype == torch.bool
    # The last window's final estimate is the output for its frames; the first window's for frames 0..3.
    assert torch.equal(coords[:, 4:], windows.coords[1][-1])
    assert torch.equal(coords[:, :4], windows.coords[0][-1][:, :4])
    assert torch.allclose(vis[:, 4:], torch.sigmoid(windows.vis_logits[1]))


def test_training_path_backpropagates(tiny_tracker, tiny_inputs):
    tracker = CoTracker2Tracker(tiny_tracker.config)
    tracker.load_state_dict(tiny_tracker.state_dict())
    tracker.train()
    _, _, windows = tracker.forward_fmaps(tiny_inputs["fmaps"], tiny_inputs["queries"], 12, iters=2,
                                          return_all=True)
    loss = sum(c.abs().mean() for w in windows.coords for c in w) + sum(v.mean() for v in windows.vis_logits)
    loss.backward()
    for name in ("updateformer.input_transform.weight", "updateformer.flow_head.weight",
                 "track_feat_updater.0.weight", "vis_predictor.0.weight", "updateformer.virual_tracks"):
        grad = tracker.get_parameter(name).grad
        assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0, name


# ------------------------------------------------------------------------------------------- video path


def test_forward_video_matches_forward_fmaps(tiny_tracker):
    seen = {}

    class Toy(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = nn.Conv2d(3, 128, kernel_size=4, stride=4)

        def forward(self, x):
            seen["input"] = x
            return self.conv(x)

    fnet = PerFrameEncoder(Toy(), signed=True)
    T = 10
    video = torch.rand(1, T, 3, 96, 128)
    queries = torch.tensor([[[0.0, 10.0, 20.0], [3.0, 100.5, 60.25], [9.0, 64.0, 48.0]]])
    with torch.no_grad():
        coords, vis = tiny_tracker(video, queries, fnet, iters=2)
        padded = torch.cat([video, video[:, -1:].expand(-1, 6, -1, -1, -1)], dim=1)
        ref_coords, ref_vis = tiny_tracker.forward_fmaps(fnet(padded), queries, T, iters=2)
    assert seen["input"].shape == (16, 3, 96, 128)  # padded to two whole windows, frames flattened
    assert torch.equal(seen["input"][T:], (2 * video[0, -1:] - 1).expand(6, -1, -1, -1))  # last frame repeated
    assert torch.equal(coords, ref_coords) and torch.equal(vis, ref_vis)


# ---------------------------------------------------------------------------------------------- errors


def test_bad_inputs_raise_naming_the_shape(tiny_tracker, tiny_inputs):
    fmaps, queries = tiny_inputs["fmaps"], tiny_inputs["queries"]
    with pytest.raises(ValueError, match=r"queries: expected .*\(1, 10, 2\)"):
        tiny_tracker.forward_fmaps(fmaps, queries[..., :2], 12)
    with pytest.raises(ValueError, match=r"fmaps: expected .*\(1, 16, 64, 24, 32\)"):
        tiny_tracker.forward_fmaps(fmaps[:, :, :64], queries, 12)
    with pytest.raises(ValueError, match=r"fmaps: expected 16 frames"):
        tiny_tracker.forward_fmaps(fmaps[:, :12], queries, 12)
    late = queries.clone()
    late[0, 3, 0] = 12.0
    with pytest.raises(ValueError, match=r"queries: t .*shape \(1, 10\).*\[0, 12\)"):
        tiny_tracker.forward_fmaps(fmaps, late, 12)
    with pytest.raises(ValueError, match="num_frames"):
        tiny_tracker.forward_fmaps(fmaps[:, :8], queries.clamp(max=3), 4)
    with pytest.raises(ValueError, match="iters"):
        tiny_tracker.forward_fmaps(fmaps, queries, 12, iters=0)
    with pytest.raises(ValueError, match=r"video: expected .*\(1, 12, 96, 128\)"):
        tiny_tracker(torch.rand(1, 12, 96, 128), queries, PerFrameEncoder(nn.Identity()))
    with pytest.raises(ValueError, match=r"fnet output: expected \[1, 16, 128, 24, 32\]"):
        tiny_tracker(torch.rand(1, 12, 3, 96, 128), queries, PerFrameEncoder(nn.Identity()))


# --------------------------------------------------------------------------------------------- loading


def test_load_weights_drops_fnet_casts_float16_and_reads_pth(tiny_tracker, tmp_path):
    state = load_file(str(tiny_file("weights.safetensors")))
    assert state["norm.weight"].dtype == torch.float16
    state["fnet.conv1.weight"] = torch.zeros(64, 3, 7, 7)  # the released checkpoint's encoder is ignored
    path = tmp_path / "cotracker2.pth"
    torch.save({"model": state}, path)
    tracker = load_cotracker2_weights(CoTracker2Tracker(tiny_tracker.config), path)
    assert tracker.norm.weight.dtype == torch.float32
    for key, value in tiny_tracker.state_dict().items():
        assert torch.equal(tracker.state_dict()[key], value), key


def test_load_weights_into_a_meta_tracker(tiny_tracker):
    with torch.device("meta"):
        tracker = CoTracker2Tracker(tiny_tracker.config)
    load_cotracker2_weights(tracker, tiny_file("weights.safetensors"))
    assert not any(t.is_meta for t in tracker.state_dict().values())
    assert torch.equal(tracker.pos_emb, tiny_tracker.pos_emb)


def test_load_weights_lists_missing_and_unexpected_keys(tiny_tracker):
    state = dict(tiny_tracker.state_dict())
    del state["updateformer.flow_head.bias"]
    state["updateformer.extra"] = torch.zeros(1)
    with pytest.raises(CheckpointMismatchError, match=r"missing keys: updateformer\.flow_head\.bias") as err:
        load_cotracker2_weights(CoTracker2Tracker(tiny_tracker.config), state)
    assert "updateformer.extra" in str(err.value)
