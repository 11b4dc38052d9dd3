"""Our VGGT against outputs of the public reference implementation (float32, eval mode, CPU).

``shared/reference/parity-tiny`` is the contract fixture; ``tests/fixtures/reference`` holds more cases made
by ``tests/fixtures/make_reference_fixtures.py`` with the reference code (batch 2, 9 frames with DPT
chunking, portrait frames, img_size 224 with DINOv2's interpolation offset, aa_block_size 2 in global-first
order, a conv patch embed without QK-norm, the square no-interpolation path).

Every non-tracker output is held to ``1e-4 * (1 + |reference|)``: rounding moves them by ~1e-6.

The tracker is different. Its seeded weights (the shared fixture's and the cases') are chaotic: after the
first update, each update multiplies a rounding-sized change by 30-150, so the stored last-update outputs
(``track``, ``vis``, ``conf``) are one CPU's rounding. Measured here, a 1e-7 relative change of the tracker's
input feature maps moves the last tracks by 6.5e-3 px (``small-conv-noqknorm``), 2.8e-2 px
(``small-img224-aa2``) and 0.84 px (``tiny-b2-track-portrait``); running our code through ATen's AVX2 / scalar
kernels or MKL's AVX2 / SSE4.2 / CBWR code paths instead of AVX512 moves them from the stored values by as
much (up to 0.9 px), and another machine misses them by the same amounts while matching everything else.
They are therefore compared with nothing (a test shows they are chaotic). What is compared instead are the
tracker's outputs that rounding cannot reach: the tracks after the first and the second update and the
visibility / confidence of a one-update run (``<case>.tracker.safetensors``). Those files were made by our
code, not the reference's (``make_reference_fixtures.py certify``), on a machine where our last-update
outputs equal the reference's bit for bit; since a one-ulp difference in the first updates would have grown
to >= 1e-3 px by the last, that equality certifies them as the reference's values. Each is held to a bound
derived in the test from the tracker's measured response to input changes, after the test has shown that
it is not chaotic.

What this proves and what it does not: the first two updates and the visibility / confidence heads agree
with the reference within rounding, on any CPU. The later updates run the same code on chaotic inputs and
agree with the reference only where rounding agrees (on the machine that made the fixtures: bit for bit).
"""

from __future__ import annotations

import math
from functools import lru_cache
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file

from conftest import need_shared
from vggt_ft.backbone import VGGT, VGGTConfig, read_state_dict

FIXTURES = Path(__file__).resolve().parent / "fixtures" / "reference"
INPUT_KEYS = ("images", "query_points")
TRACK_KEYS = ("track", "vis", "conf")  # the tracker's last-update outputs: chaotic, never compared
CERTIFIED_KEYS = ("track_list.0", "track_list.1", "iters1.vis", "iters1.conf")

# The tracker's response to input changes, and the bounds derived from it.
PROBE_EPS = 1e-7  # the chaos probe: a relative change of the tracker's inputs of ~1 float32 ulp (2^-23)
# The largest relative difference of the tracker's input feature maps that we allow between two CPUs: 8x the
# largest measured here between ATen's AVX512 / AVX2 / scalar kernels and MKL's default / AVX2 /
# CBWR=COMPATIBLE code paths (1.3e-6; one thread or two make no difference on this machine).
CPU_EPS = 1e-5
MAX_ULPS = 128  # not chaotic: the probe moves an output by at most this many float32 ulps of its magnitude
MARGIN = 16  # bound = MARGIN x the largest change of DRAWS draws at CPU_EPS (one CPU's rounding is one draw)
DRAWS = 3


def shared_case(*parts: str) -> Path:
    """A file of the shared ``parity-tiny`` fixture (skips the test without ``../shared``)."""
    return need_shared("reference", "parity-tiny", *parts)


def stored_keys(case: str) -> set[str]:
    with safe_open(str(FIXTURES / f"{case}.safetensors"), "pt") as f:
        return set(f.keys()) - set(INPUT_KEYS)


CASES = sorted(p.name.removesuffix(".json") for p in FIXTURES.glob("*.json"))
DENSE_CASES = [c for c in CASES if stored_keys(c) - set(TRACK_KEYS)]  # cases storing non-tracker outputs
TRACK_CASES = [c for c in CASES if set(TRACK_KEYS) <= stored_keys(c)]


def case_weights(case: str) -> dict:
    weights = FIXTURES / f"{case}.weights.safetensors"
    return read_state_dict(weights if weights.exists() else shared_case("weights.safetensors"))


