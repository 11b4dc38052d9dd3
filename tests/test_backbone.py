"""The backbone's contracts beyond parity: manifest, configs, weights sources, inputs, efficiency switches."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import save_file

from conftest import REPO, need_shared
from vggt_ft.backbone import VGGT, CheckpointMismatchError, VGGTConfig, available_presets


@pytest.fixture(scope="module")
def manifest():
    return json.loads(need_shared("reference", "vggt-1b-state-dict.json").read_text())


def tiny_model(**kwargs) -> VGGT:
    torch.manual_seed(0)
    return VGGT("tiny", **kwargs).eval()


def frames(B=1, S=2, H=42, W=56) -> torch.Tensor:
    return torch.rand(B, S, 3, H, W, generator=torch.Generator().manual_seed(1))


# ---------------------------------------------------------------------------------------------- manifest
def test_vggt_1b_state_dict_matches_the_release_manifest(manifest):
    MANIFEST = manifest
    with torch.device("meta"):
        model = VGGT("vggt-1b")
    ours = {k: list(v.shape) for k, v in model.state_dict().items()}
    assert set(ours) == set(MANIFEST), (sorted(set(MANIFEST) - set(ours))[:10], sorted(set(ours) - set(MANIFEST))[:10])
    assert ours == MANIFEST
    assert len(ours) == 1797
    assert sum(p.numel() for p in model.state_dict().values()) == 1_256_537_516


def test_vggt_1b_preset_equals_the_reference_config():
    ref = json.loads(need_shared("reference", "vggt-1b-config.json").read_text())
    assert VGGTConfig.from_preset("vggt-1b").to_dict() == VGGTConfig.from_dict(ref).to_dict()
    assert VGGTConfig.from_preset("vggt-1b") == VGGTConfig()  # the dataclass defaults are VGGT-1B


# ---------------------------------------------------------------------------------------------- config
@pytest.mark.parametrize("preset", available_presets())
def test_every_preset_builds_on_meta(preset):
    with torch.device("meta"):
        VGGT(preset)


def test_config_yaml_and_json_agree(tmp_path):
    cfg = VGGTConfig.from_preset("tiny")
    (tmp_path / "c.json").write_text(json.dumps(cfg.to_dict()))
    assert VGGTConfig.from_file(tmp_path / "c.json") == cfg


@pytest.mark.parametrize("bad, message", [
    ({"embed_dimm": 64}, "unknown field(s) ['embed_dimm']"),
    ({"patch_embed": {"kind": "vit"}}, "config.patch_embed.kind: expected one of"),
    ({"depth": "4"}, "config.depth: expected int"),
    ({"dense_head": {"intermediate_layer_idx": [0, 1, 2, 30]}}, "must lie in [0, 24)"),
    ({"embed_dim": 64}, "patch_embed.embed_dim (1024) must equal embed_dim (64)"),
    ({"aa_order": ["frame", "frame"]}, "aa_order"),
])
def test_bad_config_fields_name_the_field(bad, message):
    with pytest.raises(ValueError) as err:
        VGGTConfig.from_dict(bad)
    assert message in str(err.value)


def test_unknown_preset_lists_the_available_ones():
    with pytest.raises(ValueError, match="available: .*tiny"):
        VGGTConfig.from_preset("huge")


# ---------------------------------------------------------------------------------------------- weights
@pytest.fixture(scope="module")
def saved_tiny(tmp_path_factory):
    model = tiny_model()
    d = tmp_path_factory.mktemp("weights")
    sd = {k: v.contiguous() for k, v in model.state_dict().items()}
    save_file(sd, str(d / "model.safetensors"))
    torch.save(sd, d / "model.pt")
    torch.save({"model": sd}, d / "train.pth")
    save_file({k: v.half() for k, v in sd.items()}, str(d / "half.safetensors"))
    save_file({k: v.bfloat16() for k, v in sd.items()}, str(d / "bf16.safetensors"))
    return model, d


@pytest.mark.parametrize("name", ["model.safetensors", "model.pt", "train.pth", "."])
def test_from_pretrained_local_sources(saved_tiny, name):
    model, d = saved_tiny
    loaded = VGGT.from_pretrained(d / name, config="tiny").eval()
    x = frames()
    with torch.no_grad():
        a, b = model(x), loaded(x)
    assert torch.equal(a["depth"], b["depth"]) and torch.equal(a["pose_enc"], b["pose_enc"])
    assert not any(t.is_meta for t in loaded.state_dict().values())
    assert not loaded.aggregator.patch_embed.mask_token.requires_grad


@pytest.mark.parametrize("name, stored, dtype", [("half.safetensors", torch.float16, torch.float32),
                                                 ("bf16.safetensors", torch.bfloat16, torch.float32),
                                                 ("model.safetensors", torch.float32, torch.bfloat16)])
def test_weights_are_cast_on_load(saved_tiny, name, stored, dtype):
    model, d = saved_tiny
    loaded = VGGT.from_pretrained(d / name, config="tiny", dtype=dtype)
    assert all(p.dtype == dtype for p in loaded.aggregator.parameters())
    # The heads stay float32 (where the reference computes them), whatever the file and the aggregator hold.
    assert all(p.dtype == torch.float32 for n, p in loaded.named_parameters() if not n.startswith("aggregator."))
    for name_ in ("aggregator.camera_token", "camera_head.embed_pose.weight"):
        ref, got = model.get_parameter(name_), loaded.get_parameter(name_)
        assert torch.equal(got, ref.to(stored).to(got.dtype))


def test_bfloat16_aggregator_weights_run_inference_close_to_float32(saved_tiny):
    """``from_pretrained(dtype=torch.bfloat16)``: half the aggregator's bytes, no autocast needed, heads in float32."""
    model, d = saved_tiny
    half = VGGT.from_pretrained(d / "model.safetensors", config="tiny", dtype=torch.bfloat16).eval()
    x, queries = frames(), torch.tensor([[[10.0, 12.0], [30.0, 20.0]]])
    with torch.no_grad():
        ref, out = model.eval()(x, queries), half(x, queries)
    for key in ("pose_enc", "depth", "world_points", "track"):
        assert out[key].dtype == torch.float32
        err = ((out[key] - ref[key]).abs() / (1 + ref[key].abs())).max()
        assert 0 < err < 0.05, (key, err)  # bfloat16 keeps 8 bits of mantissa: ~0.4 % per rounding


