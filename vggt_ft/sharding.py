"""Fully sharded data parallel training (PyTorch's FSDP2, ``fully_shard``) through Lightning's ``ModelParallelStrategy``.

``vggt-ft fit ... --trainer.strategy=fsdp2`` (:class:`FSDP2Strategy`) shards every parameter, gradient and optimiser
moment across the ranks (each holds 1/N of them, gathering one unit's weights at a time), where DDP keeps a whole
copy per rank: the route to full fine-tuning of VGGT-1B (1.26 B parameters: ~20 GB of fp32 weights, gradients and
AdamW moments) on GPUs that cannot hold it whole. It runs on CPUs too (gloo), which is how it is tested.

Checkpoints, two ways:

- gathered (the default): rank 0 gathers the model and optimiser state on the CPU and writes one ordinary
  ``.ckpt``, so ``vggt-ft export``, ``--ckpt_path`` and the checks on a stranger's checkpoint treat it like any
  other; rank 0 then holds the whole state while it writes (~20 GB for VGGT-1B with AdamW).
- sharded (``--trainer.strategy=vggt_ft.sharding.FSDP2Strategy --trainer.strategy.sharded_checkpoints=true``):
  each rank writes the shards it holds as one safetensors file, rank 0 the rest (:mod:`vggt_ft.sharded_checkpoint`),
  into a folder named like the file; nothing is gathered. Every reader of checkpoints puts the folder back
  together (``export``, ``validate`` / ``test`` / ``predict --ckpt_path``, a resume under any strategy).

PyTorch's own sharded format (``torch.distributed.checkpoint``) is not offered: reading its metadata unpickles it.
Resuming (``fit --ckpt_path``) reads the checkpoint as every ``--ckpt_path`` is read (``weights_only``, one named
error per problem) and loads it into the shards (rank 0's tensors broadcast, as Lightning does: only rank 0 puts a
sharded folder together); the frozen backbone tensors a slim checkpoint leaves out stay as the weights file built
them, once that file is shown to be the checkpoint's own (its SHA-256). Optimiser state is saved keyed by index, as
``torch.optim`` keys it (Lightning's FSDP path numbers parameters in ``model.parameters()`` order, which is not the
groups' order once parameters are grouped).

Units (each gathered for its forward and backward, then freed): every transformer block (aggregator frame and
global blocks, the camera trunk, DINOv2's), the patch embedding, each VGGT head, and the task itself, whose
``training_step`` / ``validation_step`` / ``test_step`` / ``predict_step`` count as its forward (what is left: the
aggregator's camera and register tokens, the task's own heads).
"""

from __future__ import annotations

import os
from pathlib import Path

from lightning.pytorch.strategies import ModelParallelStrategy, StrategyRegistry
from torch import nn

from vggt_ft.backbone.heads.camera import CameraHead
from vggt_ft.backbone.heads.dpt import DPTHead
from vggt_ft.backbone.layers import Block
from vggt_ft.backbone.patch_embed import ConvPatchEmbed, DinoV2PatchEmbed
from vggt_ft.sharded_checkpoint import index_keyed, rekey_optimizer_state

STEP_METHODS = ("training_step", "validation_step", "test_step", "predict_step")


def shard_units(root: nn.Module) -> list[nn.Module]:
    """The modules of ``root`` sharded as units of their own, innermost first (``fully_shard`` takes a module's
    parameters that no unit inside it took)."""
    kinds = (Block, DPTHead, CameraHead, ConvPatchEmbed, DinoV2PatchEmbed)
    named = [(name, module) for name, module in root.named_modules() if isinstance(module, kinds)]
    return [module for _, module in sorted(named, key=lambda item: -item[0].count("."))]


def shard_task(task: nn.Module, mesh) -> None:
    """Shard ``task`` (a :class:`~vggt_ft.tasks.base.TaskModule`) over ``mesh`` (a 1-D data-parallel DeviceMesh)."""
    try:
        from torch.distributed.fsdp import fully_shard, register_fsdp_forward_method
    except ImportError as error:  # public there from torch 2.6 on
        import torch

        raise RuntimeError(f"--trainer.strategy=fsdp2 needs torch >= 2.6 (FSDP2's fully_shard); this is torch "
                           f"{torch.__version__}") from error

    for unit in shard_units(task):
        fully_shard(unit, mesh=mesh)
    fully_shard(task, mesh=mesh)
    for name in STEP_METHODS:
        register_fsdp_forward_method(task, name)


