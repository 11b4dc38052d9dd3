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

Tools (``vggt-ft cache info|clean|warm``) live in :mod:`vggt_ft.backbone.cache_tools`.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import warnings
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch
from torch import Tensor, nn

from vggt_ft.errors import OutputError, first_line
from vggt_ft.io import remove_stale_temporaries, save_safetensors_atomic, write_text_atomic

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
