"""Hostile and faulty inputs to the feature cache and checkpoint writes; part of the hostile-inputs suite with
tests/test_hostile_inputs.py.

An entry whose bytes changed after it was written is recomputed, never used; a full disk (or a file size limit)
while writing an entry is said once and training goes on, while ``vggt-ft cache warm`` and a checkpoint save fail
with one line naming the file and the cause; no partial file is left behind; a hostile ``info.json`` is one
"unreadable" line of ``vggt-ft cache info``, not a crash.

Full disks are simulated without mounting anything (CI may not be allowed to): a subprocess under
``RLIMIT_FSIZE`` with ``SIGXFSZ`` ignored, where the kernel fails writes past the limit with ``EFBIG`` exactly as a
full disk fails them with ``ENOSPC``; and, for the ``ENOSPC`` message itself, writers that raise what safetensors'
and Python's file writes raise on a full disk.
"""

from __future__ import annotations

import errno
import io
import json
import os
import resource
import signal
import subprocess
import warnings
from pathlib import Path

import pytest
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

import vggt_ft.backbone.cache as cache_module
import vggt_ft.backbone.cache_tools as cache_tools
import vggt_ft.checkpointing as checkpointing
from conftest import REPO
from test_feature_cache import GEOMETRY_HEADS, _cache_overrides, _namespaces, _summaries, entries, pair
from test_hostile_inputs import PY, SMALL_SCENES, assert_one_line_error, cli
from test_recipes import fast_overrides
from vggt_ft.backbone import VGGTBackbone
from vggt_ft.checkpointing import AtomicCheckpointIO
from vggt_ft.cli import main
from vggt_ft.errors import OutputError

PRESET = REPO / "configs" / "cache" / "tracking-frozen.yaml"
ENOSPC_TEXT = os.strerror(errno.ENOSPC)  # "No space left on device"


@pytest.fixture
def images():
    return torch.rand(2, 3, 3, 56, 70)


def reader(tmp_path: Path, plain) -> VGGTBackbone:
    """A new process's cached backbone over ``tmp_path / "cache"``, with ``plain``'s weights."""
    fresh = VGGTBackbone("tiny", heads=GEOMETRY_HEADS, trainable="frozen", verbose=False,
                         cache=str(tmp_path / "cache"))
    fresh.load_state_dict(plain.state_dict())
    return fresh


def temporaries(folder: Path) -> list[str]:
    return [p.name for p in folder.rglob(".*")]


# -- entry integrity -------------------------------------------------------------------------------------------
def _split(entry: Path) -> tuple[bytes, bytes]:
    """A safetensors file's header (8-byte length and JSON) and its data."""
    raw = entry.read_bytes()
    end = 8 + int.from_bytes(raw[:8], "little")
    return raw[:end], raw[end:]


def test_an_entry_holding_another_entrys_data_is_recomputed_not_used(tmp_path, images):
    plain, cached = pair(tmp_path)
    cached(images)
    victim, donor = entries(tmp_path / "cache")
    header, data = _split(victim)
    assert _split(donor)[1] != data and len(_split(donor)[1]) == len(data)
    victim.write_bytes(header + _split(donor)[1])  # key and shapes intact: only the checksum can tell
    fresh = reader(tmp_path, plain)
    with pytest.warns(UserWarning, match=r"do not match the \w+ checksum") as caught:
        out = fresh(images)
    assert victim.name in str(caught[0].message)
    assert (fresh.feature_cache.hits, fresh.feature_cache.misses) == (1, 1)
    assert torch.equal(out["depth"], plain(images)["depth"]), "another sample's features were used"
    assert _split(victim)[1] == data, "the damaged entry was not rewritten"
    again = reader(tmp_path, plain)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        again(images)
    assert again.feature_cache.hits == 2


