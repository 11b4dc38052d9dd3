"""A disk cache of a frozen backbone's outputs: computed once per distinct input, read back every later epoch.

With ``trainable: frozen`` the aggregator (and, when its parameters do not train either, the track head's DPT
feature extractor) is a fixed function of the images, and it is nearly all of a head-only epoch's compute.
:class:`FeatureCache` stores what the task reads from it, per sample:

- ``VGGTBackbone(images)`` (geometry, fisheye): the aggregated layers the heads read, ``[S, P, 2C]`` each;
- ``forward_features(images, dense=True)`` (tracking): the dense features ``[S, C, H/2, W/2]`` when the DPT
  feature extractor is frozen, else its input layers (the DPT then trains on them);
- ``forward_features(images, layers=...)``: those layers.

Entries are content-addressed. A sample's key is the SHA-256 of its image tensor as the backbone receives it
(bytes, dtype, shape: after the task's own resizing, so preprocessing is covered) and of a *namespace*: the
SHA-256 of the frozen tensors as they are in memory (covering the weights file, a checkpoint loaded over it and
their dtype), the architecture config, the layers / outputs kept, the storage dtype, what computes them (device
kind and model, CPU kernel level, autocast dtype, TF32 settings, torch version) and a format version. Any change
gives other keys, so a stale entry is never read; it only takes disk space until its namespace is removed
(``vggt-ft cache clean``, :func:`clean_cache`).

Layout: ``DIR/<namespace[:16]>/info.json`` (the namespace, readable) and ``DIR/<namespace[:16]>/<key>.safetensors``,
one file per sample, written atomically (:func:`vggt_ft.io.save_safetensors_atomic`) and read through
safetensors' memory map. DDP ranks share the folder: each writes the entries of the samples it computes (its shard
of the data); a name is a content hash, so two ranks writing one name write the same bytes and ``os.replace``
keeps one. A run killed mid-epoch keeps every entry written so far, so a resumed run recomputes nothing it did.

Integrity: an entry's header holds its key and a checksum (xxh3-128, or BLAKE2b-128 where ``xxhash`` is not
installed) over the key, the stored dtypes and each tensor's name, dtype, shape and bytes. An entry whose bytes
changed after it was written (another entry's data under its header, a flipped bit) is treated as a truncated or
unreadable one is: said once, recomputed and rewritten, never used. The checksum guards against damage, not against
someone who rewrites it as well: a cache folder is trusted as far as whoever writes to it.

Storage dtype: ``float32`` (exact: outputs equal the uncached ones bit for bit), ``float16`` or ``bfloat16`` (half
the bytes; ``benchmarks/feature_cache.py`` prints the error). Values are rounded to the storage dtype also on a
miss, so every epoch sees the same features whether they came from disk or not. ``max_bytes`` bounds the folder
(split evenly among DDP ranks): past it nothing new is written (said once) and misses are computed each time. A
full disk (or a file size limit) while writing an entry is said once, naming the file and the reason, and training
goes on the same way, writing nothing more; ``vggt-ft cache warm``, whose whole job is to write them, fails with
that message instead (:attr:`FeatureCache.must_write`). Either way no partial entry is left.

Tools (``vggt-ft cache``): ``info DIR`` lists the namespaces (:func:`cache_info`: what each was keyed on, entries,
bytes), ``clean DIR`` removes whole namespaces and killed writes' temporaries (:func:`clean_cache`; only files of
this layout are ever deleted), ``warm RECIPE ...`` fills a recipe's cache before training (:func:`warm`).
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import sys
import warnings
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from stat import S_ISREG
from typing import Literal

import torch
from torch import Tensor, nn

from vggt_ft.errors import OutputError, first_line
from vggt_ft.io import (parse_temporary, remove_stale_temporaries, save_safetensors_atomic, temporary_is_stale,
                         write_text_atomic)

# 2: entries hold a checksum of their data (format-1 entries, without one, are in other namespaces: they miss).
FORMAT_VERSION = 2
STORAGE_DTYPES = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}
_SUFFIX = ".safetensors"


@dataclass
class FeatureCacheConfig:
    """``dir``: the cache folder; ``dtype``: storage dtype (``float32`` exact, ``float16`` / ``bfloat16`` half
    the bytes); ``max_bytes``: bound on the folder's size (``None``: none)."""

    dir: str
    dtype: Literal["float32", "float16", "bfloat16"] = "float32"
    max_bytes: int | None = None


# ----------------------------------------------------------------------------------------------------------
def _tensor_bytes(t: Tensor) -> memoryview:
    """The raw bytes of ``t`` (any dtype, bfloat16 included), on the CPU."""
    t = t.detach()
    if t.device.type != "cpu":
        t = t.cpu()
    return memoryview(t.contiguous().reshape(-1).view(torch.uint8).numpy())


def _describe(t: Tensor) -> bytes:
    return f"{str(t.dtype)}|{list(t.shape)}|".encode()


_DIGESTS: dict[tuple, str] = {}


