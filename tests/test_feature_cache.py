"""The feature cache of frozen backbones (vggt_ft/backbone/cache.py): exact float32 outputs, keys that change with
everything that determines the outputs, atomic entries, the size limit, the refusals, and recipes that train from
it (one process and 2-process DDP)."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import pytest
import torch
from torch.utils.data import Dataset

from vggt_ft.backbone import VGGTBackbone
from vggt_ft.backbone.cache import FeatureCache, check_dataset, tensors_digest
from vggt_ft.backbone.trainable import LoRAConfig

GEOMETRY_HEADS = ["camera", "depth", "point"]


def entries(folder: Path) -> list[Path]:
    return sorted(Path(folder).glob("*/*.safetensors"))


def pair(tmp_path, heads=GEOMETRY_HEADS, dtype="float32", train_heads=True, **kwargs):
    """The same random-init backbone twice: uncached, and cached under ``tmp_path / "cache"``."""
    plain = VGGTBackbone("tiny", heads=heads, trainable="frozen", train_heads=train_heads, verbose=False)
    cached = VGGTBackbone("tiny", heads=heads, trainable="frozen", train_heads=train_heads, verbose=False,
                          cache={"dir": str(tmp_path / "cache"), "dtype": dtype, **kwargs})
    cached.load_state_dict(plain.state_dict())
    return plain.train(), cached.train()


@pytest.fixture
def images():
    return torch.rand(2, 3, 3, 56, 70)


def test_float32_entries_give_exactly_the_uncached_predictions(tmp_path, images):
    plain, cached = pair(tmp_path)
    reference = plain(images)
    first, second = cached(images), cached(images)
    assert cached.feature_cache.misses == 2 and cached.feature_cache.hits == 2
    for key in ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf"):
        assert torch.equal(first[key], reference[key]), key
        assert torch.equal(second[key], reference[key]), key
    assert len(entries(tmp_path / "cache")) == 2  # one per sample


def test_float32_dense_features_and_their_input_layers_are_exact(tmp_path, images):
    # DPT frozen too (train_heads=False): its output is cached; else its input layers are, and the DPT trains.
    for train_heads in (False, True):
        plain, cached = pair(tmp_path / str(train_heads), heads=["track_features"], train_heads=train_heads)
        reference = plain.forward_features(images, layers=(), dense=True)
        for _ in range(2):
            out = cached.forward_features(images, layers=(), dense=True)
            assert torch.equal(out["dense"], reference["dense"])
        assert cached.feature_cache.hits == 2
        assert out["dense"].requires_grad == train_heads
        if train_heads:
            assert sorted(out["tokens"]) == sorted(reference["tokens"])
        # Asked-for layers come back whatever is cached.
        layers = cached.forward_features(images, layers=[1], dense=False)["tokens"]
        assert torch.equal(layers[1], plain.forward_features(images, layers=[1])["tokens"][1])


def test_a_batch_of_hits_and_misses_is_assembled_in_order(tmp_path):
    plain, cached = pair(tmp_path)
    a, b, c = (torch.rand(1, 2, 3, 56, 56) for _ in range(3))
    cached(torch.cat([a, b]))  # a and b cached
    mixed = torch.cat([c, b, a])
    out = cached(mixed)
    assert cached.feature_cache.hits == 2 and cached.feature_cache.misses == 3
    assert torch.equal(out["depth"], plain(mixed)["depth"])


@pytest.mark.parametrize("dtype", ["float16", "bfloat16"])
def test_half_storage_rounds_alike_on_misses_and_hits(tmp_path, images, dtype):
    plain, cached = pair(tmp_path, heads=["track_features"], dtype=dtype, train_heads=False)
    reference = plain.forward_features(images, layers=(), dense=True)["dense"]
    miss = cached.forward_features(images, layers=(), dense=True)["dense"]
    hit = cached.forward_features(images, layers=(), dense=True)["dense"]
    assert torch.equal(miss, hit), "a hit must give what the miss gave, whatever the storage"
    assert miss.dtype == torch.float32
    error = (miss - reference).abs().max().item()
    scale = reference.abs().max().item()
    assert 0 < error <= scale * (2 ** -7 if dtype == "bfloat16" else 2 ** -10)
    (entry,) = entries(tmp_path / "cache")[:1]
    full = pair(tmp_path / "f32", heads=["track_features"], train_heads=False)[1]
    full.forward_features(images, layers=(), dense=True)
    assert entry.stat().st_size < 0.6 * entries(tmp_path / "f32" / "cache")[0].stat().st_size


def test_every_ingredient_of_the_key_changes_it(tmp_path, images):
    plain, cached = pair(tmp_path)
    cache = cached.feature_cache
    cached(images)
    assert cache.misses == 2
    changed = images.clone()
    changed[0, 1, 2, 5, 7] += 1e-3  # one pixel of sample 0
    cached(changed)
    assert (cache.hits, cache.misses) == (1, 3)
    cached(images[..., :-14])  # another size
    assert cache.misses == 5
    for layers in ([1], [2]):  # other layers: a namespace each
        cached.forward_features(images, layers=layers)
    assert cache.misses == 9
    with torch.no_grad():  # weights changed in place (as load_state_dict does): the digest follows
        before = tensors_digest(cached.model.aggregator)
        cached.model.aggregator.camera_token.add_(1e-3)
    assert tensors_digest(cached.model.aggregator) != before
    out = cached(images)
    assert cache.misses == 11
    with torch.no_grad():
        plain.model.aggregator.camera_token.copy_(cached.model.aggregator.camera_token)
    assert torch.equal(out["depth"], plain(images)["depth"]), "a stale entry was read"
    other = VGGTBackbone("tiny", heads=GEOMETRY_HEADS, trainable="frozen", verbose=False,
                         cache={"dir": str(tmp_path / "cache"), "dtype": "bfloat16"})
    other.load_state_dict(cached.state_dict())
    other(images)  # another storage dtype
    assert (other.feature_cache.hits, other.feature_cache.misses) == (0, 2)
    # Namespaces: the first weights' layers 0-3, [1] and [2]; the new weights' in float32 and in bfloat16.
    assert len([p for p in (tmp_path / "cache").iterdir() if p.is_dir()]) == 5


def test_a_new_process_reads_what_an_interrupted_one_wrote(tmp_path, images):
    """Resume: entries written before a stop are read back by a new cache over the same folder."""
    plain, cached = pair(tmp_path)
    cached(images[:1])  # the run stops after its first sample
    resumed = VGGTBackbone("tiny", heads=GEOMETRY_HEADS, trainable="frozen", verbose=False,
                           cache=str(tmp_path / "cache"))
    resumed.load_state_dict(plain.state_dict())
    out = resumed(images)
    assert (resumed.feature_cache.hits, resumed.feature_cache.misses) == (1, 1)
    assert torch.equal(out["depth"], plain(images)["depth"])


def test_a_failed_write_leaves_no_entry_and_no_temporary(tmp_path, images, monkeypatch):
    import safetensors.torch

    plain, cached = pair(tmp_path)
    real = safetensors.torch.save_file

    def dies_midway(tensors, filename, metadata=None):
        Path(filename).write_bytes(b"\0" * 100)  # half an entry on disk
        raise OSError("No space left on device")

    monkeypatch.setattr(safetensors.torch, "save_file", dies_midway)
    with pytest.raises(OSError, match="No space left"):
        cached(images)
    assert not any((tmp_path / "cache").glob("*/*.safetensors")), "a partial entry was left under its name"
    assert [p.name for p in (tmp_path / "cache").glob("*/.*")] == [], "a temporary was left"
    monkeypatch.setattr(safetensors.torch, "save_file", real)
    out = cached(images)
    assert torch.equal(out["depth"], plain(images)["depth"])
    assert len(entries(tmp_path / "cache")) == 2


def test_an_unreadable_entry_is_recomputed_and_rewritten(tmp_path, images):
    plain, cached = pair(tmp_path)
    cached(images)
    victim = entries(tmp_path / "cache")[0]
    victim.write_bytes(victim.read_bytes()[:200])  # truncated by something outside vggt-ft
    fresh = VGGTBackbone("tiny", heads=GEOMETRY_HEADS, trainable="frozen", verbose=False,
                         cache=str(tmp_path / "cache"))
    fresh.load_state_dict(plain.state_dict())
    with pytest.warns(UserWarning, match="unreadable"):
        out = fresh(images)
    assert (fresh.feature_cache.hits, fresh.feature_cache.misses) == (1, 1)
    assert torch.equal(out["depth"], plain(images)["depth"])
    assert victim.stat().st_size > 200


def test_max_bytes_stops_new_entries_and_says_so_once(tmp_path, images):
    plain, cached = pair(tmp_path)
    cached(images[:1])
    one = entries(tmp_path / "cache")[0].stat().st_size
    limited = VGGTBackbone("tiny", heads=GEOMETRY_HEADS, trainable="frozen", verbose=False,
                           cache={"dir": str(tmp_path / "cache"), "max_bytes": 2 * one})
    limited.load_state_dict(plain.state_dict())
    more = torch.rand(3, 3, 3, 56, 70)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = limited(more)
        limited(more)
    full = [w for w in caught if "max_bytes" in str(w.message)]
    assert len(full) == 1, [str(w.message) for w in caught]
    assert len(entries(tmp_path / "cache")) == 2  # the one before + one more fitted under 2 entries' bytes
    assert torch.equal(out["depth"], plain(more)["depth"])  # samples past the limit are computed, not lost


# -- refusals ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("policy, kwargs, needle", [
    ("full", {}, "trainable parameters"),
    ("last_k", {"last_k": 1}, "trainable parameters"),
    ("lora", {"lora": LoRAConfig(rank=2)}, "lora"),
])
def test_a_trainable_aggregator_is_refused(tmp_path, policy, kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        VGGTBackbone("tiny", heads=["depth"], trainable=policy, verbose=False, cache=str(tmp_path), **kwargs)


def test_unfreezing_after_building_is_refused_at_the_next_call(tmp_path, images):
    _, cached = pair(tmp_path)
    cached.model.aggregator.frame_blocks[0].requires_grad_(True)
    with pytest.raises(ValueError, match=r"aggregator\.frame_blocks\.0"):
        cached(images)


def test_task_inputs_that_train_are_refused(tmp_path, images):
    _, cached = pair(tmp_path)
    with pytest.raises(ValueError, match="global_bias"):
        cached(images, global_bias=lambda i, tokens: None)
    tokens = cached.embed_images(images)
    with pytest.raises(ValueError, match="patch_tokens"):
        cached.forward_features(patch_tokens=tokens, grid_hw=(4, 5))


class _PerEpoch(Dataset):
    def __init__(self, **attrs):
        self.__dict__.update(attrs)

    def __len__(self):
        return 1

    def __getitem__(self, i):
        return {}

    def set_epoch(self, epoch):
        self.epoch = epoch


class _Fixed(_PerEpoch):
    set_epoch = None


def test_training_data_that_changes_every_epoch_is_refused():
    from vggt_ft.data.mixture import SceneMixture
    from vggt_ft.data.module import _NamedSamples, _PlainIndices

    with pytest.raises(ValueError, match="_PerEpoch draws new items every epoch"):
        check_dataset(_PlainIndices(_NamedSamples(_PerEpoch(), "train")))
    with pytest.raises(ValueError, match="augment"):
        check_dataset(_Fixed(augment=True))
    with pytest.raises(ValueError, match="_PerEpoch"):
        check_dataset(SceneMixture([_Fixed(), _PerEpoch()]))
    check_dataset(SceneMixture([_Fixed(), _PerEpoch(feature_cache_variants=4)]))  # a declared finite set
    with pytest.raises(ValueError, match="feature_cache_variants"):
        check_dataset(_PerEpoch(feature_cache_variants=0))
    from vggt_ft.tasks.tracking import SyntheticTracks

    check_dataset(SyntheticTracks(2))  # the recipes' synthetic data: the same items every epoch


def test_unknown_storage_dtype_is_named(tmp_path):
    with pytest.raises(ValueError, match="dtype must be one of"):
        FeatureCache(tmp_path, dtype="int8")


# -- recipes -----------------------------------------------------------------------------------------------
def _cache_overrides(tmp_path, steps: int):
    from test_recipes import fast_overrides

    return fast_overrides(tmp_path, steps=steps, extra={
        "data.init_args.train.init_args.num_scenes": 4,  # batch 2: 2 steps an epoch
        "model.init_args.backbone.init_args.cache.dir": str(tmp_path / "cache")})


def _summaries(text: str) -> list[tuple[int, int]]:
    return [(int(a), int(b)) for a, b in re.findall(r"feature cache .*?: (\d+) of (\d+) samples read back", text)]


def test_the_frozen_tracking_preset_trains_from_the_cache(tmp_path, capsys):
    from conftest import REPO
    from vggt_ft.cli import main

    preset = REPO / "configs" / "cache" / "tracking-frozen.yaml"
    assert main(["fit", "tracking", str(preset), _cache_overrides(tmp_path, steps=6)]) == 0
    summaries = _summaries(capsys.readouterr().out)
    assert len(summaries) == 3, summaries  # three epochs of 2 steps
    assert summaries[0][0] == 0  # the first epoch computes every entry
    assert all(read == seen > 0 for read, seen in summaries[1:]), summaries  # later ones read every one back
    # 4 training clips and the 2 validation clips (limit_val_batches 1, batch 2): one entry each.
    assert len(entries(tmp_path / "cache")) == 6
    assert (tmp_path / "run" / "checkpoints" / "last.ckpt").is_file()


def test_the_frozen_tracking_preset_under_two_process_ddp(tmp_path):
    from conftest import REPO
    from test_ddp import _run

    preset = REPO / "configs" / "cache" / "tracking-frozen.yaml"
    # Each rank gets 1 clip a step of its half of the 4 clips: 2 steps an epoch, 2 epochs.
    result = _run(["fit", "tracking", str(preset), _cache_overrides(tmp_path, steps=4), "--trainer.strategy=ddp",
                   "--trainer.devices=2", "--trainer.accelerator=cpu", "--data.init_args.batch_size=1"],
                  cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    summaries = _summaries(result.stdout)
    assert summaries and summaries[-1][0] == summaries[-1][1] > 0, summaries
    names = [p.name for p in (tmp_path / "cache").rglob("*") if p.is_file()]
    assert not [n for n in names if n.startswith(".")], f"temporaries left: {names}"
    # The 4 training clips once each, whichever rank computed them, and each rank's validation clip.
    assert len(entries(tmp_path / "cache")) == 6