def test_an_entry_without_a_checksum_is_not_trusted(tmp_path, images):
    """What format 1 wrote (those live in other namespaces; one copied into a format-2 folder still misses)."""
    plain, cached = pair(tmp_path)
    cached(images)
    victim = entries(tmp_path / "cache")[0]
    with safe_open(str(victim), framework="pt") as f:
        tensors = {n: f.get_tensor(n) for n in f.keys()}
        meta = f.metadata()
    assert meta["checksum"].split(":")[0] in cache_module.CHECKSUMS and meta["format"] == "2"
    del meta["checksum"]
    save_file(tensors, str(victim), metadata={**meta, "format": "1"})
    fresh = reader(tmp_path, plain)
    with pytest.warns(UserWarning, match="no checksum"):
        fresh(images)
    assert (fresh.feature_cache.hits, fresh.feature_cache.misses) == (1, 1)


def test_without_xxhash_entries_get_blake2b_and_xxh3_ones_are_recomputed(tmp_path, images, monkeypatch):
    pytest.importorskip("xxhash")
    plain, cached = pair(tmp_path)
    cached(images)  # xxh3 entries

    def algorithms() -> set[str]:
        found = set()
        for entry in entries(tmp_path / "cache"):
            with safe_open(str(entry), framework="pt") as f:
                found.add(f.metadata()["checksum"].split(":")[0])
        return found

    assert algorithms() == {"xxh3_128"}
    monkeypatch.setattr(cache_module, "CHECKSUMS", {"blake2b_128": cache_module.CHECKSUMS["blake2b_128"]})
    fresh = reader(tmp_path, plain)
    with pytest.warns(UserWarning, match="xxh3_128, which this install cannot compute"):
        out = fresh(images)
    assert fresh.feature_cache.misses == 2 and algorithms() == {"blake2b_128"}
    assert torch.equal(out["depth"], plain(images)["depth"])
    monkeypatch.undo()  # with xxhash back, BLAKE2b entries are still read
    again = reader(tmp_path, plain)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        again(images)
    assert again.feature_cache.hits == 2


# -- a full disk while writing an entry ------------------------------------------------------------------------
@pytest.fixture
def full_disk(monkeypatch) -> list[str]:
    """Every entry write fails as safetensors' writer fails on a full disk, after writing part of the temporary
    (which atomic_write must remove). Returns the paths written to."""
    import safetensors.torch

    calls = []

    def no_space(tensors, filename, metadata=None):
        calls.append(filename)
        Path(filename).write_bytes(b"\0" * 100)
        raise SafetensorError(f"Error while serializing: I/O error: {ENOSPC_TEXT} (os error {errno.ENOSPC})")

    monkeypatch.setattr(safetensors.torch, "save_file", no_space)
    return calls


def test_a_full_disk_while_training_is_said_once_and_nothing_more_is_written(tmp_path, images, full_disk):
    plain, cached = pair(tmp_path)
    more = torch.rand(2, 3, 3, 56, 70)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        first, second = cached(images), cached(more)
    said = [str(w.message) for w in caught if "could not write" in str(w.message)]
    assert len(said) == 1, said
    assert str(tmp_path / "cache") in said[0] and f"{ENOSPC_TEXT} (ENOSPC)" in said[0], said[0]
    assert len(full_disk) == 1, "the cache kept trying to write on a full disk"
    assert torch.equal(first["depth"], plain(images)["depth"]) and torch.equal(second["depth"], plain(more)["depth"])
    assert entries(tmp_path / "cache") == [] and temporaries(tmp_path / "cache") == []


def test_a_full_disk_while_warming_is_an_error_naming_the_entry(tmp_path, images, full_disk):
    plain, cached = pair(tmp_path)
    cache = cached.feature_cache
    # What vggt-ft cache warm does around each batch.
    with pytest.raises(OutputError, match=rf"could not write {tmp_path / 'cache'}/\w+/\w+\.safetensors: "
                                          rf"{ENOSPC_TEXT} \(ENOSPC\); free space"):
        cache_tools.warm(cache, [("train", [images], 1)], lambda batch, stage: cached(batch))
    assert cache.must_write is False, "warm left the cache raising for training"
    assert entries(tmp_path / "cache") == [] and temporaries(tmp_path / "cache") == []


