"""Checkpoint files: safe and checked reading, atomic writing, and slim checkpoints that leave out a frozen
backbone's weights.

Every checkpoint a user hands us (``--ckpt_path``, ``vggt-ft export``) is read with ``torch.load(...,
weights_only=True)``: a pickle naming any global outside torch's tensor allow-list is refused before anything in it
runs. Ours hold tensors and plain values only, so nothing needs to be added to that allow-list.

A checkpoint of a task whose backbone weights come from a file does not copy the frozen tensors (5 GB for
VGGT-1B) every save: it records where they come from (path, size and SHA-256) and loading takes them from there
again, after checking that the file is the same.
Trainable tensors, LoRA adapters and anything not from that file are always saved.
"""

from __future__ import annotations

import contextvars
import os
import pickle
import re
import warnings
import zipfile
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch.plugins.io import TorchCheckpointIO

from vggt_ft.errors import InputError
from vggt_ft.io import atomic_write

SLIM_KEY = "vggt_ft_slim"
TASK_KEY = "vggt_ft_task"  # {"class": "module.Qualname", "recipe": [config files]}, written by TaskModule


class CheckpointError(InputError):
    """A checkpoint file that cannot be used: missing, truncated, not a checkpoint, unsafe, or of another task."""


def _first_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return text[0] if text else type(err).__name__


def load_checkpoint_file(path: str | Path, map_location: Any = "cpu", mmap: bool = False,
                         values: bool = True) -> dict:
    """A Lightning checkpoint as a dict, read with ``weights_only=True``; every failure is one
    :class:`CheckpointError` (or ``FileNotFoundError``) naming the file and what is wrong with it.

    ``mmap=True`` maps tensors instead of reading them (to peek at a large checkpoint's config). A sharded
    checkpoint folder (:mod:`vggt_ft.sharded_checkpoint`) is put together into the same dict; with
    ``values=False`` its tensors are shapes on the meta device, nothing read.
    """
    from vggt_ft.sharded_checkpoint import is_sharded_checkpoint, read_sharded

    path = Path(path)
    if is_sharded_checkpoint(path):
        return read_sharded(path, values=values, map_location=map_location)
    if path.is_dir():
        raise CheckpointError(f"{path}: a folder, not a checkpoint (a sharded checkpoint folder holds meta.ckpt)")
    return _load_torch_file(path, map_location, mmap)


def _load_torch_file(path: Path, map_location: Any, mmap: bool, require_state_dict: bool = True) -> dict:
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    size = path.stat().st_size
    if size == 0:
        raise CheckpointError(f"{path}: empty file (0 bytes), not a checkpoint")
    if mmap and not zipfile.is_zipfile(path):
        mmap = False  # legacy (pre-1.6) torch files cannot be mapped; the load below then reports what it is
    try:
        obj = torch.load(path, map_location=map_location, weights_only=True, mmap=mmap)
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError, KeyError, IndexError, TypeError,
            AttributeError, UnicodeDecodeError, zipfile.BadZipFile) as err:
        found = re.search(r"(?:unsupported|Unsupported global:) GLOBAL ([\w.]+)", str(err))
        if isinstance(err, pickle.UnpicklingError) and found:
            raise CheckpointError(f"{path}: refused: it asks to load the Python global {found.group(1)}, which no "
                                  "vggt-ft checkpoint contains (read with weights_only=True, so nothing in it ran)"
                                  ) from None
        raise CheckpointError(f"{path}: not a readable torch checkpoint ({size} bytes; truncated or corrupt?): "
                              f"{_first_line(err)}") from None
    if not isinstance(obj, dict) or (require_state_dict and not isinstance(obj.get("state_dict"), dict)):
        raise CheckpointError(f"{path}: not a Lightning checkpoint (expected a dict with a 'state_dict', got "
                              f"{type(obj).__name__}{' with keys ' + str(sorted(obj)[:8]) if isinstance(obj, dict) else ''})")
    return obj