def tensors_digest(module: nn.Module) -> str:
    """SHA-256 over ``module``'s state dict (names, dtypes, shapes, bytes) as held in memory.

    Memoised on each tensor's storage address and version counter, which every in-place write (``copy_`` in
    ``load_state_dict``, an optimiser step) bumps: hashing VGGT-1B's aggregator (3.6 GB) costs seconds once.
    """
    state = module.state_dict(keep_vars=True)
    memo_key = tuple((name, t.data_ptr(), t._version, str(t.dtype), tuple(t.shape), str(t.device))
                     for name, t in state.items())
    if memo_key not in _DIGESTS:
        digest = hashlib.sha256()
        for name, t in state.items():
            digest.update(name.encode() + b"|" + _describe(t))
            digest.update(_tensor_bytes(t))
        if len(_DIGESTS) > 16:
            _DIGESTS.clear()
        _DIGESTS[memo_key] = digest.hexdigest()
    return _DIGESTS[memo_key]


def compute_context(device: torch.device) -> dict:
    """What decides the numerics of a forward pass besides weights and inputs (part of every namespace)."""
    kind = device.type
    context = {"torch": torch.__version__, "device": kind,
               "autocast": str(torch.get_autocast_dtype(kind)) if torch.is_autocast_enabled(kind) else None,
               "float32_matmul_precision": torch.get_float32_matmul_precision()}
    if kind == "cuda":
        context["device_name"] = torch.cuda.get_device_name(device)
        context["tf32"] = [torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32]
    elif kind == "cpu":
        context["cpu_capability"] = torch.backends.cpu.get_cpu_capability()
    return context


def _checksums() -> dict[str, Callable]:
    """The data checksums an entry may name, the one new entries get first."""
    # xxh3 first: it is many times faster than BLAKE2b (benchmarks/feature_cache.py --checksum prints both), and an
    # entry of VGGT-1B's layers is hashed on every read.
    found: dict[str, Callable] = {}
    try:
        import xxhash  # wandb requires it; absent, entries get BLAKE2b and xxh3 ones are recomputed
    except ImportError:
        pass
    else:
        found["xxh3_128"] = xxhash.xxh3_128
    found["blake2b_128"] = lambda: hashlib.blake2b(digest_size=16)
    return found


CHECKSUMS = _checksums()


def entry_checksum(key: str, dtypes: str, tensors: dict[str, Tensor], algorithm: str | None = None) -> str:
    """``"<algorithm>:<hex digest>"`` of an entry: its key, its ``dtypes`` metadata and each tensor (sorted by
    name) as stored, name, dtype, shape and bytes; ``algorithm`` (one of :data:`CHECKSUMS`) defaults to the first."""
    algorithm = algorithm or next(iter(CHECKSUMS))
    digest = CHECKSUMS[algorithm]()
    digest.update(f"{key}|{dtypes}|".encode())
    for name in sorted(tensors):
        digest.update(name.encode() + b"|" + _describe(tensors[name]))
        digest.update(_tensor_bytes(tensors[name]))
    return f"{algorithm}:{digest.hexdigest()}"


def _verify(key: str, meta: dict, tensors: dict[str, Tensor]) -> None:
    """Raise ``ValueError`` unless ``tensors`` (as read) match the checksum in the entry's header."""
    recorded = meta.get("checksum")
    if not isinstance(recorded, str) or ":" not in recorded:
        raise ValueError("its header holds no checksum of its data")
    algorithm = recorded.split(":", 1)[0]
    if algorithm not in CHECKSUMS:
        raise ValueError(f"its checksum is {algorithm}, which this install cannot compute (known: "
                         f"{', '.join(CHECKSUMS)})")
    if entry_checksum(key, meta.get("dtypes", ""), tensors, algorithm) != recorded:
        raise ValueError(f"its data do not match the {algorithm} checksum in its header (changed after it was "
                         "written)")


# A write failing with one of these will fail for every later entry too: the cache stops writing.
_DISK_FULL = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}


def _os_error(err: BaseException) -> OSError | None:
    """The operating system's error behind a failed write, else ``None``: ``err`` itself, or the one safetensors'
    Rust writer reports only as text (``"... I/O error: No space left on device (os error 28)"``)."""
    if isinstance(err, OSError):
        return err
    from safetensors import SafetensorError

    found = re.search(r"\(os error (\d+)\)", str(err)) if isinstance(err, SafetensorError) else None
    if found is None:
        return None
    code = int(found.group(1))
    return OSError(code, os.strerror(code))


def _reason(err: OSError) -> str:
    name = errno.errorcode.get(err.errno) if err.errno is not None else None
    return (err.strerror or first_line(err)) + (f" ({name})" if name else "")


def _world() -> tuple[int, int]:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_world_size(), torch.distributed.get_rank()
    return 1, 0