def test_a_full_disk_at_a_namespaces_info_json_stops_the_writes_too(tmp_path, images, monkeypatch):
    def no_space(path, text):
        raise OSError(errno.ENOSPC, ENOSPC_TEXT, str(path))

    plain, cached = pair(tmp_path)
    monkeypatch.setattr(cache_module, "write_text_atomic", no_space)
    with pytest.warns(UserWarning, match=rf"could not write .*info\.json: {ENOSPC_TEXT} \(ENOSPC\)"):
        out = cached(images)
    assert torch.equal(out["depth"], plain(images)["depth"])
    assert entries(tmp_path / "cache") == [] and cached.feature_cache.written == 0


def test_other_write_failures_are_errors_naming_the_file(tmp_path, images, monkeypatch):
    import safetensors.torch

    def denied(tensors, filename, metadata=None):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), filename)

    plain, cached = pair(tmp_path)
    monkeypatch.setattr(safetensors.torch, "save_file", denied)
    with pytest.raises(OutputError, match=r"could not write .*\.safetensors: Permission denied \(EACCES\)$"):
        cached(images)


def test_cache_warm_on_a_full_disk_exits_2_with_one_line(tmp_path, capsys, full_disk):
    assert main(["cache", "warm", "tracking", str(PRESET), _cache_overrides(tmp_path, steps=2)]) == 2
    err = capsys.readouterr().err
    assert_one_line_error(err, "vggt-ft cache warm: error: feature cache: could not write", ".safetensors",
                          ENOSPC_TEXT)
    assert len(full_disk) == 1
    assert entries(tmp_path / "cache") == [] and temporaries(tmp_path / "cache") == []


def test_fit_with_a_cache_on_a_full_disk_trains_and_says_so_once(tmp_path, capsys, full_disk):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert main(["fit", "tracking", str(PRESET), _cache_overrides(tmp_path, steps=4)]) == 0
    said = [str(w.message) for w in caught if "feature cache: could not write" in str(w.message)]
    assert len(said) == 1 and ENOSPC_TEXT in said[0], said
    assert [read for read, _ in _summaries(capsys.readouterr().out)] == [0, 0]  # two epochs, nothing cached
    assert (tmp_path / "run" / "checkpoints" / "last.ckpt").is_file()
    assert entries(tmp_path / "cache") == [] and temporaries(tmp_path / "cache") == []


SIZE_LIMITED = '''
import json, sys, warnings
import torch
from vggt_ft.backbone.cache import FeatureCache
from vggt_ft.checkpointing import atomic_torch_save
from vggt_ft.errors import OutputError

root, out = sys.argv[1], {}
def compute(x):
    return {"f": torch.ones(x.shape[0], 100_000)}  # 400 kB an entry, past the limit
images = torch.rand(2, 1, 3, 8, 8)
training = FeatureCache(root + "/training")
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    got = training.fetch({"kind": "test"}, images, ["f"], compute)
    training.fetch({"kind": "test"}, images + 1, ["f"], compute)
out["warnings"] = [str(w.message) for w in caught]
out["computed"] = bool(torch.equal(got["f"], torch.ones(2, 100_000)))
warming = FeatureCache(root + "/warming")
warming.must_write = True
try:
    warming.fetch({"kind": "test"}, images, ["f"], compute)
except OutputError as err:
    out["warming"] = str(err)
try:
    atomic_torch_save({"w": torch.ones(100_000)}, root + "/last.ckpt")
except OutputError as err:
    out["checkpoint"] = str(err)
print(json.dumps(out))
'''


def _size_limit(limit: int):
    def limit_file_size() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the kernel then fails the write with EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.RLIM_INFINITY))

    return limit_file_size