def task_class_path(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


def recorded_task(checkpoint: dict) -> str | None:
    """The task class a checkpoint was written by: our record, else the recipe config Lightning kept."""
    record = checkpoint.get(TASK_KEY)
    if isinstance(record, dict) and isinstance(record.get("class"), str):
        return record["class"]
    hparams = checkpoint.get("hyper_parameters")
    class_path = hparams.get("_class_path") if isinstance(hparams, dict) else None
    return class_path if isinstance(class_path, str) else None


def check_task_matches(checkpoint: dict, task_cls: type, source: str) -> None:
    """Refuse a checkpoint written by another task class (an NVS checkpoint given to ``validate geometry``)."""
    recorded = recorded_task(checkpoint)
    if recorded is None:
        return  # written by plain Lightning / the Python API: the state-dict check still applies
    mine = task_class_path(task_cls)
    if recorded == mine:
        return
    from vggt_ft.checkpoint_trust import registered_task

    resolved = registered_task(recorded)  # among imported tasks only: a checkpoint never chooses a module to import
    if resolved is None and recorded.rsplit(".", 1)[-1] == task_cls.__name__:
        return  # a short class_path (``GeometryTask``) naming this task
    if resolved is not None and issubclass(resolved, task_cls):
        return  # TaskModule.load_from_checkpoint(...) builds whichever task the checkpoint names
    recipe = (checkpoint.get(TASK_KEY) or {}).get("recipe") or []
    made_by = f" by the recipe {', '.join(recipe)}" if recipe else ""
    raise CheckpointError(f"{source} was written by the task {recorded}{made_by}, but this run's task is {mine}: "
                          "give a checkpoint of the same task (or run the recipe it came from)")


def resolve_class(class_path: Any) -> type | None:
    """The class a dotted ``class_path`` names, or ``None`` (not dotted, not importable, not a class).

    It imports the module: only for class paths of the user's own recipe or command, never for one a checkpoint
    names (:mod:`vggt_ft.checkpoint_trust` reads those)."""
    import importlib

    if not isinstance(class_path, str) or "." not in class_path:
        return None
    module, _, name = class_path.rpartition(".")
    try:
        cls = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError, ValueError):
        return None
    return cls if isinstance(cls, type) else None


# The file being loaded, for error messages of loads that do not go through a Trainer (``vggt-ft export``).
loading_source: contextvars.ContextVar[str | None] = contextvars.ContextVar("loading_source", default=None)


def check_state_dict_fits(state_dict: dict, module: torch.nn.Module, source: str) -> None:
    """Missing, unexpected or mis-shaped tensors, listed in one error before Lightning's strict load."""
    from vggt_ft.backbone.weights import CheckpointMismatchError, mismatch_report

    report = mismatch_report(module.state_dict(), state_dict, source)
    if report:
        raise CheckpointMismatchError(report)


def atomic_torch_save(obj: Any, path: str | Path) -> None:
    """``torch.save`` through a temporary file in the target folder and an atomic rename (no partial files).

    A write that fails in the operating system (a full disk, a file size limit, permissions) raises
    :class:`~vggt_ft.errors.OutputError` naming ``path`` and the cause; the file already at ``path`` is kept.
    """
    from vggt_ft.errors import OutputError, VggtFtError, first_line

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())

    try:
        atomic_write(path, write)
    except (OSError, RuntimeError) as err:
        if isinstance(err, VggtFtError):
            raise
        # torch.save's writer turns the file's OSError into "RuntimeError: ... unexpected pos", keeping the
        # OSError only as the context.
        cause: BaseException | None = err
        while cause is not None and not isinstance(cause, OSError):
            cause = cause.__cause__ or cause.__context__
        if cause is None:
            raise
        kept = f"; the previous {Path(path).name} is kept" if Path(path).is_file() else ""
        raise OutputError(f"{path}: could not write the checkpoint: {cause.strerror or first_line(cause)}{kept}"
                          ) from err