# ----------------------------------------------------------------------------------------------------------
class FeatureCache:
    """Per-sample entries of backbone outputs under ``directory`` (see the module docstring).

    Args:
        directory: the cache folder (created).
        dtype: storage dtype, ``float32``, ``float16`` or ``bfloat16``.
        max_bytes: bound on the folder's size in bytes, shared evenly by DDP ranks (``None``: none).

    ``must_write``: ``False`` (training): a full disk while writing is warned about once and the cache writes no
    more; ``True`` (set by :func:`warm`): it raises :class:`~vggt_ft.errors.OutputError`. Other write failures
    (permissions, I/O errors) raise it either way.
    """

    def __init__(self, directory: str | Path, dtype: str = "float32", max_bytes: int | None = None) -> None:
        if dtype not in STORAGE_DTYPES:
            raise ValueError(f"feature cache dtype must be one of {sorted(STORAGE_DTYPES)}, got {dtype!r}")
        if max_bytes is not None and max_bytes < 0:
            raise ValueError(f"feature cache max_bytes must be >= 0 or None, got {max_bytes}")
        self.directory = Path(directory).expanduser()
        self.directory.mkdir(parents=True, exist_ok=True)
        self.dtype_name = dtype
        self.storage_dtype = STORAGE_DTYPES[dtype]
        self.max_bytes = max_bytes
        self._namespaces: dict[str, Path] = {}
        self._budget: int | None = None  # this rank's bytes left to write, set at the first write
        self._full_said = False
        self._bad_said = False
        self._disk_full = False
        self.must_write = False
        self.hits = self.misses = self.written = self.bytes_written = 0
        self.epoch_hits = self.epoch_misses = 0

    @classmethod
    def from_config(cls, config: "FeatureCacheConfig | dict | str | Path") -> "FeatureCache":
        if isinstance(config, (str, Path)):
            return cls(config)
        if isinstance(config, dict):
            config = FeatureCacheConfig(**config)
        return cls(config.dir, config.dtype, config.max_bytes)

    # -- layout -------------------------------------------------------------------------------------------
    def folder_bytes(self) -> int:
        """Bytes of every entry under the cache folder (all namespaces)."""
        return sum(p.stat().st_size for p in self.directory.glob(f"*/*{_SUFFIX}"))

    def namespace(self, spec: dict) -> tuple[str, Path]:
        """``(digest, folder)`` of a namespace ``spec`` (JSON-serialisable); writes its ``info.json`` once."""
        text = json.dumps({"format": FORMAT_VERSION, "storage_dtype": self.dtype_name, **spec}, sort_keys=True,
                          indent=1)
        digest = hashlib.sha256(text.encode()).hexdigest()
        if digest not in self._namespaces:
            folder = self.directory / digest[:16]
            info = folder / "info.json"
            try:
                folder.mkdir(parents=True, exist_ok=True)
                remove_stale_temporaries(folder)  # left by a writer killed mid-entry
                if not info.is_file() and not self._disk_full:
                    write_text_atomic(info, text + "\n")
            except OSError as err:
                self._write_failed(info, err)
            self._namespaces[digest] = folder
        return digest, self._namespaces[digest]

    @staticmethod
    def sample_key(namespace: str, sample: Tensor) -> str:
        digest = hashlib.sha256(namespace.encode() + b"|" + _describe(sample))
        digest.update(_tensor_bytes(sample))
        return digest.hexdigest()

    # -- entries ------------------------------------------------------------------------------------------
    def _read(self, path: Path, key: str, names: Sequence[str]) -> dict[str, Tensor] | None:
        from safetensors import safe_open

        try:
            with safe_open(str(path), framework="pt", device="cpu") as f:
                meta = f.metadata() or {}
                if meta.get("key") != key or sorted(f.keys()) != sorted(names):
                    raise ValueError(f"holds key {meta.get('key')} with {sorted(f.keys())}, expected {key} with "
                                     f"{sorted(names)}")
                stored = {n: f.get_tensor(n) for n in names}
            _verify(key, meta, stored)
            dtypes = json.loads(meta["dtypes"])
            wanted = {n: getattr(torch, str(dtypes[n]), None) for n in names}
            odd = sorted(n for n, d in wanted.items() if not isinstance(d, torch.dtype))
            if odd:
                raise ValueError(f"its dtypes metadata names no torch dtype for {odd}")
            return {n: stored[n].to(wanted[n]) for n in names}
        except Exception as err:  # noqa: BLE001 - a damaged entry is recomputed and rewritten
            if not self._bad_said:
                warnings.warn(f"feature cache: {path} is unreadable or damaged ({type(err).__name__}: {err}); "
                              "recomputing and rewriting it (said once)", stacklevel=3)
                self._bad_said = True
            return None

    def _room_for(self, nbytes: int) -> bool:
        if self._disk_full:
            return False
        if self.max_bytes is None:
            return True
        if self._budget is None:
            world, _ = _world()
            self._budget = max(0, self.max_bytes - self.folder_bytes()) // world
        if nbytes <= self._budget:
            return True
        if not self._full_said:
            warnings.warn(f"feature cache: {self.directory} reached max_bytes={self.max_bytes:,} (this rank's share "
                          f"{self._budget:,} bytes left, the next entry needs {nbytes:,}); new entries are no longer "
                          "written and their samples are computed every time (said once)", stacklevel=3)
            self._full_said = True
        return False

    def _write(self, path: Path, key: str, tensors: dict[str, Tensor], dtypes: dict[str, str]) -> None:
        nbytes = sum(t.numel() * t.element_size() for t in tensors.values())
        if not self._room_for(nbytes):
            return
        tensors = {n: t.detach().cpu().contiguous() for n, t in tensors.items()}
        dtypes_text = json.dumps(dtypes)
        meta = {"key": key, "format": str(FORMAT_VERSION), "dtypes": dtypes_text,
                "checksum": entry_checksum(key, dtypes_text, tensors)}
        try:
            save_safetensors_atomic(path, tensors, metadata=meta)  # atomic_write removes its temporary on error
        except Exception as err:  # noqa: BLE001 - safetensors reports the OS error as its own type
            self._write_failed(path, err)
            return
        size = path.stat().st_size
        self.written += 1
        self.bytes_written += size
        if self._budget is not None:
            self._budget -= size

    def _write_failed(self, path: Path, err: BaseException) -> None:
        """A write of ``path`` failed with ``err``: a full disk stops the cache's writes (said once) or, with
        :attr:`must_write`, raises; any other OS error raises; anything else is not the disk's and propagates."""
        cause = _os_error(err)
        if cause is None:
            raise err
        full = cause.errno in _DISK_FULL
        if full and not self.must_write:
            self._disk_full = True
            warnings.warn(f"feature cache: could not write {path}: {_reason(cause)}; no more entries are written "
                          f"to {self.directory} in this run and samples not cached yet are computed every time "
                          "(said once)", stacklevel=4)
            return
        hint = f"; free space under {self.directory} or set a smaller backbone.cache.max_bytes" if full else ""
        raise OutputError(f"feature cache: could not write {path}: {_reason(cause)}{hint}") from err

    def _store(self, name: str, value: Tensor) -> Tensor:
        """``value`` rounded to the storage dtype (floating outputs only), checked to still be finite."""
        if not value.is_floating_point() or value.dtype == self.storage_dtype:
            return value
        stored = value.to(self.storage_dtype)
        if self.storage_dtype == torch.float16 and not bool(torch.isfinite(stored).all()) \
                and bool(torch.isfinite(value).all()):
            raise ValueError(f"feature cache: {name} overflows float16 (max |value| "
                             f"{value.abs().max().item():.4g} > 65504); use dtype bfloat16 or float32")
        return stored

    def fetch(self, spec: dict, images: Tensor, names: Sequence[str],
              compute: Callable[[Tensor], dict[str, Tensor]]) -> dict[str, Tensor]:
        """Outputs ``names`` for a batch ``images`` ``[B, ...]``, read per sample or computed.

        ``compute(images[missed])`` returns ``{name: [b, ...]}`` for the missed samples (one call per batch); the
        result is ``{name: [B, ...]}`` on ``images``' device, in the dtype ``compute`` returned.
        """
        namespace, folder = self.namespace(spec)
        B = images.shape[0]
        keys = [self.sample_key(namespace, images[b]) for b in range(B)]
        rows: list[dict[str, Tensor] | None] = [None] * B
        for b, key in enumerate(keys):
            path = folder / f"{key}{_SUFFIX}"
            if path.is_file():
                rows[b] = self._read(path, key, names)
        missed = [b for b in range(B) if rows[b] is None]
        self.hits += B - len(missed)
        self.epoch_hits += B - len(missed)
        self.misses += len(missed)
        self.epoch_misses += len(missed)
        if missed:
            index = torch.tensor(missed, device=images.device)
            with torch.no_grad():
                fresh = compute(images if len(missed) == B else images.index_select(0, index))
            absent = sorted(set(names) - set(fresh))
            if absent:
                raise RuntimeError(f"feature cache: compute returned {sorted(fresh)}, lacking {absent}")
            for j, b in enumerate(missed):
                stored = {n: self._store(n, fresh[n][j]) for n in names}
                self._write(folder / f"{keys[b]}{_SUFFIX}", keys[b], stored, {n: str(fresh[n].dtype).removeprefix(
                    "torch.") for n in names})
                rows[b] = {n: stored[n].to(fresh[n].dtype) for n in names}
        device = images.device
        return {n: torch.stack([row[n].to(device, non_blocking=True) for row in rows]) for n in names}

    # -- reporting ----------------------------------------------------------------------------------------
    def summary(self) -> str:
        seen = self.epoch_hits + self.epoch_misses
        return (f"feature cache {self.directory}: {self.epoch_hits} of {seen} samples read back this epoch "
                f"(training and validation), {self.written} entries written "
                f"({self.bytes_written / 2**20:.1f} MiB, {self.dtype_name}) by this process")

    def new_epoch(self) -> None:
        """Restart the per-epoch counters (``epoch_hits``, ``epoch_misses``)."""
        self.epoch_hits = self.epoch_misses = 0


