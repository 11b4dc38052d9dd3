"""The feature cache's tools (``vggt-ft cache``): ``info DIR`` lists the namespaces (:func:`cache_info`: what each
was keyed on, entries, bytes), ``clean DIR`` removes whole namespaces and killed writes' temporaries
(:func:`clean_cache`; only files of the layout :class:`~vggt_ft.backbone.cache.FeatureCache` writes are ever
deleted), ``warm RECIPE ...`` fills a recipe's cache before training (:func:`warm`).

Read-only or deleting, never writing entries themselves: the cache at run time is :mod:`vggt_ft.backbone.cache`.
"""

from __future__ import annotations

import hashlib
import json
import re
import sys
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from stat import S_ISREG

from vggt_ft.io import parse_temporary, temporary_is_stale

from .cache import _SUFFIX, FeatureCache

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
