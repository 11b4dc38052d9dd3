"""Sharded checkpoints of FSDP2 runs (``FSDP2Strategy(sharded_checkpoints=True)``): each rank writes only what it
holds, and nothing in the files is code.

A checkpoint is a folder (named like the file it replaces, e.g. ``last.ckpt/``)::

    meta.ckpt                                the checkpoint without its tensors (loops, callbacks, hyper-parameters,
                                             optimiser hyper-parameters) and the layout of every tensor; a torch
                                             file read with ``weights_only=True``, as every checkpoint here is
    rank-00000-of-00002.safetensors ...      per rank, its shard of each sharded tensor (FSDP2 shards along
                                             dim 0, ``torch.chunk``'s split), and on rank 0 the unsharded ones

Tensor keys: ``state_dict/<name>`` (the task's parameters and buffers) and ``optimizer/<i>/<name>/<stat>`` (AdamW's
``exp_avg``, ``exp_avg_sq``, ``step``; ``<name>`` is the parameter's). PyTorch's own sharded format
(``torch.distributed.checkpoint``) is not used: reading its metadata unpickles it.

:func:`read_sharded` puts a folder back together into an ordinary Lightning checkpoint dict (whole tensors, the
optimiser state keyed by parameter index as ``torch.optim`` saves it), so ``vggt-ft export``, ``validate`` /
``test`` / ``predict --ckpt_path`` and a resume under any strategy read it as they read a file. Every missing,
extra or misshapen piece is one :class:`~vggt_ft.checkpointing.CheckpointError` naming the folder and the tensor.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import torch

FORMAT = "vggt-ft-sharded-1"
META = "meta.ckpt"
LAYOUT_KEY = "vggt_ft_sharded"
_SHARD = re.compile(r"rank-(\d{5})-of-(\d{5})\.safetensors")

__all__ = ["FORMAT", "META", "index_keyed", "is_sharded_checkpoint", "not_replaceable", "only_its_own_files",
           "read_sharded", "rekey_optimizer_state", "remove_sharded", "replaceable", "shard_name", "split_checkpoint",
           "swap_in"]


def shard_name(rank: int, world_size: int) -> str:
    return f"rank-{rank:05d}-of-{world_size:05d}.safetensors"


def is_sharded_checkpoint(path: str | Path) -> bool:
    """A folder holding ``meta.ckpt``: what :func:`write <split_checkpoint>` makes (checked in full when read)."""
    path = Path(path)
    return path.is_dir() and (path / META).is_file()


def _local(value: Any, key: str) -> tuple[torch.Tensor, bool]:
    """``(tensor this rank stores, sharded?)``: a DTensor's local shard (FSDP2's ``Shard(0)``), or the tensor."""
    from torch.distributed.tensor import DTensor, Shard

    if isinstance(value, DTensor):
        if tuple(value.placements) != (Shard(0),):
            raise ValueError(f"sharded checkpoint: {key} is placed {value.placements}; only FSDP2's Shard(0) is "
                             "written (no tensor parallelism)")
        return value.to_local().detach().cpu().contiguous(), True
    return value.detach().cpu().contiguous(), False


def split_checkpoint(checkpoint: dict, rank: int, world_size: int) -> tuple[dict, dict[str, torch.Tensor]]:
    """A checkpoint whose ``state_dict`` and ``optimizer_states`` hold FSDP2's sharded state (Lightning's
    ``ModelParallelStrategy`` with distributed state dicts: DTensors, the optimiser keyed by parameter name) ->
    ``(meta, tensors)``: what rank 0 writes as ``meta.ckpt`` (the same on every rank) and this rank's tensors."""
    tensors: dict[str, torch.Tensor] = {}
    layout: dict[str, dict] = {}

    def put(key: str, value: torch.Tensor) -> None:
        local, sharded = _local(value, key)
        layout[key] = {"shape": list(value.shape), "sharded": sharded, "dtype": str(value.dtype)}
        if sharded or rank == 0:
            tensors[key] = local

    meta = {k: v for k, v in checkpoint.items() if k not in ("state_dict", "optimizer_states")}
    for name, value in checkpoint["state_dict"].items():
        put(f"state_dict/{name}", value)
    optimizers = []
    for index, optimizer in enumerate(checkpoint.get("optimizer_states", [])):
        numbers: dict[str, dict] = {}
        for name, stats in optimizer["state"].items():
            for stat, value in stats.items():
                if torch.is_tensor(value):
                    put(f"optimizer/{index}/{name}/{stat}", value)
                else:
                    numbers.setdefault(name, {})[stat] = value
        optimizers.append({"param_groups": optimizer["param_groups"], "numbers": numbers})
    meta[LAYOUT_KEY] = {"format": FORMAT, "world_size": world_size, "tensors": layout,
                        "state_dict": list(checkpoint["state_dict"]), "optimizers": optimizers}
    return meta, tensors