def test_disabled_heads_drop_their_checkpoint_tensors(saved_tiny):
    _, d = saved_tiny
    model = VGGT.from_pretrained(d / "model.safetensors", config="tiny", enable_track=False, enable_point=False)
    assert model.track_head is None and model.point_head is None


def test_mismatched_checkpoint_lists_the_offending_keys(saved_tiny, tmp_path):
    model, _ = saved_tiny
    sd = {k: v.contiguous() for k, v in model.state_dict().items()}
    del sd["camera_head.empty_pose_tokens"]
    sd["extra.weight"] = torch.zeros(1)
    sd["aggregator.camera_token"] = torch.zeros(1, 2, 1, 7)
    save_file(sd, str(tmp_path / "bad.safetensors"))
    with pytest.raises(CheckpointMismatchError) as err:
        VGGT.from_pretrained(tmp_path / "bad.safetensors", config="tiny")
    text = str(err.value)
    assert "1 missing keys: camera_head.empty_pose_tokens" in text
    assert "1 unexpected keys: extra.weight" in text
    assert "aggregator.camera_token: checkpoint (1, 2, 1, 7) vs model (1, 2, 1, 64)" in text


def test_tiny_weights_do_not_fit_the_1b_model(saved_tiny):
    _, d = saved_tiny
    with pytest.raises(CheckpointMismatchError, match="wrong shapes"):
        VGGT.from_pretrained(d / "model.safetensors")  # default config: VGGT-1B


def test_hub_id_offline_says_what_to_download():
    with pytest.raises(FileNotFoundError) as err:
        VGGT.from_pretrained("facebook/VGGT-1B")
    text = str(err.value)
    assert "https://huggingface.co/facebook/VGGT-1B/resolve/main/model.safetensors" in text
    assert "local path" in text


def test_hub_id_goes_through_huggingface_hub(saved_tiny, monkeypatch):
    _, d = saved_tiny
    calls = []

    def fake_download(repo_id, filename, local_files_only=False):
        from huggingface_hub.errors import LocalEntryNotFoundError

        calls.append((repo_id, filename, local_files_only))
        if local_files_only:
            raise LocalEntryNotFoundError("not in the cache")
        return str(d / filename)

    monkeypatch.setattr("huggingface_hub.hf_hub_download", fake_download)
    monkeypatch.setattr("vggt_ft.backbone.weights._hub_unreachable", lambda: None)
    VGGT.from_pretrained("someone/vggt-tiny", config="tiny")
    # The cache first (both names), then the Hub.
    assert calls == [("someone/vggt-tiny", "model.safetensors", True), ("someone/vggt-tiny", "model.pt", True),
                     ("someone/vggt-tiny", "model.safetensors", False)]