# ----------------------------------------------------------------------------------------------------------
def check_cacheable(backbone, policy: str) -> None:
    """Refuse a cache over a backbone whose aggregator trains: its outputs change every step."""
    if policy == "lora":
        raise ValueError("feature cache: trainable='lora' trains adapters inside the aggregator, so its outputs "
                         "change every step and cannot be cached; use trainable: frozen, or drop backbone.cache")
    check_frozen(backbone.model.aggregator, f"trainable={policy!r}")


def check_frozen(aggregator: nn.Module, why: str = "") -> None:
    trainable = [n for n, p in aggregator.named_parameters() if p.requires_grad]
    if trainable:
        raise ValueError(f"feature cache: the aggregator has {len(trainable)} trainable parameters (e.g. "
                         f"aggregator.{trainable[0]}{', ' + why if why else ''}); cached outputs would go stale "
                         "every step. Use trainable: frozen, or drop backbone.cache")


def _datasets(dataset) -> Iterable:
    """``dataset`` and every dataset it wraps (``.dataset`` of Subset / vggt-ft wrappers, ``.datasets`` of
    mixtures and ConcatDataset)."""
    stack, seen = [dataset], set()
    while stack:
        d = stack.pop()
        if d is None or id(d) in seen:
            continue
        seen.add(id(d))
        yield d
        stack.append(getattr(d, "dataset", None))
        stack.extend(getattr(d, "datasets", None) or [])


