"""The feature cache of frozen backbones (vggt_ft/backbone/cache.py): exact float32 outputs, keys that change with
everything that determines the outputs, atomic entries, the size limit, the refusals, and recipes that train from
it (one process and 2-process DDP)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
import yaml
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
def _four_training_clips() -> dict:
    """The tracking recipe's train node with 4 clips in all (batch 2: 2 steps an epoch), each of its datasets kept."""
    import copy

    from conftest import REPO

    recipe = yaml.safe_load((REPO / "recipes" / "tracking.yaml").read_text())
    train = copy.deepcopy(recipe["data"]["init_args"]["train"])
    parts = train["init_args"]["datasets"] if train["class_path"].endswith("SceneMixture") else [train]
    assert len(parts) <= 4
    for i, part in enumerate(parts):
        part["init_args"]["num_scenes"] = 4 // len(parts) + (i < 4 % len(parts))
    return train


def _cache_overrides(tmp_path, steps: int):
    from test_recipes import fast_overrides

    return fast_overrides(tmp_path, steps=steps, extra={
        "data.init_args.train": _four_training_clips(),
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


# -- vggt-ft cache info | clean | warm -------------------------------------------------------------------------
def _namespaces(tmp_path, images, dtypes=("float32", "float16", "bfloat16")) -> dict[str, Path]:
    """A cache folder with one namespace per storage dtype (the same weights), ``{dtype: folder}``; the first
    dtype's is the oldest, the last's the newest (file times set 1000 s apart)."""
    plain = VGGTBackbone("tiny", heads=["depth"], trainable="frozen", verbose=False)
    folders = {}
    for i, dtype in enumerate(dtypes):
        cached = VGGTBackbone("tiny", heads=["depth"], trainable="frozen", verbose=False,
                              cache={"dir": str(tmp_path / "cache"), "dtype": dtype})
        cached.load_state_dict(plain.state_dict())
        cached(images[: i + 1])  # 1, 2, 3 entries: the counts tell the namespaces apart
        (folder,) = [p.parent for p in (tmp_path / "cache").glob("*/info.json")
                     if f'"storage_dtype": "{dtype}"' in p.read_text()]
        for path in folder.iterdir():
            os.utime(path, (1e9 + 1000 * i, 1e9 + 1000 * i))
        folders[dtype] = folder
    return folders


def _files(folder: Path) -> dict[str, int]:
    return {str(p.relative_to(folder)): p.stat().st_size for p in sorted(folder.rglob("*")) if p.is_file()}


def _temporary(folder: Path, pid: int, host: str | None = None) -> Path:
    """A temporary as vggt_ft.io.atomic_write names it, of an entry of ``folder``, by ``pid`` on ``host``."""
    from vggt_ft.io import _HOST

    path = folder / f".{'0' * 64}.safetensors.{host or _HOST}.{pid}.vggt-ft-tmp.x1y2.tmp"
    path.write_bytes(b"\0" * 1000)  # half an entry
    os.utime(path, (1e9 + 5000, 1e9 + 5000))
    return path


def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", ""])
    child.wait()
    return child.pid


@pytest.fixture
def five():
    return torch.rand(3, 2, 3, 28, 28)


def test_cache_info_lists_each_namespace_with_its_key_entries_and_bytes(tmp_path, five, capsys):
    from vggt_ft.cli import main

    folders = _namespaces(tmp_path, five)
    stale = _temporary(folders["bfloat16"], _dead_pid())
    assert main(["cache", "info", str(tmp_path / "cache")]) == 0
    out = capsys.readouterr().out
    total = sum(_files(tmp_path / "cache").values())
    lines = out.splitlines()
    assert "3 namespace(s), 6 entries, " in lines[0] and f"({total:,} bytes)" in lines[0], lines[0]
    at = []
    for count, dtype in ((3, "bfloat16"), (2, "float16"), (1, "float32")):
        (i,) = [i for i, line in enumerate(lines) if line.startswith(folders[dtype].name)]
        nbytes = sum(_files(folders[dtype]).values())
        assert f"  {count} entr" in lines[i] and f"({nbytes:,} bytes)" in lines[i], lines[i]
        assert f"aggregated layers [0, 1, 2, 3], {dtype};" in lines[i + 1]  # the info.json, readable
        assert "computed on cpu" in lines[i + 1] and "config: depth 4, embed_dim 64" in lines[i + 1]
        at.append(i)
    assert at == sorted(at), "not most recently written first"
    assert "1 temporary file(s) of killed writes" in out
    assert stale.is_file(), "info removed something"


def test_cache_clean_dry_run_then_keep_newest_removes_whole_old_namespaces_and_killed_writes(tmp_path, five,
                                                                                            capsys):
    from vggt_ft.cli import main

    folders = _namespaces(tmp_path, five)
    cache = tmp_path / "cache"
    stale = _temporary(folders["bfloat16"], _dead_pid())  # in the namespace that stays
    elsewhere = _temporary(folders["bfloat16"], 12345, host="another-host")  # a shared filesystem's other writer
    (cache / "README.txt").write_text("mine")  # not the cache's
    (folders["float32"] / "notes.txt").write_text("mine too")  # inside a namespace that goes
    old = {d: sum(_files(folders[d]).values()) - (len("mine too") if d == "float32" else 0)
           for d in ("float32", "float16")}
    expected = old["float32"] + old["float16"] + stale.stat().st_size
    before = _files(cache)

    assert main(["cache", "clean", str(cache), "--keep-newest", "1", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert _files(cache) == before, "a dry run removed something"
    assert f"would free {expected / 2**10:.1f} KiB ({expected:,} bytes)" in out, out
    assert f"would remove namespace {folders['float16'].name}: 2 entries" in out

    assert main(["cache", "clean", str(cache), "--keep-newest", "1"]) == 0
    out = capsys.readouterr().out
    assert f"freed {expected / 2**10:.1f} KiB ({expected:,} bytes)" in out, out
    for dtype in ("float32", "float16"):
        assert f"removed namespace {folders[dtype].name}" in out
    assert "removed 1 temporary file(s) of killed writes" in out
    kept = {"README.txt", f"{folders['float32'].name}/notes.txt"}
    assert _files(cache) == {k: v for k, v in before.items() if k in kept or (
        k.startswith(folders["bfloat16"].name) and k != str(stale.relative_to(cache)))}
    assert not stale.exists() and elsewhere.exists()
    assert len(list(folders["bfloat16"].glob("*.safetensors"))) == 3  # the newest, whole
    assert not folders["float16"].exists()  # emptied, then removed
    assert sorted(p.name for p in folders["float32"].iterdir()) == ["notes.txt"]  # only what was not the cache's
    assert f"left alone (not a cache file): {folders['float32'] / 'notes.txt'}" in out


def test_cache_clean_by_namespace_prefix_and_all(tmp_path, five, capsys):
    from vggt_ft.cli import main

    folders = _namespaces(tmp_path, five)
    cache = tmp_path / "cache"
    # An unknown prefix is an error that removes nothing (never a wider deletion).
    before = _files(cache)
    unknown = next(c for c in "0123456789abcdef" if not any(f.name.startswith(c) for f in folders.values()))
    assert main(["cache", "clean", str(cache), "--namespace", folders["float16"].name[:6], unknown]) == 2
    assert f"--namespace {unknown} matches 0 namespaces" in capsys.readouterr().err
    assert _files(cache) == before
    assert main(["cache", "clean", str(cache), "--namespace", folders["float16"].name[:6]]) == 0
    assert sorted(p.name for p in cache.iterdir()) == sorted(folders[d].name for d in ("float32", "bfloat16"))
    assert len(list(folders["float32"].glob("*.safetensors"))) == 1
    assert main(["cache", "clean", str(cache), "--all"]) == 0
    assert list(cache.iterdir()) == []
    assert main(["cache", "info", str(cache)]) == 0  # an empty cache folder is still one
    assert "0 namespace(s), 0 entries, 0 B" in capsys.readouterr().out


def test_cache_clean_keeps_a_namespace_a_live_writer_is_filling(tmp_path, five, capsys):
    from vggt_ft.cli import main

    folders = _namespaces(tmp_path, five, dtypes=("float32", "bfloat16"))
    live = _temporary(folders["float32"], os.getppid())  # a running process of this host
    assert main(["cache", "clean", str(tmp_path / "cache"), "--all"]) == 0
    out = capsys.readouterr().out
    assert f"kept namespace {folders['float32'].name}: in use" in out
    assert live.is_file() and len(list(folders["float32"].glob("*.safetensors"))) == 1
    assert not folders["bfloat16"].exists()


def test_cache_commands_refuse_a_folder_that_is_not_a_cache(tmp_path, five, capsys):
    from vggt_ft.cli import main

    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "last.ckpt").write_bytes(b"weights")
    (run / "0123456789abcdef").mkdir()  # named like a namespace, but holds none of the cache's files
    (run / "0123456789abcdef" / "data.bin").write_bytes(b"x")
    _namespaces(run / "feature", five, dtypes=("float32",))  # run/feature/cache: the real cache folder
    before = _files(run)
    for command in (["clean", str(run), "--all"], ["info", str(run)]):
        assert main(["cache", *command]) == 2
        err = capsys.readouterr().err
        assert f"{run} is not a feature cache folder" in err and "<16 hex digits>/info.json" in err, err
    assert _files(run) == before, "files outside a cache's layout were removed"
    assert main(["cache", "clean", str(run / "missing"), "--all"]) == 2
    assert "no such folder" in capsys.readouterr().err
    assert main(["cache", "clean", str(run / "checkpoints" / "last.ckpt")]) == 2
    assert "is a file" in capsys.readouterr().err
    # Beside a real namespace, a look-alike folder is reported, never removed.
    (run / "feature" / "cache" / "fedcba9876543210").mkdir()
    (run / "feature" / "cache" / "fedcba9876543210" / "data.bin").write_bytes(b"x")
    assert main(["cache", "clean", str(run / "feature" / "cache"), "--all"]) == 0
    assert [p.name for p in (run / "feature" / "cache").iterdir()] == ["fedcba9876543210"]
    assert (run / "feature" / "cache" / "fedcba9876543210" / "data.bin").is_file()


def test_cache_warm_fills_the_cache_so_the_first_epoch_reads_everything_back(tmp_path, capsys):
    from conftest import REPO
    from vggt_ft.cli import main

    preset = REPO / "configs" / "cache" / "tracking-frozen.yaml"
    overrides = _cache_overrides(tmp_path, steps=2)  # one epoch of 2 steps
    assert main(["cache", "warm", "tracking", str(preset), overrides]) == 0
    captured = capsys.readouterr()
    assert "train: 2 batches, 4 samples computed (4 entries written" in captured.out, captured.out
    assert "val: 1 batches, 2 samples computed (2 entries written" in captured.out
    assert "warming the feature cache (train)" in captured.err  # the progress bar
    assert len(entries(tmp_path / "cache")) == 6  # the 4 training clips and the validated 2
    assert not (tmp_path / "run" / "checkpoints").exists(), "warm must not train"

    assert main(["fit", "tracking", str(preset), overrides]) == 0
    summaries = _summaries(capsys.readouterr().out)
    assert len(summaries) == 1 and summaries[0][0] == summaries[0][1] > 0, summaries  # all read back
    assert len(entries(tmp_path / "cache")) == 6  # nothing new written


def test_cache_warm_for_a_ddp_run_covers_every_rank_in_one_process(tmp_path, capsys):
    from conftest import REPO
    from vggt_ft.cli import main

    preset = REPO / "configs" / "cache" / "tracking-frozen.yaml"
    # As test_the_frozen_tracking_preset_under_two_process_ddp trains: 1 validation batch of 1 clip per rank.
    assert main(["cache", "warm", "tracking", str(preset), _cache_overrides(tmp_path, steps=4),
                 "--trainer.strategy=ddp", "--trainer.devices=2", "--trainer.accelerator=cpu",
                 "--data.init_args.batch_size=1"]) == 0
    out = capsys.readouterr().out
    assert "train: 4 batches, 4 samples computed" in out and "val: 2 batches, 2 samples computed" in out, out
    assert len(entries(tmp_path / "cache")) == 6  # what the two ranks of that run write


def test_cache_warm_refuses_a_recipe_without_a_cache(tmp_path, capsys):
    from test_recipes import fast_overrides
    from vggt_ft.cli import main

    assert main(["cache", "warm", "tracking", fast_overrides(tmp_path)]) == 2
    assert "has no feature cache" in capsys.readouterr().err
    assert main(["cache", "warm"]) == 2
    assert "give a recipe" in capsys.readouterr().err