class FSDP2Strategy(ModelParallelStrategy):
    """Lightning's ``ModelParallelStrategy`` as plain FSDP2: every process one data-parallel rank (no tensor
    parallelism), checkpoints gathered into one file, or with ``sharded_checkpoints`` one safetensors shard per
    rank (module doc). :meth:`TaskModule.configure_model` shards the task."""

    def __init__(self, sharded_checkpoints: bool = False, save_distributed_checkpoint: bool = False,
                 **kwargs) -> None:
        if save_distributed_checkpoint:
            raise ValueError("FSDP2Strategy(save_distributed_checkpoint=True): torch.distributed.checkpoint's format "
                             "is not supported (reading its metadata unpickles it); sharded_checkpoints=True writes "
                             "one safetensors file per rank instead (vggt_ft.sharded_checkpoint)")
        for name in ("data_parallel_size", "tensor_parallel_size"):
            if name in kwargs:
                raise ValueError(f"FSDP2Strategy({name}=...): every process is one data-parallel rank here; for "
                                 "tensor parallelism use lightning.pytorch.strategies.ModelParallelStrategy")
        super().__init__(data_parallel_size="auto", tensor_parallel_size=1, save_distributed_checkpoint=False,
                         **kwargs)
        self.sharded_checkpoints = sharded_checkpoints
        # Lightning's switch for the state dicts it collects: sharded (DTensors, the optimiser keyed by name) or
        # gathered on rank 0. The writing is ours (save_checkpoint), never torch.distributed.checkpoint's.
        self._save_distributed_checkpoint = sharded_checkpoints

    def save_checkpoint(self, checkpoint: dict, filepath, storage_options=None) -> None:
        """Gathered: rank 0 writes one file (Lightning's path, through the atomic checkpoint IO). Sharded: every
        rank writes its safetensors shard into a staging folder beside ``filepath``, rank 0 the metadata, and the
        folder replaces ``filepath`` once complete (:mod:`vggt_ft.sharded_checkpoint`)."""
        if not self.sharded_checkpoints:
            return super().save_checkpoint(checkpoint, filepath, storage_options)
        import uuid

        from safetensors.torch import save_file

        from vggt_ft.checkpointing import atomic_torch_save
        from vggt_ft.io import temporary_name
        from vggt_ft.sharded_checkpoint import (FORMAT, META, not_replaceable, replaceable, shard_name,
                                                split_checkpoint, swap_in)

        if storage_options is not None:
            raise TypeError("FSDP2Strategy.save_checkpoint takes no storage_options")
        target = Path(self.broadcast(str(filepath)))
        # Named as the toolkit's temporaries are (host, rank 0's pid): a killed save's folder is removed at the next
        # fit's start (vggt_ft.io.remove_stale_temporaries).
        staging = target.with_name(self.broadcast(temporary_name(target.name, uuid.uuid4().hex[:12])))
        # Decided on rank 0 and raised on every rank: a rank that raised alone would leave the others waiting.
        if not self.broadcast(replaceable(target) if self.is_global_zero else None):
            raise not_replaceable(target)
        if self.is_global_zero:
            staging.mkdir(parents=True)
        self.barrier("vggt_ft_sharded_staging")
        meta, tensors = split_checkpoint(checkpoint, self.global_rank, self.world_size)
        shard = staging / shard_name(self.global_rank, self.world_size)
        save_file(tensors, str(shard), metadata={"format": FORMAT, "rank": str(self.global_rank),
                                                 "world_size": str(self.world_size)})
        with open(shard, "rb") as f:
            os.fsync(f.fileno())
        self.barrier("vggt_ft_sharded_written")
        if self.is_global_zero:
            atomic_torch_save(meta, staging / META)
            swap_in(staging, target)
        self.barrier("vggt_ft_sharded_done")

    def load_checkpoint(self, checkpoint_path, weights_only: bool | None = None) -> dict:
        """Restore a whole checkpoint into the sharded task and its optimisers; returns the checkpoint for the
        task's ``on_load_checkpoint`` (Lightning's own loader reads the file with ``torch.load`` and loads its
        state strictly, so a slim checkpoint, which leaves the frozen backbone tensors out, failed to resume)."""
        from lightning.fabric.strategies.model_parallel import _load_raw_module_state
        from torch.distributed.checkpoint.state_dict import StateDictOptions, set_optimizer_state_dict

        from vggt_ft.checkpointing import SLIM_KEY, check_slim_record, check_state_dict_fits, load_checkpoint_file

        path = Path(self.broadcast(str(checkpoint_path)))
        # Rank 0's values are broadcast to the others: a sharded folder is put together there only (the other
        # ranks read its layout).
        checkpoint = load_checkpoint_file(path, mmap=True, values=self.is_global_zero)
        module = self.lightning_module
        strict = module.strict_loading
        state_dict = checkpoint["state_dict"]
        record = checkpoint.get(SLIM_KEY)
        if record is not None:
            check_slim_record(record, module.backbone, str(path))
        if strict:
            own = module.state_dict()  # sharded tensors: their global shapes, nothing gathered
            left_out = {key: own[key] for key in (record or {}).get("dropped", ()) if key in own}
            check_state_dict_fits({**left_out, **state_dict}, module, str(path))
        _load_raw_module_state(state_dict, module, world_size=self.world_size, strict=False)
        options = StateDictOptions(broadcast_from_rank0=True, full_state_dict=True, strict=strict)
        for optimizer, state in zip(self.optimizers, checkpoint.get("optimizer_states", [])):
            set_optimizer_state_dict(module, optimizer, optim_state_dict=self._by_name(optimizer, state, path),
                                     options=options)
        return checkpoint

    def _optimizer_names(self, optimizer) -> list[str]:
        """The parameter names of ``optimizer``'s groups, in its order: what torch.optim's indices count."""
        names = {id(p): n for n, p in self.lightning_module.named_parameters()}
        return [names[id(p)] for group in optimizer.param_groups for p in group["params"]]

    def _by_name(self, optimizer, state: dict, source) -> dict:
        """A saved optimiser state keyed by index (torch.optim's own layout, as every checkpoint here is saved:
        the n-th parameter of the groups, in order) -> keyed by parameter name, which FSDP2's loader takes.
        (Lightning's FSDP path numbers the parameters in ``model.parameters()`` order instead, which is not the
        groups' order once parameters are grouped, e.g. by weight decay; a run moving between strategies would
        get another parameter's moments.)"""
        from vggt_ft.checkpointing import CheckpointError

        if not state.get("state") or isinstance(next(iter(state["state"])), str):
            return state
        names = self._optimizer_names(optimizer)
        saved = sum(len(group["params"]) for group in state["param_groups"])
        if saved != len(names):
            raise CheckpointError(f"{source}: its optimiser state is for {saved} parameters, this run's optimiser has "
                                  f"{len(names)}")
        return rekey_optimizer_state(state, dict(enumerate(names)))

    def optimizer_state(self, optimizer) -> dict:
        """Gathered: the whole optimiser state on rank 0 (empty elsewhere), keyed by index as torch.optim saves
        it (see :meth:`_by_name`). Sharded: Lightning's, keyed by name, each rank its shards."""
        if self.sharded_checkpoints:
            return super().optimizer_state(optimizer)
        from torch.distributed.checkpoint.state_dict import StateDictOptions, get_optimizer_state_dict

        optimizer = getattr(optimizer, "_optimizer", optimizer)
        state = get_optimizer_state_dict(self.model, optimizer,
                                         options=StateDictOptions(full_state_dict=True, cpu_offload=True))
        if not self.is_global_zero:
            return state
        return index_keyed(state)

    def setup_environment(self) -> None:
        # ModelParallelStrategy's "auto" data-parallel size is the number of nodes (processes in a node go to
        # tensor parallelism); here every process is a data-parallel rank.
        if self._data_parallel_size == "auto":
            self._data_parallel_size = self.num_nodes * self.num_processes
        super().setup_environment()


if "fsdp2" not in StrategyRegistry:
    StrategyRegistry.register("fsdp2", FSDP2Strategy, description="FSDP2 (fully_shard) over every process, "
                              "checkpoints gathered into one file (vggt_ft.sharding)")