def _replace_sharded_with_file(checkpoint: dict, folder: Path) -> None:
    """A run resumed from a sharded checkpoint without sharding (another strategy, one device) writes its next
    checkpoint under the folder's name: the file replaces the folder once it is complete; never another folder."""
    import uuid

    from vggt_ft.io import temporary_name
    from vggt_ft.sharded_checkpoint import not_replaceable, replaceable, swap_in

    if not replaceable(folder):
        raise not_replaceable(folder)
    staging = folder.with_name(temporary_name(folder.name, uuid.uuid4().hex[:12]))
    atomic_torch_save(checkpoint, staging)
    swap_in(staging, folder)


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning's torch checkpoint IO, but a crash mid-save leaves the previous file intact.

    (Lightning's own ``_atomic_save`` serialises to memory, then streams into the final path, which a crash
    can still truncate.) Remote paths (fsspec URLs) fall back to Lightning's writer.
    """

    def save_checkpoint(self, checkpoint: dict, path, storage_options: Any | None = None) -> None:
        """Write ``checkpoint`` to ``path`` atomically (:func:`atomic_torch_save`: a full disk raises
        :class:`~vggt_ft.errors.OutputError` naming the file and keeps the previous one)."""
        if storage_options is not None:
            raise TypeError("AtomicCheckpointIO takes no storage_options")
        if "://" in str(path) and not str(path).startswith("file://"):
            return super().save_checkpoint(checkpoint, path, storage_options)
        # A file:// URL is a local path: written as given it would land under a folder named "file:".
        local = Path(str(path).removeprefix("file://"))
        if local.is_dir() and not local.is_symlink():
            _replace_sharded_with_file(checkpoint, local)
        else:
            atomic_torch_save(checkpoint, local)

    def remove_checkpoint(self, path) -> None:
        """Remove a superseded checkpoint file, never a folder: Lightning's removes recursively, and the path may
        come from a restored callback state (which :func:`~vggt_ft.checkpoint_trust.confine_callback_paths`
        also confines to the callback's folder)."""
        if "://" in str(path) and not str(path).startswith("file://"):
            return super().remove_checkpoint(path)
        from vggt_ft.sharded_checkpoint import remove_sharded

        local = str(path).removeprefix("file://")
        if os.path.islink(local) or os.path.isfile(local):
            os.unlink(local)
        elif remove_sharded(local):
            pass  # a sharded checkpoint folder holding only its own files
        elif os.path.exists(local):
            warnings.warn(f"kept {local}: a superseded checkpoint is a file, and this is not one")

    def load_checkpoint(self, path, map_location: Any | None = None, weights_only: bool | None = None) -> dict:
        if "://" in str(path) and not str(path).startswith("file://"):
            return super().load_checkpoint(path, map_location=map_location, weights_only=True)
        return load_checkpoint_file(str(path).removeprefix("file://"), map_location=map_location or "cpu")


def slim_state_dict(state_dict: dict[str, torch.Tensor], backbone, prefix: str = "backbone.") -> tuple[dict, dict | None]:
    """Drop the backbone tensors that are frozen and come unchanged from its weights file.

    Returns the slimmer state dict and the record to store beside it (``None`` when nothing was dropped).
    """
    fingerprint = backbone.weights_fingerprint()
    if fingerprint is None:
        return state_dict, None
    # LoRA keeps each adapted layer's base weight under its reference name: frozen and from the file, it drops too.
    frozen = {f"{prefix}model.{n}" for n, p in backbone.model.named_parameters() if not p.requires_grad}
    kept = {k: v for k, v in state_dict.items() if k not in frozen}
    dropped = sorted(set(state_dict) - set(kept))
    if not dropped:
        return state_dict, None
    return kept, {**fingerprint, "prefix": prefix, "dropped": dropped}


def check_slim_record(record: dict, backbone, source: str = "checkpoint") -> None:
    """The tensors a slim checkpoint left out (``record``, :func:`slim_state_dict`'s) come from the weights file
    ``backbone`` was built from: the same file (by its SHA-256), else an error naming both."""
    current = backbone.weights_fingerprint()
    if current is None:
        raise ValueError(f"{source} leaves out the frozen backbone tensors, which come from {record['path']}; "
                         "build the backbone with those weights (backbone.init_args.weights) to load it")
    if current.get("sha256") != record.get("sha256"):
        raise ValueError(f"{source} was saved against backbone weights {record['path']} (sha256 "
                         f"{record.get('sha256', '?')[:12]}...), but the backbone now loads {current['path']} (sha256 "
                         f"{current['sha256'][:12]}...): the frozen tensors it leaves out would come from another file")


def fill_slim_state_dict(checkpoint: dict, backbone, source: str = "checkpoint") -> None:
    """Put back the tensors :func:`slim_state_dict` left out, from the backbone as its weights file built it."""
    record = checkpoint.get(SLIM_KEY)
    if record is None:
        return
    check_slim_record(record, backbone, source)
    prefix = record["prefix"]
    own = backbone.model.state_dict()
    missing = []
    for key in record["dropped"]:
        name = key[len(prefix) + len("model."):]
        if name not in own:
            missing.append(name)
            continue
        checkpoint["state_dict"][key] = own[name]
    if missing:
        raise ValueError(f"{source}: the backbone has no tensors {missing[:5]} that the checkpoint expects from its "
                         "weights file")