def check_dataset(dataset) -> None:
    """Refuse training data whose items change from epoch to epoch (``set_epoch``: new crops, windows,
    augmentations), unless the dataset declares a finite set with ``feature_cache_variants = N`` (its items
    repeat across at most N variants, each cached once)."""
    for d in _datasets(dataset):
        variants = getattr(d, "feature_cache_variants", None)
        if variants is not None:
            if not isinstance(variants, int) or variants < 1:
                raise ValueError(f"{type(d).__name__}.feature_cache_variants must be an integer >= 1, got "
                                 f"{variants!r}")
            continue
        per_epoch = callable(getattr(d, "set_epoch", None)) and not isinstance(d, torch.utils.data.Subset)
        if per_epoch and not getattr(d, "datasets", None):  # a mixture is judged by its parts
            raise ValueError(
                f"feature cache: the train dataset {type(d).__name__} draws new items every epoch (it has "
                "set_epoch: per-epoch windows, crops or augmentations), so cached features would be computed once "
                "and never read again. Turn its per-epoch randomness off, declare a finite set of variants with a "
                "class attribute feature_cache_variants = N, or drop backbone.cache")
        if getattr(d, "augment", False) is True:
            raise ValueError(f"feature cache: the train dataset {type(d).__name__} augments its items "
                             "(augment=True); set augment: false or drop backbone.cache")


# -- inspection, clean-up and warm-up (``vggt-ft cache info|clean|warm``) ---------------------------------------
# The layout FeatureCache writes, and nothing else: clean_cache deletes only files whose names match it.
_NAMESPACE_NAME = re.compile(r"^[0-9a-f]{16}$")
_ENTRY_NAME = re.compile(r"^[0-9a-f]{64}" + re.escape(_SUFFIX) + "$")
_INFO = "info.json"
_LAYOUT = (f"DIR/<16 hex digits>/{_INFO} and DIR/<16 hex digits>/<64 hex digits>{_SUFFIX} "
           "(backbone.cache.dir of a recipe)")


@dataclass
class CachedNamespace:
    """One namespace folder ``DIR/<name>`` as found on disk.

    ``info``: its parsed info.json (``None`` when missing or unreadable; ``problem`` says why, also when the file
    does not hash to the folder's name); ``entries``: its ``<key>.safetensors`` files; ``bytes``: the bytes of
    all its cache files (entries, info.json, temporaries); ``stale``: temporaries of writers killed mid-write
    (removable); ``live``: temporaries whose writer may still be running (a live pid on this host, or another
    host's on a shared filesystem: never touched); ``foreign``: anything else in the folder (never touched);
    ``written``: the newest modification time of its files, seconds since the epoch (reads do not change it).
    """

    folder: Path
    info: dict | None = None
    problem: str | None = None
    entries: list[Path] = field(default_factory=list)
    bytes: int = 0
    stale: list[Path] = field(default_factory=list)
    live: list[Path] = field(default_factory=list)
    foreign: list[Path] = field(default_factory=list)
    written: float = 0.0

    @property
    def name(self) -> str:
        return self.folder.name

    @property
    def cache_files(self) -> list[Path]:
        """What removing the namespace deletes: entries and temporaries first, info.json last (a clean that is
        killed midway leaves a namespace still described by its info.json; the next clean finishes it)."""
        info = self.folder / _INFO
        return [*self.entries, *self.stale] + ([info] if info.is_file() else [])


def _temporary(name: str) -> tuple[str, int] | None:
    """``(host, pid)`` of an :func:`vggt_ft.io.atomic_write` temporary of a cache file, else ``None``."""
    parsed = parse_temporary(name)
    if parsed is None or not (parsed[0] == _INFO or _ENTRY_NAME.match(parsed[0])):
        return None
    return parsed[1], parsed[2]


