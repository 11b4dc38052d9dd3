"""Trainable policies and LoRA: each policy trains exactly the parameters it names."""

from __future__ import annotations

import pytest
import torch

from vggt_ft.backbone import VGGT
from vggt_ft.backbone.lora import LoRALinear, merge_lora
from vggt_ft.backbone.trainable import LoRAConfig, set_trainable


def model() -> VGGT:
    torch.manual_seed(0)
    return VGGT("tiny", enable_track=False)


def trainable_names(m) -> set[str]:
    return {n for n, p in m.named_parameters() if p.requires_grad}


def test_frozen_trains_heads_only():
    m = model()
    summary = set_trainable(m, "frozen")
    names = trainable_names(m)
    assert names and not any(n.startswith("aggregator.") for n in names)
    assert "aggregator" in summary.frozen_modules
    assert summary.trainable == sum(p.numel() for n, p in m.named_parameters() if not n.startswith("aggregator."))


def test_full_trains_everything_but_the_mask_token():
    m = model()
    set_trainable(m, "full")
    assert trainable_names(m) == {n for n, _ in m.named_parameters()} - {"aggregator.patch_embed.mask_token"}


def test_last_k_unfreezes_the_last_alternating_blocks():
    m = model()
    set_trainable(m, "last_k", last_k=1)
    agg = {n for n in trainable_names(m) if n.startswith("aggregator.")}
    assert agg and all(n.startswith(("aggregator.frame_blocks.3.", "aggregator.global_blocks.3.")) for n in agg)
    with pytest.raises(ValueError, match="last_k must be in 1..4"):
        set_trainable(model(), "last_k", last_k=5)


def test_patterns_select_by_glob_and_fail_on_no_match():
    m = model()
    set_trainable(m, "patterns", patterns=["aggregator.*.norm1.*", "aggregator.camera_token"])
    agg = {n for n in trainable_names(m) if n.startswith("aggregator.")}
    assert "aggregator.camera_token" in agg and all(n.endswith(("norm1.weight", "norm1.bias", "camera_token")) for n in agg)
    with pytest.raises(ValueError, match="'aggregator.nothing.*' matches no parameter"):
        set_trainable(model(), "patterns", patterns=["aggregator.nothing.*"])


def test_lora_trains_adapters_only_and_keeps_reference_names():
    m = model()
    before = set(m.state_dict())
    summary = set_trainable(m, "lora", lora=LoRAConfig(rank=2, targets=["qkv", "mlp"]))
    names = trainable_names(m)
    backbone = {n for n in names if n.startswith(("aggregator.", "camera_head.trunk."))}
    assert backbone and all(n.endswith(("lora_A", "lora_B")) for n in backbone)
    assert any(n.startswith("camera_head.trunk.") for n in backbone)
    assert before <= set(m.state_dict())  # the reference names are all still there
    assert summary.trainable < summary.total
    with pytest.raises(ValueError, match="unknown LoRA targets"):
        set_trainable(model(), "lora", lora=LoRAConfig(targets=["q"]))


def test_lora_starts_as_identity_and_merges_exactly():
    m, x = model().eval(), torch.rand(1, 2, 3, 28, 42)
    with torch.no_grad():
        ref = m(x)["depth"]
    set_trainable(m, "lora", lora=LoRAConfig(rank=2))
    with torch.no_grad():
        assert torch.equal(m(x)["depth"], ref)  # B = 0 at init
        for mod in m.modules():
            if isinstance(mod, LoRALinear):
                mod.lora_B.normal_(std=0.05)
        adapted = m(x)["depth"]
    assert not torch.allclose(adapted, ref)
    assert merge_lora(m) > 0 and not any(isinstance(mod, LoRALinear) for mod in m.modules())
    fresh = VGGT("tiny", enable_track=False).eval()
    fresh.load_state_dict(m.state_dict())  # plain VGGT names again, strict
    with torch.no_grad():
        torch.testing.assert_close(fresh(x)["depth"], adapted, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("policy, kwargs", [("frozen", {}), ("full", {}), ("last_k", {"last_k": 2}),
                                            ("patterns", {"patterns": ["aggregator.global_blocks.*"]}),
                                            ("lora", {"lora": LoRAConfig(rank=2)})])
def test_only_trainable_parameters_receive_gradients(policy, kwargs):
    m = model().train()
    set_trainable(m, policy, **kwargs)
    out = m(torch.rand(1, 2, 3, 28, 28))
    (out["depth"].mean() + out["pose_enc"].mean()).backward()
    got = {n for n, p in m.named_parameters() if p.grad is not None}
    assert got <= trainable_names(m) and got