def test_hub_id_in_the_cache_needs_no_network(saved_tiny, monkeypatch):
    _, d = saved_tiny
    monkeypatch.setattr("huggingface_hub.hf_hub_download",
                        lambda repo_id, filename, local_files_only=False: str(d / filename))
    monkeypatch.setattr("vggt_ft.backbone.weights._hub_unreachable", lambda: pytest.fail("probed the network"))
    VGGT.from_pretrained("someone/vggt-tiny", config="tiny")


def test_hub_unreachable_fails_at_once_without_retries(monkeypatch):
    """huggingface_hub would retry a dead connection for 23 s; a failed probe is the error at once."""
    def online(repo_id, filename, local_files_only=False):
        from huggingface_hub.errors import LocalEntryNotFoundError

        if local_files_only:
            raise LocalEntryNotFoundError("not in the cache")
        pytest.fail("went online although the Hub cannot be reached")

    monkeypatch.setattr("huggingface_hub.hf_hub_download", online)
    monkeypatch.setattr("vggt_ft.backbone.weights._hub_unreachable", lambda: "huggingface.co cannot be reached")
    with pytest.raises(FileNotFoundError, match=r"cannot be reached.*--weights /data/VGGT-1B/model.safetensors"):
        VGGT.from_pretrained("facebook/VGGT-1B")


def test_missing_local_file_is_an_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        VGGT.from_pretrained(tmp_path / "nope.safetensors", config="tiny")


# ---------------------------------------------------------------------------------------------- inputs
@pytest.mark.parametrize("images, message", [
    (torch.rand(3, 42, 42), r"\[S, 3, H, W\] or \[B, S, 3, H, W\]"),
    (torch.rand(1, 2, 4, 42, 42), "3 \\(RGB\\) channels"),
    (torch.rand(1, 2, 3, 40, 42), "40x42 .* not a multiple of the patch size 14: resize or crop to e.g. 42x42"),
    (torch.full((1, 2, 3, 42, 42), float("nan")), "NaN or infinite"),
    (torch.rand(1, 0, 3, 42, 42), "at least one frame"),
    (torch.zeros(1, 2, 3, 42, 42, dtype=torch.uint8), "floating point"),
])
def test_bad_images_are_value_errors(images, message):
    with pytest.raises(ValueError, match=message):
        tiny_model()(images)


@pytest.mark.parametrize("queries, message", [
    (torch.tensor([[[60.0, 3.0]]]), r"outside the 56x42 \(WxH\) image"),
    (torch.tensor([[[1.0, 2.0, 3.0]]]), r"\[B=1, N, 2\]"),
    (torch.tensor([[[float("inf"), 3.0]]]), "NaN or infinite"),
])
def test_bad_query_points_are_value_errors(queries, message):
    with pytest.raises(ValueError, match=message):
        tiny_model()(frames(), queries)


def test_unbatched_inputs_are_accepted():
    model, x = tiny_model(), frames()
    q = torch.tensor([[10.0, 20.0], [30.0, 5.0]])
    with torch.no_grad():
        a = model(x[0], q)
        b = model(x, q[None])
    assert a["track"].shape == (1, 2, 2, 2) and torch.equal(a["track"], b["track"])


# ---------------------------------------------------------------------------------------------- outputs and heads
def test_output_shapes_and_keys():
    model, x = tiny_model(), frames(B=2, S=3)
    with torch.no_grad():
        out = model(x, torch.rand(2, 5, 2) * 40)
    assert out["pose_enc"].shape == (2, 3, 9) and len(out["pose_enc_list"]) == 4
    assert out["depth"].shape == (2, 3, 42, 56, 1) and out["depth_conf"].shape == (2, 3, 42, 56)
    assert out["world_points"].shape == (2, 3, 42, 56, 3) and out["world_points_conf"].shape == (2, 3, 42, 56)
    assert out["track"].shape == (2, 3, 5, 2) and out["vis"].shape == out["conf"].shape == (2, 3, 5)
    assert (out["depth"] > 0).all() and (out["depth_conf"] > 1).all()
    assert torch.equal(out["images"], x)


