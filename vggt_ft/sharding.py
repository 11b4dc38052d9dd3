"""Fully sharded data parallel training (PyTorch's FSDP2, ``fully_shard``) through Lightning's ``ModelParallelStrategy``.

``vggt-ft fit ... --trainer.strategy=fsdp2`` (:class:`FSDP2Strategy`) shards every parameter, gradient and optimiser
moment across the ranks (each holds 1/N of them, gathering one unit's weights at a time), where DDP keeps a whole
copy per rank: the route to full fine-tuning of VGGT-1B (1.26 B parameters: ~20 GB of fp32 weights, gradients and
AdamW moments) on GPUs that cannot hold it whole. It runs on CPUs too (gloo), which is how it is tested.

Checkpoints are written whole: rank 0 gathers the model and optimiser state on the CPU and writes one ordinary
``.ckpt``, so ``vggt-ft export``, ``--ckpt_path`` and the checks on a stranger's checkpoint treat it like any other.
PyTorch's sharded format (``torch.distributed.checkpoint``) is not offered: reading its metadata unpickles it.
Resuming (``fit --ckpt_path``) reads the file as every ``--ckpt_path`` is read (``weights_only``, one named error
per problem) and loads it into the shards (rank 0's tensors broadcast, as Lightning does); the frozen backbone
tensors a slim checkpoint leaves out stay as the weights file built them, once that file is shown to be the
checkpoint's own (its SHA-256).

Units (each gathered for its forward and backward, then freed): every transformer block (aggregator frame and
global blocks, the camera trunk, DINOv2's), the patch embedding, each VGGT head, and the task itself, whose
``training_step`` / ``validation_step`` / ``test_step`` / ``predict_step`` count as its forward (what is left: the
aggregator's camera and register tokens, the task's own heads).
"""

from __future__ import annotations

from pathlib import Path

from lightning.pytorch.strategies import ModelParallelStrategy, StrategyRegistry
from torch import nn

from vggt_ft.backbone.heads.camera import CameraHead
from vggt_ft.backbone.heads.dpt import DPTHead
from vggt_ft.backbone.layers import Block
from vggt_ft.backbone.patch_embed import ConvPatchEmbed, DinoV2PatchEmbed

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
    parallelism), checkpoints gathered into one file. :meth:`TaskModule.configure_model` shards the task."""

    def __init__(self, save_distributed_checkpoint: bool = False, **kwargs) -> None:
        if save_distributed_checkpoint:
            raise ValueError("FSDP2Strategy(save_distributed_checkpoint=True): sharded checkpoints are not supported "
                             "(reading torch.distributed.checkpoint's metadata unpickles it); checkpoints are "
                             "gathered into one file")
        for name in ("data_parallel_size", "tensor_parallel_size"):
            if name in kwargs:
                raise ValueError(f"FSDP2Strategy({name}=...): every process is one data-parallel rank here; for "
                                 "tensor parallelism use lightning.pytorch.strategies.ModelParallelStrategy")
        super().__init__(data_parallel_size="auto", tensor_parallel_size=1, save_distributed_checkpoint=False,
                         **kwargs)

    def load_checkpoint(self, checkpoint_path, weights_only: bool | None = None) -> dict:
        """Restore a whole checkpoint into the sharded task and its optimisers; returns the checkpoint for the
        task's ``on_load_checkpoint`` (Lightning's own loader reads the file with ``torch.load`` and loads its
        state strictly, so a slim checkpoint, which leaves the frozen backbone tensors out, failed to resume)."""
        from lightning.fabric.strategies.model_parallel import _load_raw_module_state, _rekey_optimizer_state_if_needed
        from torch.distributed.checkpoint.state_dict import StateDictOptions, set_optimizer_state_dict

        from vggt_ft.checkpointing import SLIM_KEY, check_slim_record, check_state_dict_fits, load_checkpoint_file

        path = Path(self.broadcast(str(checkpoint_path)))
        checkpoint = load_checkpoint_file(path, mmap=True)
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
            set_optimizer_state_dict(module, optimizer, optim_state_dict=_rekey_optimizer_state_if_needed(state, module),
                                     options=options)
        return checkpoint

    def setup_environment(self) -> None:
        # ModelParallelStrategy's "auto" data-parallel size is the number of nodes (processes in a node go to
        # tensor parallelism); here every process is a data-parallel rank.
        if self._data_parallel_size == "auto":
            self._data_parallel_size = self.num_nodes * self.num_processes
        super().setup_environment()


if "fsdp2" not in StrategyRegistry:
    StrategyRegistry.register("fsdp2", FSDP2Strategy, description="FSDP2 (fully_shard) over every process, "
                              "checkpoints gathered into one file (vggt_ft.sharding)")