def test_real_writes_past_a_file_size_limit_fail_cleanly(tmp_path):
    """No simulation: the kernel refuses safetensors' and torch.save's writes (EFBIG, as ENOSPC on a full disk)."""
    torch.save({"w": torch.ones(10)}, tmp_path / "last.ckpt")
    before = (tmp_path / "last.ckpt").read_bytes()
    script = tmp_path / "limited.py"
    script.write_text(SIZE_LIMITED)
    env = {**os.environ, "PYTHONPATH": str(REPO / "tests")}
    result = subprocess.run([PY, str(script), str(tmp_path)], env=env, capture_output=True, text=True, timeout=300,
                            preexec_fn=_size_limit(64 * 1024))
    assert result.returncode == 0, result.stderr[-3000:]
    out = json.loads(result.stdout.splitlines()[-1])
    too_large = f"{os.strerror(errno.EFBIG)} (EFBIG)"
    said = [w for w in out["warnings"] if "could not write" in w]
    assert len(said) == 1 and too_large in said[0] and str(tmp_path / "training") in said[0], out["warnings"]
    assert out["computed"]
    assert out["warming"].startswith(f"feature cache: could not write {tmp_path / 'warming'}/")
    assert too_large in out["warming"]
    assert out["checkpoint"] == (f"{tmp_path / 'last.ckpt'}: could not write the checkpoint: "
                                 f"{os.strerror(errno.EFBIG)}; the previous last.ckpt is kept")
    assert (tmp_path / "last.ckpt").read_bytes() == before
    assert not list(tmp_path.rglob("*.safetensors")) and temporaries(tmp_path) == []


# -- a full disk while saving a checkpoint -----------------------------------------------------------------------
class _FullFile(io.FileIO):
    """A file on a disk that fills up after ``room`` bytes: later writes fail as the kernel's do (ENOSPC)."""

    def __init__(self, path, mode: str, room: int = 4096) -> None:
        super().__init__(path, mode.replace("b", ""))
        self.room = room

    def write(self, data) -> int:
        size = memoryview(data).nbytes
        if size > self.room:
            raise OSError(errno.ENOSPC, ENOSPC_TEXT)
        self.room -= size
        return super().write(data)


def test_a_checkpoint_save_on_a_full_disk_names_the_file_and_keeps_the_previous(tmp_path, monkeypatch):
    path = tmp_path / "checkpoints" / "last.ckpt"
    AtomicCheckpointIO().save_checkpoint({"state_dict": {"w": torch.zeros(4)}}, path)
    before = path.read_bytes()
    monkeypatch.setattr(checkpointing, "open", _FullFile, raising=False)  # the file atomic_torch_save opens
    with pytest.raises(OutputError) as caught:
        AtomicCheckpointIO().save_checkpoint({"state_dict": {"w": torch.ones(100_000)}}, path)
    assert str(caught.value) == (f"{path}: could not write the checkpoint: {ENOSPC_TEXT}; the previous last.ckpt "
                                 "is kept")
    assert path.read_bytes() == before and temporaries(tmp_path) == []