def rekey_optimizer_state(state: dict, keys: dict) -> dict:
    """An optimiser state dict with every parameter key (in ``state`` and in the groups' ``params``) mapped
    through ``keys``: between names (torch.distributed's state dicts) and indices (torch.optim's)."""
    return {"state": {keys[k]: value for k, value in state["state"].items()},
            "param_groups": [{**group, "params": [keys[k] for k in group["params"]]} for group in state["param_groups"]]}


def index_keyed(state: dict) -> dict:
    """An optimiser state keyed by parameter name -> keyed by index, as ``torch.optim.Optimizer.state_dict`` keys
    it: the n-th parameter of the groups, in their order."""
    order = [name for group in state["param_groups"] for name in group["params"]]
    return rekey_optimizer_state(state, {name: i for i, name in enumerate(order)})


def _error(message: str):
    from vggt_ft.checkpointing import CheckpointError

    return CheckpointError(message)


def read_sharded(folder: str | Path, values: bool = True, map_location: Any = "cpu") -> dict:
    """The checkpoint in ``folder`` as one Lightning checkpoint dict (module doc), ``meta.ckpt`` read as every
    checkpoint file is (``weights_only``, onto ``map_location``). ``values=False``: tensors of the right shapes and dtypes on the meta
    device, nothing read from the shards (the ranks that receive rank 0's values in a resume)."""
    from safetensors import safe_open

    from vggt_ft.checkpointing import _load_torch_file

    folder = Path(folder)
    meta = _load_torch_file(folder / META, map_location, mmap=False, require_state_dict=False)
    record = meta.pop(LAYOUT_KEY, None)
    if not isinstance(record, dict) or record.get("format") != FORMAT:
        raise _error(f"{folder}: {META} is not a vggt-ft sharded checkpoint's (format {FORMAT!r} expected)")
    world = record.get("world_size")
    # Shard names hold five digits: a count outside them (or not a count) names no folder this toolkit writes.
    if not isinstance(world, int) or isinstance(world, bool) or not 1 <= world <= 99999:
        raise _error(f"{folder}: {META} gives world_size {world!r}; expected a number of ranks in 1..99999")
    layout = record.get("tensors")
    names = record.get("state_dict")
    if not isinstance(layout, dict) or not isinstance(names, list) or not isinstance(record.get("optimizers"), list):
        raise _error(f"{folder}: {META} lacks its tensor layout ('tensors', 'state_dict', 'optimizers')")
    unlisted = [n for n in names if f"state_dict/{n}" not in layout]
    if unlisted:
        raise _error(f"{folder}: {META} lists state_dict/{unlisted[0]} without its layout")
    expected = {shard_name(r, world) for r in range(world)}
    present = {p.name for p in folder.iterdir() if _SHARD.fullmatch(p.name)}
    if present != expected:
        missing, extra = sorted(expected - present), sorted(present - expected)
        raise _error(f"{folder}: written by {world} ranks, but " + (f"{missing[0]} is missing" if missing else
                                                                     f"{extra[0]} is not one of them"))
    dtypes = {str(d): d for d in (torch.float32, torch.float64, torch.float16, torch.bfloat16, torch.int64,
                                  torch.int32, torch.uint8, torch.bool, torch.int8, torch.int16)}
    whole: dict[str, torch.Tensor] = {}
    if values:
        handles = [safe_open(str(folder / shard_name(r, world)), framework="pt") for r in range(world)]
        held = [set(h.keys()) for h in handles]
        stray = sorted(set().union(*held) - set(layout))
        if stray:
            raise _error(f"{folder}: a shard holds {stray[0]}, which {META} does not list")
        for key, info in layout.items():
            if info["sharded"]:
                lacking = [r for r in range(world) if key not in held[r]]
                if lacking:
                    raise _error(f"{folder}: {shard_name(lacking[0], world)} lacks its shard of {key}")
                tensor = torch.cat([h.get_tensor(key) for h in handles], dim=0)
            else:
                if key not in held[0]:
                    raise _error(f"{folder}: {shard_name(0, world)} lacks {key}")
                tensor = handles[0].get_tensor(key)
            if list(tensor.shape) != info["shape"]:
                raise _error(f"{folder}: {key} puts together as {list(tensor.shape)}, but {META} says "
                             f"{info['shape']}")
            whole[key] = tensor
    else:
        for key, info in layout.items():
            whole[key] = torch.empty(info["shape"], dtype=dtypes.get(info["dtype"], torch.float32), device="meta")

    checkpoint = dict(meta)
    checkpoint["state_dict"] = {name: whole[f"state_dict/{name}"] for name in names}
    optimizer_states = []
    for index, optimizer in enumerate(record["optimizers"]):
        grouped = {name for group in optimizer["param_groups"] for name in group["params"]}
        state: dict[str, dict] = {}
        prefix = f"optimizer/{index}/"
        for key, tensor in whole.items():
            if key.startswith(prefix):
                name, stat = key[len(prefix):].rsplit("/", 1)
                if name not in grouped:
                    raise _error(f"{folder}: optimiser {index} has state for {name}, which none of its groups holds")
                state.setdefault(name, {})[stat] = tensor
        for name, numbers in optimizer["numbers"].items():
            state.setdefault(name, {}).update(numbers)
        # torch.optim's own layout: parameters by index, in the order the param groups list them.
        optimizer_states.append(index_keyed({"state": state, "param_groups": optimizer["param_groups"]}))
    checkpoint["optimizer_states"] = optimizer_states
    return checkpoint