@pytest.mark.parametrize("head", ["camera", "depth", "point", "track"])
def test_each_head_can_be_switched_off(head):
    model = tiny_model(**{f"enable_{head}": False})
    assert getattr(model, f"{head}_head") is None
    assert not any(k.startswith(f"{head}_head.") for k in model.state_dict())
    with torch.no_grad():
        out = model(frames(), torch.tensor([[[5.0, 5.0]]]))
    gone = {"camera": "pose_enc", "depth": "depth", "point": "world_points", "track": "track"}[head]
    assert gone not in out


def test_required_layers_follow_the_enabled_heads():
    cfg = VGGTConfig.from_preset("vggt-1b")
    with torch.device("meta"):
        assert VGGT(cfg).required_layers() == [4, 11, 17, 23]
        assert VGGT(cfg, enable_depth=False, enable_point=False, enable_track=False).required_layers() == [23]
        assert VGGT(cfg, enable_camera=False).required_layers() == [4, 11, 17, 23]


# ---------------------------------------------------------------------------------------------- efficiency
def test_keeping_only_needed_layers_changes_nothing():
    model, x = tiny_model(), frames()
    with torch.no_grad():
        kept, _ = model.aggregator(x, layers=[1, 3])
        every, _ = model.aggregator(x)
    assert sorted(kept) == [1, 3] and sorted(every) == [0, 1, 2, 3]
    assert all(torch.equal(kept[i], every[i]) for i in kept)


def test_unknown_layer_is_an_error():
    with pytest.raises(ValueError, match="layers \\[7\\] do not exist"):
        tiny_model().aggregator(frames(), layers=[7])


@pytest.mark.parametrize("chunk", [None, 1, 3, 8])
def test_dpt_frame_chunking_is_exact(chunk):
    model, x = tiny_model(), frames(S=10)
    with torch.no_grad():
        ref = model(x)
        model.set_frames_chunk_size(chunk)
        out = model(x)
    for key in ("depth", "depth_conf", "world_points", "world_points_conf"):
        torch.testing.assert_close(out[key], ref[key], rtol=1e-5, atol=1e-6)


def test_no_grad_forward_equals_the_autograd_path_bit_for_bit():
    """Without autograd, blocks scale / add / GELU / rotate in place and the DPT chunks by pixels: the same ops in the
    same order, so the same bits (the feature cache's float32 exactness rests on this)."""
    model = tiny_model()
    for p in model.parameters():
        p.requires_grad_(False)
    with torch.no_grad():
        for m in model.modules():
            if hasattr(m, "gamma"):  # LayerScale starts near 0.01 everywhere: make every channel count
                m.gamma.normal_()
    x = frames(B=2, S=3)
    autograd = model(x)
    with torch.no_grad():
        plain = model(x)
    for key in ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf"):
        assert torch.equal(plain[key], autograd[key]), key


def test_state_dict_saves_with_safetensors_as_it_is(tmp_path):
    """Every tensor of the state dict is contiguous (the DPT's convolutions get channels-last weights per call, not
    stored so), so ``safetensors.torch.save_file(model.state_dict(), ...)`` works as users write it."""
    model = tiny_model()
    with torch.no_grad():
        model(frames())  # a forward changes nothing stored
    save_file(model.state_dict(), str(tmp_path / "model.safetensors"))
    assert VGGT.from_pretrained(tmp_path / "model.safetensors", config="tiny").state_dict().keys() == model.state_dict().keys()


@pytest.mark.slow
def test_compile_blocks_compiles_and_keeps_the_values():
    """``compile_blocks()`` compiles every transformer block (Inductor, ~30 s here) and changes values only by rounding."""
    import torch._dynamo

    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    try:
        model, x = tiny_model(enable_track=False), frames()
        with torch.no_grad():
            ref = model(x)
            out = model.compile_blocks()(x)
        assert torch._dynamo.utils.counters["stats"]["unique_graphs"] >= 3  # DINOv2 / frame+global / camera trunk
        for key in ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf"):
            torch.testing.assert_close(out[key], ref[key], rtol=1e-4, atol=1e-5)
    finally:
        torch._dynamo.reset()


