"""Token merging in global attention (FastVGGT, ``vggt_ft.backbone.token_merging``): the exact path is untouched,
the layout keeps what FastVGGT keeps, and proportional attention over merged exact duplicates is exact attention."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from vggt_ft.backbone import VGGT, TokenMerging
from vggt_ft.backbone.layers import Block, rope_tables

SPECIAL = 5  # camera + 4 register tokens


@pytest.fixture(scope="module")
def tiny() -> VGGT:
    torch.manual_seed(0)
    return VGGT("tiny", enable_track=False).eval()


def test_ratio_zero_and_none_are_the_exact_path_bit_for_bit(tiny):
    images = torch.rand(1, 4, 3, 56, 70, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        exact = tiny(images)
        tiny.set_token_merging(TokenMerging(0.0))
        zero = tiny(images)
        tiny.set_token_merging(None)
    for key in _tensors(exact):
        assert torch.equal(exact[key], zero[key]), key


def _tensors(out: dict) -> list[str]:
    return [key for key, value in out.items() if isinstance(value, torch.Tensor)]


@pytest.mark.parametrize("grid_hw", [(4, 5), (3, 3), (6, 4)])
@pytest.mark.parametrize("stride", [1, 2, 3])
def test_layout_keeps_frame_zero_the_special_tokens_and_one_token_per_cell(grid_hw, stride):
    gh, gw = grid_hw
    S, P = 4, SPECIAL + gh * gw
    layout = TokenMerging(1.0, stride=stride, seed=3).layout(S, SPECIAL, grid_hw, torch.device("cpu"))
    both = torch.cat([layout.kept, layout.mergeable])
    assert torch.equal(both.sort().values, torch.arange(S * P)), "every token exactly once"
    kept = torch.zeros(S, P, dtype=torch.bool)
    kept.view(-1)[layout.kept] = True
    assert kept[0].all() and kept[:, :SPECIAL].all()
    cells = -(-gh // stride) * -(-gw // stride)
    for frame in range(1, S):
        grid = kept[frame, SPECIAL:].reshape(gh, gw)
        assert int(grid.sum()) == cells
        for y in range(0, gh, stride):
            for x in range(0, gw, stride):
                assert int(grid[y:y + stride, x:x + stride].sum()) == 1, (frame, y, x)
    again = TokenMerging(0.3, stride=stride, seed=3).layout(S, SPECIAL, grid_hw, torch.device("cpu"))
    assert torch.equal(again.kept, layout.kept), "the same cells at every call for a seed"


def _global_sequence(S: int, grid_hw: tuple[int, int], C: int, duplicate_frames: bool) -> torch.Tensor:
    """``[1, S * P, C]``: every frame the same tokens (so each mergeable token has an exact duplicate kept in
    frame 0 at its position, RoPE included), or all random."""
    g = torch.Generator().manual_seed(0)
    P = SPECIAL + grid_hw[0] * grid_hw[1]
    if duplicate_frames:
        return torch.randn(1, 1, P, C, generator=g).expand(1, S, P, C).reshape(1, S * P, C).clone()
    return torch.randn(1, S * P, C, generator=g)


@pytest.mark.parametrize("ratio", [0.4, 1.0])
@pytest.mark.parametrize("with_key_bias", [False, True])
def test_proportional_attention_over_merged_duplicates_is_exact_attention(ratio, with_key_bias):
    # n identical keys with identical values weigh exp(q.k + log n) in the softmax: merging exact duplicates into one
    # token with a log n bias changes nothing. Without the bias (FastVGGT's weighting) it does.
    torch.manual_seed(0)
    S, grid_hw, C = 4, (4, 4), 32
    block = Block(C, num_heads=4, qk_norm=True, init_values=0.01).eval()
    x = _global_sequence(S, grid_hw, C, duplicate_frames=True)
    ys, xs = torch.meshgrid(torch.arange(4), torch.arange(4), indexing="ij")
    pos = torch.cat([torch.zeros(SPECIAL, 2, dtype=torch.long), torch.stack([ys.flatten(), xs.flatten()], -1) + 1])
    rope = rope_tables(pos, C // 4, 100.0).repeat_tokens(S)
    bias = None
    if with_key_bias:
        bias = torch.randn(1, 1, x.shape[1] // S).expand(1, S, -1).reshape(1, -1).clone()
    with torch.no_grad():
        exact = block.attn(block.norm1(x), rope, bias)
        outputs = {}
        for proportional in (True, False):
            layout = TokenMerging(ratio, proportional=proportional).layout(S, SPECIAL, grid_hw, x.device)
            outputs[proportional] = block.attn(block.norm1(x), rope, bias, layout)
            assert layout.plan(block.norm1(x)).length < x.shape[1]
    torch.testing.assert_close(outputs[True], exact, atol=1e-5, rtol=1e-5)
    assert (outputs[False] - exact).abs().max() > 1e-3


def test_plan_merges_the_most_similar_tokens_and_unmerge_inverts_the_order():
    S, grid_hw, C = 3, (4, 4), 16
    x = _global_sequence(S, grid_hw, C, duplicate_frames=False)
    layout = TokenMerging(0.5).layout(S, SPECIAL, grid_hw, x.device)
    plan = layout.plan(x)
    unit = torch.nn.functional.normalize(x[0], dim=-1)
    similarity = (unit[layout.mergeable] @ unit[layout.kept].T).max(dim=-1).values
    merged = set(plan.merged[0].tolist())
    assert len(merged) == round(0.5 * layout.mergeable.numel())
    assert min(similarity[sorted(merged)]) >= max(similarity[plan.unmerged[0]])
    assert torch.equal(plan.counts[0].sum(), torch.tensor(float(layout.kept.numel() + len(merged))))
    # Merge a per-token value and unmerge it: a kept token gets the mean of itself and the tokens merged into it, a
    # merged token its kept token's value, an unmerged one itself.
    value = torch.randn(x.shape[1], dtype=torch.float64)
    restored = plan.unmerge(plan.merge(value[None, None, :, None])[:, 0], x.shape[1])[0, :, 0]
    groups = {int(k): [int(k)] for k in layout.kept}
    for source, target in zip(layout.mergeable[plan.merged[0]].tolist(), layout.kept[plan.target[0]].tolist()):
        groups[target].append(source)
    expected = value.clone()
    for members in groups.values():
        expected[members] = value[members].mean()
    torch.testing.assert_close(restored, expected, rtol=1e-12, atol=1e-12)
    assert sum(len(m) > 1 for m in groups.values()) > 0


def test_model_on_repeated_frames_with_proportional_merging_is_exact_attention_and_switches_off(tiny):
    # Five copies of one photo: every mergeable token has a (near-)duplicate kept in frame 0 (the seeded camera and
    # register tokens are ~1e-6), so proportional merging keeps VGGT's outputs; FastVGGT's weighting does not.
    images = torch.rand(1, 1, 3, 56, 70, generator=torch.Generator().manual_seed(2)).expand(1, 5, 3, 56, 70)
    with torch.no_grad():
        exact = tiny(images)
        merged = {}
        for proportional in (True, False):
            tiny.set_token_merging(TokenMerging(1.0, proportional=proportional))
            merged[proportional] = tiny(images)
        tiny.set_token_merging(None)
        again = tiny(images)
    for key in _tensors(exact):
        assert torch.equal(again[key], exact[key]), f"{key}: switching merging off restores the exact path"
    relative = {p: float((out["pose_enc"] - exact["pose_enc"]).abs().max() / exact["pose_enc"].abs().max())
                for p, out in merged.items()}
    assert relative[True] < 1e-5 and relative[False] > 1e-2, relative


def test_merging_is_inference_only_and_checks_its_arguments(tiny):
    tiny.set_token_merging(TokenMerging(0.5))
    try:
        with pytest.raises(RuntimeError, match="inference option"):
            tiny(torch.rand(1, 2, 3, 28, 28))
    finally:
        tiny.set_token_merging(None)
    for bad, match in (({"ratio": 1.5}, "ratio must be in"), ({"ratio": float("nan")}, "ratio must be in"),
                       ({"ratio": 0.5, "stride": 0}, "stride must be"), ({"ratio": 0.5, "start_block": -1}, "start_block")):
        with pytest.raises(ValueError, match=match):
            TokenMerging(**bad)
    with pytest.raises(ValueError, match="only"):
        tiny.set_token_merging(TokenMerging(0.5, start_block=tiny.aggregator.depth))


def test_infer_cli_merges_and_records_the_ratio(tmp_path):
    from vggt_ft.cli import main

    import cv2

    photos = tmp_path / "photos"
    photos.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(photos / f"{i}.png"), rng.integers(0, 255, (40, 56, 3), dtype=np.uint8))
    out = tmp_path / "scene.npz"
    argv = ["infer", str(photos), "--out", str(out), "--config", "tiny", "--size", "56", "--merge-ratio", "0.75",
            "--no-ply", "--no-cameras", "--no-glb", "--no-maps", "--device", "cpu"]
    assert main(argv) == 0
    assert float(np.load(out)["token_merge_ratio"]) == 0.75


def test_backbone_merges_in_eval_mode_only_and_training_stays_exact():
    """``VGGTBackbone(eval_token_merging=...)``: in train mode the forward (with gradients) is the exact one, bit
    for bit; in eval mode it merges (outputs close to, not equal to, the exact ones); back in train mode, exact
    again. Refused with a feature cache."""
    from vggt_ft.backbone import VGGTBackbone

    torch.manual_seed(0)
    exact = VGGTBackbone("tiny", heads=("camera", "depth"), trainable="full", verbose=False)
    merging = VGGTBackbone("tiny", heads=("camera", "depth"), trainable="full", verbose=False,
                           eval_token_merging=TokenMerging(0.75))
    merging.load_state_dict(exact.state_dict())
    images = torch.rand(1, 4, 3, 56, 56)
    for mode in (True, False, True):
        exact.train(mode), merging.train(mode)
        with torch.set_grad_enabled(mode):
            a, b = exact(images)["depth"], merging(images)["depth"]
        if mode:
            assert torch.equal(a, b) and b.requires_grad
        else:
            assert not torch.equal(a, b) and torch.allclose(a, b, rtol=0.2, atol=0.2)
    with pytest.raises(ValueError, match="eval_token_merging with backbone.cache"):
        VGGTBackbone("tiny", verbose=False, eval_token_merging=TokenMerging(0.5), cache=str(Path("unused")))


def test_validation_of_a_recipe_merges_and_its_training_does_not(tmp_path, monkeypatch):
    """`vggt-ft fit geometry --model.init_args.backbone.init_args.eval_token_merging.ratio=0.5`: the aggregator
    calls of validation (the sanity check and the one after the two steps, both without gradients) merge, and
    those of the two training steps (with gradients) do not."""
    from test_recipes import fast_overrides
    from vggt_ft.backbone.aggregator import Aggregator
    from vggt_ft.cli import main

    calls = []
    original = Aggregator.forward_tokens

    def spy(self, *args, **kwargs):
        calls.append((torch.is_grad_enabled(), self.token_merging is not None))
        return original(self, *args, **kwargs)

    monkeypatch.setattr(Aggregator, "forward_tokens", spy)
    run = tmp_path / "geometry"
    assert main(["fit", "geometry", fast_overrides(run, steps=2), f"--trainer.default_root_dir={run}",
                 "--model.init_args.backbone.init_args.eval_token_merging.ratio=0.5"]) == 0
    assert calls == [(False, True), (True, False), (True, False), (False, True)], calls