def build(config: VGGTConfig, weights: dict) -> VGGT:
    model = VGGT(config)
    model.load_state_dict({k: v.float() for k, v in weights.items()})
    return model.eval()


def run_ours(config: VGGTConfig, weights: dict, inputs: dict, expected: dict) -> dict:
    model = build(config, weights)
    layers = sorted(int(k.split(".")[1]) for k in expected if k.startswith("aggregated_tokens."))
    with torch.no_grad():
        return model(inputs["images"], inputs.get("query_points"), extra_layers=layers)


def pick(out: dict, key: str) -> torch.Tensor:
    name, _, idx = key.partition(".")
    if name in ("pose_enc_list", "track_list", "aggregated_tokens"):
        return out[name][int(idx)]
    return out[key]


def assert_close(got: torch.Tensor, want: torch.Tensor, key: str) -> None:
    """A non-tracker output within ``1e-4 * (1 + |reference|)``."""
    assert got.shape == want.shape, f"{key}: shape {tuple(got.shape)} != reference {tuple(want.shape)}"
    err = ((got - want).abs() / (1 + want.abs())).max().item()
    assert err <= 1e-4, f"{key}: max |ours - ref| / (1 + |ref|) = {err:.2e} (allowed 1e-4)"


def ulp32(t: torch.Tensor) -> float:
    """The float32 ulp at ``max |t|``: the least rounding can change an output by."""
    top = t.detach().abs().max().float()
    return (torch.nextafter(top, torch.tensor(math.inf)) - top).item()


# ----------------------------------------------------------------------------------- the tracker probe


def tracker_outputs(tracker, queries: torch.Tensor, fmaps: torch.Tensor, iters: int) -> dict[str, torch.Tensor]:
    """Every update's tracks, the last update's vis / conf and those of a one-update run, by fixture key."""
    tracks, vis, conf = tracker(queries, fmaps, iters)
    _, vis1, conf1 = tracker(queries, fmaps, 1)
    return {**{f"track_list.{i}": t for i, t in enumerate(tracks)}, "track": tracks[-1], "vis": vis, "conf": conf,
            "iters1.vis": vis1, "iters1.conf": conf1}


def response(tracker, queries: torch.Tensor, fmaps: torch.Tensor, iters: int, eps: float) -> dict[str, float]:
    """The largest change of every output over ``DRAWS`` draws of ``eps`` relative noise on ``fmaps``."""
    clean = tracker_outputs(tracker, queries, fmaps, iters)
    gen = torch.Generator().manual_seed(0)
    worst = dict.fromkeys(clean, 0.0)
    for _ in range(DRAWS):
        noisy = tracker_outputs(tracker, queries, fmaps * (1 + eps * torch.randn(fmaps.shape, generator=gen)), iters)
        for key, value in noisy.items():
            worst[key] = max(worst[key], (value - clean[key]).abs().max().item())
    return worst


def track_head_inputs(model: VGGT, images: torch.Tensor) -> torch.Tensor:
    """The feature maps the tracker consumes (``[B, S, C, H/2, W/2]``), as ``VGGT.forward`` computes them."""
    tokens, start = model.aggregator(images, layers=set(model.required_layers(with_track=True)))
    return model.track_head.feature_extractor(tokens, tuple(images.shape[-2:]), start)


@lru_cache(maxsize=None)
def probe(case: str) -> dict:
    """Our outputs for a track case (``VGGT.forward`` plus a one-update run) and the tracker's measured
    response to ``PROBE_EPS`` and ``CPU_EPS`` relative changes of its inputs."""
    data = load_file(str(FIXTURES / f"{case}.safetensors"))
    model = build(VGGTConfig.from_file(FIXTURES / f"{case}.json"), case_weights(case))
    images, queries = data["images"], data["query_points"]
    tracker, iters = model.track_head.tracker, model.track_head.iters
    with torch.no_grad():
        out = model(images, queries)
        fmaps = track_head_inputs(model, images)
        _, vis1, conf1 = tracker(queries, fmaps, 1)
        spread = {eps: response(tracker, queries, fmaps, iters, eps) for eps in (PROBE_EPS, CPU_EPS)}
    ours = {**{f"track_list.{i}": t for i, t in enumerate(out["track_list"])},
            **{k: out[k] for k in TRACK_KEYS}, "iters1.vis": vis1, "iters1.conf": conf1}
    return {"ours": ours, "stored": {k: data[k] for k in TRACK_KEYS}, "spread": spread, "iters": iters}