def test_batch_elements_are_independent():
    model, x = tiny_model(), frames(B=2, S=3)
    with torch.no_grad():
        both = model(x)
        one = model(x[1:])
    torch.testing.assert_close(both["depth"][1:], one["depth"], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(both["pose_enc"][1:], one["pose_enc"], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("chunk", [8, 1], ids=["one-dpt-chunk", "a-dpt-chunk-per-frame"])
def test_gradient_checkpointing_gives_the_same_gradients(chunk):
    x = frames(S=3)
    grads, head_runs = [], []
    for enable in (False, True):
        model = tiny_model(enable_track=False).train()
        model.set_grad_checkpointing(enable)
        model.set_frames_chunk_size(chunk)
        runs = []
        model.depth_head.scratch.output_conv2.register_forward_hook(lambda *_: runs.append(1))
        out = model(x)
        (out["depth"].mean() + out["world_points"].mean() + out["pose_enc"].pow(2).mean()).backward()
        grads.append({n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None})
        head_runs.append(len(runs))
    assert grads[0].keys() == grads[1].keys() and len(grads[0]) > 100
    assert any(n.startswith("depth_head.") for n in grads[0]) and any(n.startswith("point_head.") for n in grads[0])
    for name in grads[0]:
        torch.testing.assert_close(grads[1][name], grads[0][name], rtol=1e-4, atol=1e-7, msg=name)
    # Checkpointed, each DPT chunk runs again in backward (its activations were not kept): twice the head's runs.
    assert head_runs[0] == (1 if chunk >= 3 else 3) and head_runs[1] == 2 * head_runs[0], head_runs


def test_bf16_autocast_runs_and_stays_close():
    model, x = tiny_model(), frames()
    with torch.no_grad():
        ref = model(x, torch.tensor([[[10.0, 10.0]]]))
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = model(x, torch.tensor([[[10.0, 10.0]]]))
    assert out["depth"].dtype == torch.float32  # dense heads run in float32, as in the reference
    torch.testing.assert_close(out["depth"], ref["depth"], rtol=0.05, atol=0.05)


def test_embed_then_forward_tokens_equals_forward():
    model, x = tiny_model(), frames()
    with torch.no_grad():
        direct, _ = model.aggregator(x)
        tokens = model.aggregator.embed_images(x)
        split, start = model.aggregator.forward_tokens(tokens, (3, 4))
    assert start == 5 and all(torch.equal(direct[i], split[i]) for i in direct)
    with pytest.raises(ValueError, match="grid_hw=\\(4, 4\\) needs 16"):
        model.aggregator.forward_tokens(tokens, (4, 4))


def test_no_weight_decay_names_exist():
    model = tiny_model()
    names = dict(model.named_parameters())
    assert model.no_weight_decay() and all(n in names for n in model.no_weight_decay())


def test_readme_example_runs(capsys, monkeypatch):
    need_shared("images", "kitchen")  # the example reads ../shared/images/kitchen from the repository root
    monkeypatch.chdir(REPO)
    readme = (REPO / "README.md").read_text()
    section = readme.split("## The backbone in ten lines", 1)[1]
    code = section.split("```python\n", 1)[1].split("```", 1)[0]
    exec(compile(code, "README.md", "exec"), {"__name__": "__readme__"})
    assert "depth" in capsys.readouterr().out


# ---------------------------------------------------------------------------------------------- task entry point
def test_forward_features_is_the_aggregator_and_the_dense_feature_extractor():
    from vggt_ft.backbone import VGGTBackbone

    backbone = VGGTBackbone("tiny", heads=["track_features"], verbose=False).eval()
    x = frames()
    with torch.no_grad():
        out = backbone.forward_features(x, dense=True)
        tokens, start = backbone.model.aggregator(x)
        dense = backbone.model.track_head.feature_extractor(tokens, x.shape[-2:], start)
        replaced = backbone.forward_features(patch_tokens=backbone.embed_images(x), grid_hw=(3, 4), layers=[1])
    assert out["patch_start_idx"] == start and out["image_hw"] == (42, 56)
    assert set(out["tokens"]) == set(tokens)
    for layer in tokens:
        assert torch.equal(out["tokens"][layer], tokens[layer])
    assert torch.equal(out["dense"], dense)
    assert set(replaced["tokens"]) == {1} and torch.equal(replaced["tokens"][1], tokens[1])
    with pytest.raises(ValueError, match="not both"):
        backbone.forward_features(x, patch_tokens=backbone.embed_images(x), grid_hw=(3, 4))
    with pytest.raises(ValueError, match="track_features"):
        VGGTBackbone("tiny", heads=[], verbose=False).forward_features(x, dense=True)