def _scan_namespace(folder: Path) -> CachedNamespace:
    ns = CachedNamespace(folder)
    for path in sorted(folder.iterdir()):
        try:
            stat = path.lstat()
        except FileNotFoundError:  # a writer's temporary, renamed meanwhile (its entry is seen on the next scan)
            continue
        if not S_ISREG(stat.st_mode):
            ns.foreign.append(path)  # a cache writes only plain files; never follow a link out of the folder
            continue
        temporary = _temporary(path.name)
        if path.name == _INFO:
            pass
        elif _ENTRY_NAME.match(path.name):
            ns.entries.append(path)
        elif temporary is not None:
            (ns.stale if temporary_is_stale(*temporary) else ns.live).append(path)
        else:
            ns.foreign.append(path)
            continue
        ns.bytes += stat.st_size
        ns.written = max(ns.written, stat.st_mtime)
    info = folder / _INFO
    if not info.is_file():
        ns.problem = f"no {_INFO} (its writer was killed before writing it)"
        return ns
    try:
        text = _read_info(info)
        parsed = json.loads(text)
    except (OSError, UnicodeDecodeError, ValueError) as err:
        ns.problem = f"{_INFO} is unreadable ({type(err).__name__}: {err})"
        return ns
    except RecursionError:  # json's C parser recurses once per level: [[[[...]]]] 100000 deep ends here
        ns.problem = f"{_INFO} is unreadable (nested too deeply to parse; FeatureCache writes a flat object)"
        return ns
    if not isinstance(parsed, dict):
        ns.problem = f"{_INFO} is unreadable (a JSON {type(parsed).__name__}, expected an object)"
        return ns
    ns.info = parsed
    # FeatureCache.namespace names the folder by the SHA-256 of info.json's text (without its final newline).
    if hashlib.sha256(text.removesuffix("\n").encode()).hexdigest()[:16] != folder.name:
        ns.problem = f"{_INFO} does not hash to the folder's name (edited by hand?)"
    return ns


_INFO_MAX_BYTES = 1 << 20  # FeatureCache writes a few KB; a larger file is not its and is not read into memory


def _read_info(path: Path) -> str:
    with path.open("rb") as f:
        data = f.read(_INFO_MAX_BYTES + 1)
    if len(data) > _INFO_MAX_BYTES:
        raise ValueError(f"larger than {_INFO_MAX_BYTES:,} bytes; FeatureCache writes a few KB")
    return data.decode("utf-8")


def _holds_namespaces(folder: Path) -> bool:
    """Whether ``folder`` is a cache folder itself (for the hint when its parent was given)."""
    try:
        return folder.is_dir() and not folder.is_symlink() and any(
            _NAMESPACE_NAME.match(q.name) and (q / _INFO).is_file() for q in folder.iterdir())
    except OSError:  # unreadable: not ours to judge
        return False


def _entries(n: int) -> str:
    return f"{n} entr{'y' if n == 1 else 'ies'}"


def scan_cache(directory: str | Path) -> tuple[list[CachedNamespace], list[Path]]:
    """The namespaces of the feature cache folder ``directory``, most recently written first, and the other
    entries of the folder (not the cache's: left alone).

    Raises ``FileNotFoundError`` / ``NotADirectoryError`` for a missing folder or a file, and ``ValueError`` for a
    non-empty folder without any namespace folder (not a cache folder, e.g. the run folder above it). A namespace
    folder is one named by 16 hex digits that holds a cache file (info.json, an entry or a temporary) or nothing.
    """
    directory = Path(directory).expanduser()
    if not directory.exists():
        raise FileNotFoundError(f"{directory}: no such folder; expected a feature cache folder, {_LAYOUT}")
    if not directory.is_dir():
        raise NotADirectoryError(f"{directory} is a file; expected a feature cache folder, {_LAYOUT}")
    namespaces, other = [], []
    for path in sorted(directory.iterdir()):
        if _NAMESPACE_NAME.match(path.name) and path.is_dir() and not path.is_symlink():
            ns = _scan_namespace(path)
            if ns.entries or ns.stale or ns.live or (path / _INFO).is_file() or not ns.foreign:
                namespaces.append(ns)
                continue
        other.append(path)
    if other and not namespaces:
        inner = [p.name for p in other if _holds_namespaces(p)]
        hint = f"; these subfolders are cache folders: {', '.join(inner[:5])}" if inner else ""
        raise ValueError(f"{directory} is not a feature cache folder: it holds no namespace folder (expected "
                         f"{_LAYOUT}); found {', '.join(p.name for p in other[:5])}"
                         f"{', ...' if len(other) > 5 else ''}{hint}")
    namespaces.sort(key=lambda ns: (-ns.written, ns.name))
    return namespaces, other


def _size(nbytes: int) -> str:
    for unit, scale in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if nbytes >= scale:
            return f"{nbytes / scale:.1f} {unit}"
    return f"{nbytes} B"