def test_a_file_url_checkpoint_is_written_at_its_path(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    target = tmp_path / "ckpts" / "last.ckpt"
    AtomicCheckpointIO().save_checkpoint({"state_dict": {"w": torch.ones(2)}}, f"file://{target}")
    assert torch.load(target, weights_only=True)["state_dict"]["w"].tolist() == [1.0, 1.0]
    assert not (tmp_path / "file:").exists()


FIT_LIMITED = '''
import resource, signal, sys
import lightning as L
from vggt_ft.cli import main

class LimitAt(L.Callback):
    """From the checkpoint at `step` on, no file may grow past `limit` bytes (writes past it fail with EFBIG)."""
    def __init__(self, step: int, limit: int) -> None:
        self.step, self.limit = step, limit
    def on_save_checkpoint(self, trainer, module, checkpoint) -> None:
        if trainer.global_step == self.step:
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, (self.limit, resource.RLIM_INFINITY))

sys.exit(main(sys.argv[1:]))
'''


def test_fit_exits_2_with_one_line_when_a_checkpoint_cannot_be_written(tmp_path):
    run = tmp_path / "run"
    folder = run / "checkpoints"
    callbacks = [{"class_path": "__main__.LimitAt", "init_args": {"step": 4, "limit": 64 * 1024}},
                 {"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                  "init_args": {"dirpath": str(folder), "save_last": True, "every_n_train_steps": 2,
                                "save_top_k": 0}}]
    data = {"class_path": "vggt_ft.data.SceneDataModule", "init_args": {
        "train": {"class_path": "vggt_ft.data.SyntheticScenes", "init_args": {"num_scenes": 4,
                                                                               "cfg_template": SMALL_SCENES}},
        "frames": [2, 2], "max_images": 2}}
    overrides = fast_overrides(run, steps=4, extra={"trainer.limit_val_batches": 0, "trainer.callbacks": callbacks,
                                                    "data": data, "trainer.val_check_interval": None})
    script = tmp_path / "limited_fit.py"
    script.write_text(FIT_LIMITED)
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONPATH": str(REPO / "tests")}
    env.pop("VGGT_FT_TRACEBACK", None)
    result = subprocess.run([PY, str(script), "fit", "geometry", overrides, f"--trainer.default_root_dir={run}"],
                            cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 2, result.stderr[-3000:]
    assert_one_line_error(result.stderr, f"vggt-ft fit: error: {folder / 'last.ckpt'}: could not write the "
                          f"checkpoint: {os.strerror(errno.EFBIG)}; the previous last.ckpt is kept")
    assert torch.load(folder / "last.ckpt", weights_only=True)["global_step"] == 2
    assert temporaries(folder) == []


# -- a hostile info.json -------------------------------------------------------------------------------------------
HOSTILE_INFO = {
    "0000000000000001": (b"[" * 100_000 + b"]" * 100_000, "nested too deeply to parse"),
    "0000000000000002": (b"\xff\xfe{\"kind\": 1}", "UnicodeDecodeError"),
    "0000000000000003": (b"[1, 2]", "a JSON list, expected an object"),
    "0000000000000004": (b" " * (2 << 20) + b"{}", "larger than 1,048,576 bytes"),
    "0000000000000005": (b"not json", "JSONDecodeError"),
}


def test_cache_info_reports_a_hostile_info_json_as_an_unreadable_namespace(tmp_path):
    _namespaces(tmp_path, torch.rand(1, 2, 3, 28, 28), dtypes=("float32",))  # a real namespace beside them
    cache = tmp_path / "cache"
    for name, (data, _) in HOSTILE_INFO.items():
        (cache / name).mkdir()
        (cache / name / "info.json").write_bytes(data)
    (cache / "0000000000000006").mkdir()  # an object, with every field of another type than FeatureCache writes
    (cache / "0000000000000006" / "info.json").write_text(json.dumps(
        {"kind": "tokens", "layers": [0], "config": [1], "compute": "cpu", "weights": 5, "storage_dtype": "x"}))
    result = cli(["cache", "info", str(cache)], cwd=tmp_path)
    assert result.returncode == 0 and "Traceback" not in result.stderr, result.stderr[-3000:]
    lines = result.stdout.splitlines()
    assert lines[0].startswith(f"{cache}: 7 namespace(s)"), lines[0]
    for name, (_, needle) in HOSTILE_INFO.items():
        (at,) = [i for i, line in enumerate(lines) if line.startswith(name)]
        assert lines[at + 1].strip().startswith("info.json is unreadable") and needle in lines[at + 1], lines[at + 1]
    (at,) = [i for i, line in enumerate(lines) if line.startswith("0000000000000006")]
    assert lines[at + 1].strip() == ("aggregated layers [0], x; weights sha256 ?; config: ?; computed on ?, "
                                     "autocast off, matmul precision ?, torch ?; format ?"), lines[at + 1]
    assert "does not hash to the folder's name" in lines[at + 2]
    result = cli(["cache", "clean", str(cache), "--all"], cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    assert list(cache.iterdir()) == []