def only_its_own_files(folder: str | Path) -> bool:
    """A sharded checkpoint folder (not a link) holding nothing but ``meta.ckpt`` and rank shards (plain files):
    what this toolkit may replace, remove, or restore a callback's path to."""
    folder = Path(folder)
    if folder.is_symlink() or not is_sharded_checkpoint(folder):
        return False
    return all(e.is_file() and not e.is_symlink() and (e.name == META or _SHARD.fullmatch(e.name))
               for e in folder.iterdir())


def remove_sharded(folder: str | Path) -> bool:
    """Remove a sharded checkpoint folder that holds nothing but its own files; ``False`` (nothing removed) for
    any other folder: a superseded checkpoint's path may come from a restored callback state."""
    folder = Path(folder)
    if not only_its_own_files(folder):
        return False
    for entry in list(folder.iterdir()):
        os.unlink(entry)
    os.rmdir(folder)
    return True


def replaceable(target: Path) -> bool:
    """Whether a checkpoint may be written at ``target``: nothing there, a file (an earlier checkpoint), or a
    sharded checkpoint folder holding only its own files; never another folder."""
    if not target.exists() or target.is_file() or target.is_symlink():
        return True
    return only_its_own_files(target)


def not_replaceable(target: Path):
    """The :class:`~vggt_ft.errors.OutputError` for a ``target`` that :func:`replaceable` refuses (raised by the
    caller, which in a sharded save must raise it on every rank)."""
    from vggt_ft.errors import OutputError

    return OutputError(f"{target}: a folder that is not a sharded checkpoint of this toolkit is there; the "
                       "checkpoint is not written over it")


def swap_in(staging: Path, target: Path) -> None:
    """Move the finished ``staging`` folder to ``target``, replacing what is there (checked by
    :func:`replaceable`) only once the new one is complete: until the last rename the old checkpoint is intact."""
    old = None
    if target.exists() or target.is_symlink():
        old = target.with_name(f".{target.name}.old-{staging.name.rsplit('.', 1)[-1]}")
        os.replace(target, old)
    os.replace(staging, target)
    if old is not None:
        if old.is_dir() and not old.is_symlink():
            remove_sharded(old)
        else:
            os.unlink(old)
