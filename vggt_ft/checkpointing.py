"""Checkpoint writing: atomic files, and slim checkpoints that leave out a frozen backbone's weights.

A checkpoint of a task whose backbone weights come from a file does not copy the frozen tensors (5 GB for
VGGT-1B) every save: it records where they come from (path, size and SHA-256) and loading takes them from there
again, after checking that the file is the same.
Trainable tensors, LoRA adapters and anything not from that file are always saved.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch.plugins.io import TorchCheckpointIO

from vggt_ft.io import atomic_write

SLIM_KEY = "vggt_ft_slim"


def atomic_torch_save(obj: Any, path: str | Path) -> None:
    """``torch.save`` through a temporary file in the target folder and an atomic rename (no partial files)."""
    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())

    atomic_write(path, write)


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning's torch checkpoint IO, but a crash mid-save leaves the previous file intact.

    (Lightning's own ``_atomic_save`` serialises to memory, then streams into the final path, which a crash
    can still truncate.) Remote paths (fsspec URLs) fall back to Lightning's writer.
    """

    def save_checkpoint(self, checkpoint: dict, path, storage_options: Any | None = None) -> None:
        if storage_options is not None:
            raise TypeError("AtomicCheckpointIO takes no storage_options")
        if "://" in str(path) and not str(path).startswith("file://"):
            return super().save_checkpoint(checkpoint, path, storage_options)
        atomic_torch_save(checkpoint, path)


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


def fill_slim_state_dict(checkpoint: dict, backbone, source: str = "checkpoint") -> None:
    """Put back the tensors :func:`slim_state_dict` left out, from the backbone as its weights file built it."""
    record = checkpoint.get(SLIM_KEY)
    if record is None:
        return
    current = backbone.weights_fingerprint()
    if current is None:
        raise ValueError(f"{source} leaves out the frozen backbone tensors, which come from {record['path']}; "
                         "build the backbone with those weights (backbone.init_args.weights) to load it")
    if current.get("sha256") != record.get("sha256"):
        raise ValueError(f"{source} was saved against backbone weights {record['path']} (sha256 "
                         f"{record.get('sha256', '?')[:12]}...), but the backbone now loads {current['path']} (sha256 "
                         f"{current['sha256'][:12]}...): the frozen tensors it leaves out would come from another file")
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