def describe_namespace(info: dict) -> str:
    """A namespace's info.json in one line: what is cached, the storage dtype, the frozen weights' digests, the
    architecture, and what computed it. A field of another type than FeatureCache writes reads as missing ("?")."""
    def mapping(value) -> dict:
        return value if isinstance(value, dict) else {}

    info = mapping(info)
    kind, layers = info.get("kind"), info.get("layers")
    if kind == "tokens":
        what = f"aggregated layers {layers}"
    elif kind == "dense":
        what = "dense track features (frozen DPT output)" + (f" and layers {layers}" if layers else "")
    else:
        what = f"kind {kind!r}, layers {layers}"
    config = mapping(info.get("config"))
    arch = ", ".join(f"{k} {config[k]}" for k in ("depth", "embed_dim", "num_heads", "patch_size") if k in config)
    compute = mapping(info.get("compute"))
    where = str(compute.get("device_name") or compute.get("device", "?"))
    if compute.get("cpu_capability"):
        where += f" ({compute['cpu_capability']})"
    if "tf32" in compute:
        where += f", tf32 {compute['tf32']}"
    weights = info.get("weights")
    weights = " ".join(str(w)[:12] for w in weights) if isinstance(weights, list) else ""
    return (f"{what}, {info.get('storage_dtype', '?')}; weights sha256 {weights or '?'}; config: {arch or '?'}; "
            f"computed on {where}, autocast {compute.get('autocast') or 'off'}, matmul precision "
            f"{compute.get('float32_matmul_precision', '?')}, torch {compute.get('torch', '?')}; "
            f"format {info.get('format', '?')}")


def _when(seconds: float) -> str:
    from datetime import datetime, timezone

    return datetime.fromtimestamp(seconds, timezone.utc).strftime("%Y-%m-%d %H:%M UTC") if seconds else "never"


def cache_info(directory: str | Path) -> list[str]:
    """``vggt-ft cache info``: a header with the totals, then per namespace (most recently written first) its
    name, entry count, bytes, last write and :func:`describe_namespace`."""
    namespaces, other = scan_cache(directory)
    total = sum(ns.bytes for ns in namespaces)
    lines = [f"{Path(directory).expanduser()}: {len(namespaces)} namespace(s), "
             f"{_entries(sum(len(ns.entries) for ns in namespaces))}, {_size(total)} ({total:,} bytes); "
             "most recently written first"]
    for ns in namespaces:
        lines.append(f"{ns.name}  {_entries(len(ns.entries))}  {_size(ns.bytes)} ({ns.bytes:,} bytes)  "
                     f"written {_when(ns.written)}")
        lines.append(f"    {describe_namespace(ns.info) if ns.info is not None else ns.problem}")
        if ns.info is not None and ns.problem:
            lines.append(f"    note: {ns.problem}")
        if ns.stale:
            lines.append(f"    {len(ns.stale)} temporary file(s) of killed writes (vggt-ft cache clean removes them)")
        if ns.live:
            lines.append(f"    {len(ns.live)} temporary file(s) of a writer that may still run (in use)")
        for path in ns.foreign:
            lines.append(f"    not a cache file (left alone): {path.name}")
    for path in other:
        lines.append(f"not a cache namespace (left alone): {path.name}")
    return lines


@dataclass
class CleanReport:
    """What :func:`clean_cache` removed (or, with ``dry_run``, would remove).

    ``removed``: the namespaces removed; ``in_use``: selected namespaces kept because a writer may still be
    writing to them; ``temporaries``: stale temporaries removed from namespaces that stay; ``freed``: bytes of
    every file removed; ``left``: paths inside removed namespaces that are not the cache's (kept, with their folder).
    """

    directory: Path
    dry_run: bool
    removed: list[CachedNamespace] = field(default_factory=list)
    in_use: list[CachedNamespace] = field(default_factory=list)
    temporaries: list[Path] = field(default_factory=list)
    freed: int = 0
    left: list[Path] = field(default_factory=list)

    def lines(self) -> list[str]:
        """The report as printed by ``vggt-ft cache clean``."""
        verb = "would remove" if self.dry_run else "removed"
        out = [f"{verb} namespace {ns.name}: {_entries(len(ns.entries))}, {_size(ns.bytes)} ({ns.bytes:,} bytes); "
               f"{describe_namespace(ns.info) if ns.info is not None else ns.problem}" for ns in self.removed]
        out += [f"kept namespace {ns.name}: in use, a writer may still be writing to it ({ns.live[0].name})"
                for ns in self.in_use]
        if self.temporaries:
            out.append(f"{verb} {len(self.temporaries)} temporary file(s) of killed writes")
        out += [f"left alone (not a cache file): {path}" for path in self.left]
        out.append(f"{'would free' if self.dry_run else 'freed'} {_size(self.freed)} ({self.freed:,} bytes) in "
                   f"{self.directory}" + ("" if self.removed or self.in_use else
                                          "; no namespace selected (--keep-newest N, --namespace PREFIX or --all)"))
        return out