# ------------------------------------------------------------------------------------------ shared case


@pytest.fixture(scope="module")
def shared_outputs():
    config = VGGTConfig.from_file(shared_case("config.json"))
    expected = load_file(str(shared_case("expected.safetensors")))
    weights = read_state_dict(shared_case("weights.safetensors"))
    return run_ours(config, weights, load_file(str(shared_case("inputs.safetensors"))), expected), expected


def _shared_parity_keys() -> list:
    """The shared fixture's non-tracker outputs (read only when ``../shared`` is there)."""
    try:
        path = shared_case("expected.safetensors")
    except pytest.skip.Exception as skipped:
        return [pytest.param(None, marks=pytest.mark.skip(reason=skipped.msg), id="shared-missing")]
    with safe_open(str(path), "pt") as f:
        return sorted(k for k in f.keys() if k not in TRACK_KEYS)


def test_shared_fixture_config_loads_as_is():
    config = VGGTConfig.from_file(shared_case("config.json"))
    assert config.embed_dim == 64 and config.depth == 4 and config.patch_embed.depth == 2


def test_shared_fixture_outputs_cover_every_expected_key(shared_outputs):
    out, expected = shared_outputs
    for key in expected:
        pick(out, key)  # raises KeyError if an output is missing


@pytest.mark.parametrize("key", _shared_parity_keys())
def test_shared_fixture_parity(shared_outputs, key):
    out, expected = shared_outputs
    assert_close(pick(out, key), expected[key], key)


def test_shared_fixture_tracker_outputs_are_chaotic():
    """Why the shared fixture's ``track`` / ``vis`` / ``conf`` are not compared: its seeded tracker (the same
    weights as ``tiny-b2-track-portrait``, whose first updates are compared) turns a 1e-7 relative change of
    its input feature maps into ~0.7 px after 4 updates (the reference code run here misses the stored tracks
    by 0.6 px; run elsewhere, by 0.2-0.7 px)."""
    config = VGGTConfig.from_file(shared_case("config.json"))
    inputs = load_file(str(shared_case("inputs.safetensors")))
    expected = load_file(str(shared_case("expected.safetensors")))
    model = build(config, read_state_dict(shared_case("weights.safetensors")))
    with torch.no_grad():
        fmaps = track_head_inputs(model, inputs["images"])
        spread = response(model.track_head.tracker, inputs["query_points"], fmaps, model.track_head.iters, PROBE_EPS)
    print("parity-tiny: a 1e-7 change of the tracker's inputs moves", {k: f"{spread[k]:.3g}" for k in spread})
    assert spread["track"] > MAX_ULPS * ulp32(expected["track"]), "the tracks are not chaotic: compare them"


# ------------------------------------------------------------------------------------------ local cases


def test_reference_cases_cover_the_tracker_and_are_certified():
    assert TRACK_CASES == ["small-conv-noqknorm", "small-img224-aa2", "tiny-b2-track-portrait"]
    for case in TRACK_CASES:
        with safe_open(str(FIXTURES / f"{case}.tracker.safetensors"), "pt") as f:
            assert sorted(f.keys()) == sorted(CERTIFIED_KEYS), case
            assert "not the reference code" in f.metadata()["made_by"]


@pytest.mark.parametrize("case", DENSE_CASES)
def test_reference_cases(case):
    """Every stored non-tracker output (cameras, depth, points, aggregated tokens) at the tight bound."""
    config = VGGTConfig.from_file(FIXTURES / f"{case}.json")
    data = load_file(str(FIXTURES / f"{case}.safetensors"))
    inputs = {"images": data.pop("images")}  # no queries: the tracker's outputs are checked below
    data.pop("query_points", None)
    expected = {k: v for k, v in data.items() if k not in TRACK_KEYS}
    out = run_ours(config, case_weights(case), inputs, expected)
    for key, want in expected.items():
        assert_close(pick(out, key), want, f"{case}:{key}")