def select_namespaces(namespaces: Sequence[CachedNamespace], keep_newest: int | None = None,
                      prefixes: Sequence[str] = (), remove_all: bool = False) -> list[CachedNamespace]:
    """The namespaces to remove: all of them, all but the ``keep_newest`` most recently written, or those whose
    names start with each of ``prefixes`` (each must match exactly one: a typo or an ambiguous prefix is an
    error, never a wider deletion). Nothing selected: none."""
    if sum([keep_newest is not None, bool(prefixes), remove_all]) > 1:
        raise ValueError("give one of keep_newest, prefixes and remove_all")
    if remove_all:
        return list(namespaces)
    if keep_newest is not None:
        if keep_newest < 1:
            raise ValueError(f"--keep-newest must be >= 1 (--all removes every namespace), got {keep_newest}")
        return list(namespaces[keep_newest:])  # scan_cache sorts the most recently written first
    chosen: list[CachedNamespace] = []
    for prefix in prefixes:
        if not re.fullmatch(r"[0-9a-f]{1,16}", prefix):
            raise ValueError(f"--namespace {prefix!r}: expected 1 to 16 lowercase hex digits, the start of a "
                             "namespace's folder name (vggt-ft cache info lists them)")
        matches = [ns for ns in namespaces if ns.name.startswith(prefix)]
        if len(matches) != 1:
            names = ", ".join(ns.name for ns in matches) or f"none of {', '.join(ns.name for ns in namespaces)}"
            raise ValueError(f"--namespace {prefix} matches {len(matches)} namespaces ({names}); give a prefix of "
                             "exactly one (vggt-ft cache info lists them)")
        if matches[0] not in chosen:
            chosen.append(matches[0])
    return chosen


def clean_cache(directory: str | Path, keep_newest: int | None = None, prefixes: Sequence[str] = (),
                remove_all: bool = False, dry_run: bool = False) -> CleanReport:
    """Remove whole namespaces of the cache folder ``directory`` (:func:`select_namespaces`) and, in the others,
    the temporaries of killed writes; ``dry_run``: remove nothing, report what would go.

    Only files of the cache's own layout are deleted (entries, info.json, :func:`vggt_ft.io.atomic_write`
    temporaries of them); a namespace folder is removed once empty, and one holding anything else stays with
    it. A selected namespace holding a temporary of a writer that may still run (a live pid on this host,
    another host's) is kept whole: a training run is filling it. Sizes are in bytes.
    """
    namespaces, _ = scan_cache(directory)
    selected = select_namespaces(namespaces, keep_newest, prefixes, remove_all)
    report = CleanReport(Path(directory).expanduser(), dry_run)
    doomed: list[Path] = []
    for ns in namespaces:
        if ns in selected and ns.live:
            report.in_use.append(ns)
        elif ns in selected:
            report.removed.append(ns)
            report.left += ns.foreign
            doomed += ns.cache_files
        else:
            report.temporaries += ns.stale
            doomed += ns.stale
    for path in doomed:
        try:
            size = path.stat().st_size
            if not dry_run:
                path.unlink()
        except FileNotFoundError:  # removed meanwhile (another clean, or a writer's os.replace of a temporary)
            continue
        report.freed += size
    if not dry_run:
        for ns in report.removed:
            if not ns.foreign:
                try:
                    ns.folder.rmdir()
                except OSError:  # a writer added a file meanwhile: keep the folder and what it holds
                    pass
    return report


def warm(cache: FeatureCache, passes: Sequence[tuple[str, Iterable, int | None]],
         step: Callable[[object, str], None]) -> list[str]:
    """Fill ``cache`` before training: ``step(batch, stage)`` (the task's forward on a batch, which reads or
    computes its backbone outputs through ``cache``) on the first ``count`` batches of each ``(stage, batches,
    count)`` pass (``None``: all), with a progress bar on stderr. Returns a line per pass: lookups computed (and how many were
    written, in bytes), read back. An entry that cannot be written (a full disk) raises
    :class:`~vggt_ft.errors.OutputError` naming it (:attr:`FeatureCache.must_write`)."""
    import itertools

    from tqdm.auto import tqdm

    lines = []
    must_write, cache.must_write = cache.must_write, True
    try:
        for stage, batches, count in passes:
            hits, misses, written, nbytes = cache.hits, cache.misses, cache.written, cache.bytes_written
            done = 0
            with tqdm(total=count, desc=f"warming the feature cache ({stage})", unit="batch",
                      file=sys.stderr) as bar:
                for batch in itertools.islice(batches, count):
                    step(batch, stage)
                    done += 1
                    bar.update(1)
                    bar.set_postfix(computed=cache.misses - misses, cached=cache.hits - hits, refresh=False)
            lines.append(f"{stage}: {done} batches, {cache.misses - misses} samples computed "
                         f"({cache.written - written} entries written, {_size(cache.bytes_written - nbytes)}), "
                         f"{cache.hits - hits} already cached")
    finally:
        cache.must_write = must_write
    if any(count != 0 for _, _, count in passes) and not cache.hits + cache.misses:
        raise ValueError("the task never read its backbone through the feature cache: nothing was warmed")
    return lines