@pytest.mark.parametrize("case", TRACK_CASES)
def test_reference_tracker_first_updates(case):
    """The tracks after the first two updates and a one-update run's vis / conf against the certified
    reference values. Each must be non-chaotic here (a 1e-7 relative change of the tracker's inputs moves it
    by at most ``MAX_ULPS`` ulps) and is held to ``MARGIN`` x its largest change under ``CPU_EPS`` relative
    input noise (or ``MARGIN`` ulps, if larger).

    Measured here (1e-7 probe -> bound; px for tracks): update 1 moves 1 ulp (3.8e-6 .. 1.5e-5 px) -> bounds
    1.2e-4 .. 2.4e-4 px; update 2 moves 40-70 ulps (2.2e-4 .. 1.1e-3 px) -> bounds 5e-3 .. 2.2e-2 px; the
    one-update vis / conf move 1-4 ulps -> bounds 3e-5 .. 7e-5. Across ATen's AVX2 / scalar kernels and MKL's
    AVX2 / CBWR=COMPATIBLE / SSE4.2 code paths our outputs move from the certified values by at most 1.5e-5 px,
    1.2e-3 px and 4.2e-7: 6% of the bounds or less. The amplification is the flow embedding's: its sines turn
    flows into up to ~900 rad per feature pixel (scaling the flows it embeds by 0.01 makes every update,
    the last included, move by <= 2 ulps).

    Teeth, measured by patching our tracker: swapping the correlation window's axes or the flow embedding's
    sin / cos moves update 1 by 0.3-2.3 px, embedding 0.9x the flow moves update 2 by 0.6-1.3 px, dropping the
    track-feature update moves update 2 by 0.35-0.85 px, swapping the vis / conf heads moves vis by 0.17-0.58,
    and even tanh-approximated GELU in the feature update is caught in two of the three cases (~7e-5). Not
    caught: changes that stay at rounding through update 2 (dividing the raw flow by 512 instead of 518
    moves it by 1e-5 px); only a bit-identical last update, i.e. the fixtures' machine, sees those."""
    result = probe(case)
    certified = load_file(str(FIXTURES / f"{case}.tracker.safetensors"))
    report = {}
    for key in CERTIFIED_KEYS:
        want, got = certified[key], result["ours"][key]
        assert got.shape == want.shape, f"{case}:{key}: shape {tuple(got.shape)} != {tuple(want.shape)}"
        ulp = ulp32(want)
        probe_change = result["spread"][PROBE_EPS][key]
        assert probe_change <= MAX_ULPS * ulp, (
            f"{case}:{key} is chaotic here: a {PROBE_EPS:g} relative change of the tracker's inputs moves it by "
            f"{probe_change:.3g} ({probe_change / ulp:.0f} ulps, allowed {MAX_ULPS})")
        bound = MARGIN * max(result["spread"][CPU_EPS][key], ulp)
        err = (got - want).abs().max().item()
        report[key] = f"err {err:.3g}, probe {probe_change:.3g} ({probe_change / ulp:.0f} ulps), bound {bound:.3g}"
        assert err <= bound, f"{case}:{key}: max |ours - reference| = {err:.3g} > derived bound {bound:.3g}"
    print(case, report)
    # The case is not trivial: the tracks move in the first updates and the probabilities spread.
    queries = load_file(str(FIXTURES / f"{case}.safetensors"))["query_points"]
    moved = (certified["track_list.1"][:, 1:] - queries[:, None]).norm(dim=-1)
    assert moved.median() > 0.5
    assert certified["iters1.vis"].std() > 0.01 and certified["iters1.conf"].std() > 0.01


@pytest.mark.parametrize("case", TRACK_CASES)
def test_reference_tracker_last_update_is_chaotic(case):
    """Why the stored ``track`` / ``vis`` / ``conf`` are not compared: the probe moves the last update's tracks
    by more than ``MAX_ULPS`` ulps (measured across code paths: 770 .. 7e4 ulps, 2.9e-3 .. 1.1 px). ``vis`` and
    ``conf`` are read off the track features of that same update; where they saturate
    (``small-conv-noqknorm``'s vis is ~0.99) the sigmoid damps their spread, to as little as 3e-6 in one code
    path and 1e-4 in another: no bound derived on one machine covers another. Were the tracks non-chaotic,
    they would belong in the comparison above."""
    result = probe(case)
    changes = {k: result["spread"][PROBE_EPS][k] for k in TRACK_KEYS}
    print(case, f"after {result['iters']} updates a 1e-7 change moves", {k: f"{v:.3g}" for k, v in changes.items()},
          "; our distance from the stored values:",
          {k: f"{(result['ours'][k] - result['stored'][k]).abs().max().item():.3g}" for k in TRACK_KEYS})
    ulp = ulp32(result["stored"]["track"])
    assert changes["track"] > MAX_ULPS * ulp, f"{case}: the last update's tracks are not chaotic: compare them"
