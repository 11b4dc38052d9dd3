"""``TaskModule``: the LightningModule every task extends (backbone + heads + loss + metrics + optimiser).

A task implements two methods:

- ``compute_loss(batch, stage) -> (losses, outputs)``: ``losses`` holds the scalar ``loss`` to optimise and
  any terms worth logging; ``outputs`` is whatever ``update_metrics`` / ``log_examples`` need.
- ``update_metrics(batch, outputs, stage)``: feed the stage's torchmetrics (``self.metrics[stage]``).

and may override ``log_examples(batch, outputs, batch_idx)`` to log images during validation, and
``predict_step``. Everything else (parameter groups, schedules, per-group clipping, non-finite steps, slim
checkpoints, frozen modules kept in eval) lives here.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import lightning as L
import torch
from lightning.pytorch.cli import LRSchedulerCallable, OptimizerCallable
# Lightning's only record of "this module is being built by LightningCLI"; save_hyperparameters reads it too.
from lightning.pytorch.core.mixins.hparams_mixin import _given_hyperparameters
from lightning.pytorch.plugins.io import TorchCheckpointIO
from lightning.pytorch.utilities import rank_zero_warn
from torch import Tensor, nn

from vggt_ft.backbone.cache import check_dataset
from vggt_ft.backbone.module import VGGTBackbone
from vggt_ft.checkpoint_trust import confine_callback_paths
from vggt_ft.checkpointing import (SLIM_KEY, TASK_KEY, AtomicCheckpointIO, check_state_dict_fits, check_task_matches,
                                   fill_slim_state_dict, loading_source, slim_state_dict, task_class_path)
from vggt_ft.io import remove_stale_temporaries
from vggt_ft.optim import WarmupCosine, apply_lr_mults, param_groups


def default_optimizer(params: Iterable) -> torch.optim.Optimizer:
    """AdamW as the reference fine-tuning sets it: lr 5e-5, weight decay 0.05, torch's default betas."""
    return torch.optim.AdamW(params, lr=5e-5, weight_decay=0.05)


def default_scheduler(optimizer: torch.optim.Optimizer) -> WarmupCosine:
    return WarmupCosine(optimizer, warmup_steps=0)


class NonFiniteLossError(RuntimeError):
    pass


def _loss_names(stage: str, losses: dict[str, Tensor]) -> dict[str, Tensor]:
    """``{stage}/loss`` for the optimised total, ``{stage}/loss/<term>`` for its terms: apart from the metrics
    (``{stage}/<metric>``), which are per-scene and rank-independent where batch-mean losses are not."""
    return {f"{stage}/loss" if k == "loss" else f"{stage}/loss/{k}": v for k, v in losses.items()}


def _finish_epoch_on_resume(checkpoint: dict) -> None:
    """Work around Lightning (2.6) counting an epoch twice when a run resumes from a checkpoint written at the last
    batch of an epoch (``every_n_train_steps`` landing there, then ``kill -9``): its fit loop marks the epoch
    completed on restore *and* again when the restored, already exhausted epoch ends, so the resumed run logs and
    saves ``epoch`` one too high. Clearing the saved ``is_last_batch`` leaves the second count alone: the restored
    epoch ends on an empty remainder and is counted once."""
    loop = (checkpoint.get("loops") or {}).get("fit_loop") or {}
    batch = loop.get("epoch_loop.batch_progress")
    epochs = loop.get("epoch_progress", {}).get("total", {})
    mid_epoch = epochs.get("started", 0) == epochs.get("ready", 0) and epochs.get("processed", 0) == epochs.get(
        "started", 0) - 1
    # Only where the loader's position was saved (ResumableDataLoader): a loader that cannot resume replays the
    # epoch from its start, and Lightning's own handling is then the right one.
    resumable = bool((loop.get("state_dict") or {}).get("combined_loader"))
    if isinstance(batch, dict) and batch.get("is_last_batch") and mid_epoch and resumable:
        batch["is_last_batch"] = False


class TaskModule(L.LightningModule):
    """Base of every task.

    Args:
        backbone: the :class:`~vggt_ft.backbone.module.VGGTBackbone` (injected from the recipe).
        optimizer: called with the parameter groups (AdamW by default); its weight decay applies to the
            decayed groups only (norms, biases and tokens never decay).
        lr_scheduler: called with the optimiser; stepped per optimiser step. A :class:`WarmupCosine` without
            ``total_steps`` gets the trainer's estimated number of steps.
        backbone_lr_mult: learning-rate multiplier of the backbone (aggregator and LoRA) groups.
        grad_clip: max gradient norm per module, by parameter-name prefix (e.g. ``{"backbone.model.aggregator":
            1.0, "backbone.model.depth_head": 1.0}``; ``"*"`` for all trainable parameters together). A prefix that
            names no parameter is an error (a typo); one whose parameters are all frozen is skipped with a warning.
        max_nonfinite_steps: a non-finite loss or gradient skips its step; this many in a row stop the run.
        log_images_every_n_epochs: validation batches 0 logs example images every this many epochs (0: never).
    """

    #: init args that say how the task is evaluated, not what it trained: `vggt-ft test / validate / predict /
    #: fit --ckpt_path` take them from the command's config, not from the checkpoint's kept hyper-parameters.
    #: Memory knobs belong here too (e.g. tracking's ``max_frames_per_chunk``), though they may move the numbers a
    #: little: a run resumed or evaluated on a smaller device sets its own.
    #: Subclasses extend it: ``evaluation_hparams = TaskModule.evaluation_hparams + ("auc_thresholds",)``.
    evaluation_hparams: tuple[str, ...] = ("log_images_every_n_epochs",)
    #: init args naming files or folders of the machine (a weights file, an output folder): never taken from a
    #: checkpoint's kept config, always from the command's (:mod:`vggt_ft.checkpoint_trust`). Subclasses extend it.
    machine_hparams: tuple[str, ...] = ()

    def __init__(self, backbone: VGGTBackbone, optimizer: OptimizerCallable = default_optimizer,
                 lr_scheduler: LRSchedulerCallable = default_scheduler, backbone_lr_mult: float = 1.0,
                 grad_clip: dict[str, float] | None = None, max_nonfinite_steps: int = 5,
                 log_images_every_n_epochs: int = 1) -> None:
        super().__init__()
        if _given_hyperparameters.get() is not None:
            # Built by LightningCLI from a recipe: keep that config (class paths and arguments) in every
            # checkpoint, so load_from_checkpoint and `vggt-ft export` rebuild the same task.
            self.save_hyperparameters()
        self.backbone = backbone
        self.optimizer_factory = optimizer
        self.scheduler_factory = lr_scheduler
        self.backbone_lr_mult = float(backbone_lr_mult)
        self.grad_clip = dict(grad_clip or {})
        self.max_nonfinite_steps = int(max_nonfinite_steps)
        self.log_images_every_n_epochs = int(log_images_every_n_epochs)
        self.nonfinite_in_row = 0
        self.nonfinite_total = 0
        self.metrics = nn.ModuleDict()
        self.recipe: list[str] = []  # the recipe files it was built from (set by the CLI, kept in checkpoints)

    # -- task contract --------------------------------------------------------------------------------
    def compute_loss(self, batch: dict, stage: str) -> tuple[dict[str, Tensor], dict]:
        raise NotImplementedError

    def update_metrics(self, batch: dict, outputs: dict, stage: str) -> None:
        pass

    def log_examples(self, batch: dict, outputs: dict, batch_idx: int) -> None:
        pass

    def task_state_dict(self) -> dict[str, Tensor]:
        """Tensors of the task's own heads (not VGGT's), for ``vggt-ft export`` to save beside the backbone."""
        return {k: v for k, v in self.state_dict().items() if not k.startswith("backbone.")}

    def export_metadata(self) -> dict[str, str]:
        """Strings ``vggt-ft export`` writes into the task file's metadata beside :meth:`task_state_dict` (what a
        reader needs to rebuild the heads); none by default."""
        return {}

    # -- training loop ----------------------------------------------------------------------------------
    def _batch_size(self, batch: dict) -> int:
        for value in batch.values():
            if isinstance(value, Tensor):
                return value.shape[0]
        return 1

    def training_step(self, batch: dict, batch_idx: int):
        losses, _ = self.compute_loss(batch, "train")
        loss = losses["loss"]
        finite = torch.isfinite(loss.detach()).to(torch.float32)
        if self.trainer.world_size > 1:
            # Every rank must agree to skip, or DDP would wait forever for the skipping rank's gradients.
            finite = self.trainer.strategy.reduce(finite, reduce_op="min")
        bs = self._batch_size(batch)
        if finite.item() < 1:
            bad = [k for k, v in losses.items() if not torch.isfinite(v.detach()).all()]
            # Logged as they are (NaN / inf), so a skipped step never shows an older step's finite values.
            self.log_dict(_loss_names("train", {k: v.detach().float() for k, v in losses.items()}), batch_size=bs)
            self._count_nonfinite(f"a non-finite loss (terms {bad})")
            return None  # Lightning skips backward and the optimiser step
        self.log_dict(_loss_names("train", {k: v.detach() for k, v in losses.items()}), prog_bar=False,
                      batch_size=bs)
        self.log("train_loss", loss.detach(), prog_bar=True, logger=False, batch_size=bs)
        return loss

    def _count_nonfinite(self, what: str) -> None:
        self.nonfinite_in_row += 1
        self.nonfinite_total += 1
        self.log("train/nonfinite_steps", float(self.nonfinite_total), rank_zero_only=True)
        if self.nonfinite_in_row >= self.max_nonfinite_steps:
            raise NonFiniteLossError(
                f"{self.nonfinite_in_row} steps in a row were skipped, the last for {what} at step "
                f"{self.global_step}; stopping. Lower the learning rate, check the data, or try precision 32 to "
                "find the source")

    def on_before_optimizer_step(self, optimizer) -> None:
        """A finite loss can still give non-finite gradients (bf16 / fp16 overflow): drop them, skip the step.

        Gradients are already all-reduced here, so every DDP rank takes the same decision.
        """
        grads = [p.grad for group in optimizer.param_groups for p in group["params"] if p.grad is not None]
        if not grads:
            return
        if torch.isfinite(torch.stack([g.detach().float().norm() for g in grads])).all():
            self.nonfinite_in_row = 0
            return
        for group in optimizer.param_groups:
            for p in group["params"]:
                p.grad = None  # AdamW leaves parameters without a gradient untouched
        self._count_nonfinite("non-finite gradients")

    def _eval_step(self, batch: dict, batch_idx: int, stage: str) -> dict:
        losses, outputs = self.compute_loss(batch, stage)
        bs = self._batch_size(batch)
        self.log_dict(_loss_names(stage, {k: v.detach() for k, v in losses.items()}), batch_size=bs, sync_dist=True)
        self.update_metrics(batch, outputs, stage)
        return outputs

    def validation_step(self, batch: dict, batch_idx: int):
        outputs = self._eval_step(batch, batch_idx, "val")
        every = self.log_images_every_n_epochs
        if batch_idx == 0 and every and self.current_epoch % every == 0 and not self.trainer.sanity_checking:
            self.log_examples(batch, outputs, batch_idx)

    def test_step(self, batch: dict, batch_idx: int):
        self._eval_step(batch, batch_idx, "test")

    def _log_metrics(self, stage: str) -> None:
        """Compute, log and reset ``self.metrics[stage]``: a Metric, or a ModuleDict / MetricCollection of them
        (dict results are flattened as ``stage/key``)."""
        if stage not in self.metrics:
            return
        group = self.metrics[stage]
        flat = {}
        for name, metric in (group.items() if isinstance(group, nn.ModuleDict) else [(stage, group)]):
            if metric.update_count == 0:
                continue
            value = metric.compute()
            for key, v in (value.items() if isinstance(value, dict) else [(name, value)]):
                if isinstance(v, Tensor) and v.numel() == 1:
                    flat[f"{stage}/{key}"] = v.float()
            metric.reset()
        self.log_dict(flat)

    def on_validation_epoch_end(self) -> None:
        self._log_metrics("val")

    def on_test_epoch_end(self) -> None:
        self._log_metrics("test")

    # -- optimisation -----------------------------------------------------------------------------------
    def configure_optimizers(self):
        optimizer = self.optimizer_factory(param_groups(self, backbone_lr_mult=self.backbone_lr_mult))
        scheduler = self.scheduler_factory(optimizer)
        apply_lr_mults(optimizer, scheduler)
        if isinstance(scheduler, WarmupCosine) and scheduler.total_steps is None:
            scheduler.set_total_steps(self._total_steps())
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}

    def _total_steps(self) -> int:
        steps = self.trainer.estimated_stepping_batches if self._trainer is not None else math.inf
        if not math.isfinite(steps):
            raise ValueError("the cosine schedule needs a horizon: set trainer.max_steps or trainer.max_epochs, "
                             "or lr_scheduler.init_args.total_steps")
        return int(steps)

    def _clip_groups(self) -> dict[str, list[nn.Parameter]]:
        named = list(self.named_parameters())
        groups = {}
        for prefix in self.grad_clip:
            selected = [(n, p) for n, p in named if prefix == "*" or n == prefix or n.startswith(prefix + ".")]
            if not selected:
                modules = sorted({".".join(n.split(".")[:3]) for n, p in named if p.requires_grad})
                raise ValueError(f"grad_clip prefix {prefix!r} names no parameter; modules with trainable "
                                 f"parameters: {modules}")
            params = [p for _, p in selected if p.requires_grad]
            if params:
                groups[prefix] = params
            else:
                rank_zero_warn(f"grad_clip prefix {prefix!r}: all its parameters are frozen, nothing to clip")
        return groups

    def setup(self, stage: str) -> None:
        trainer = self.trainer
        strategy = trainer.strategy
        if type(strategy.checkpoint_io) is TorchCheckpointIO:  # the default: make its writes atomic
            strategy.checkpoint_io = AtomicCheckpointIO()
        if trainer.is_global_zero and stage == "fit":
            folders = {trainer.default_root_dir, *(cb.dirpath for cb in trainer.checkpoint_callbacks
                                                   if getattr(cb, "dirpath", None))}
            for folder in folders:
                for path in remove_stale_temporaries(folder):
                    rank_zero_warn(f"removed {path}, left by a writer that was killed mid-write")

    def task_class(self) -> type:
        """This task's class, also once FSDP2 has sharded it (``fully_shard`` swaps in ``FSDP<Task>(FSDPModule,
        Task)``, a class of torch's making): what checkpoints record and compare."""
        cls = type(self)
        while cls.__module__.startswith("torch.distributed."):
            cls = cls.__bases__[-1]
        return cls

    def configure_model(self) -> None:
        """Under Lightning's ``ModelParallelStrategy``: FSDP2 sharding of this task (see :mod:`vggt_ft.sharding`)."""
        trainer = self._trainer
        if trainer is None or type(self) is not self.task_class():  # no trainer, or sharded already
            return
        from lightning.pytorch.strategies import ModelParallelStrategy

        if isinstance(trainer.strategy, ModelParallelStrategy):
            from vggt_ft.sharding import shard_task

            shard_task(self, trainer.strategy.device_mesh["data_parallel"])

    def on_fit_start(self) -> None:
        self._clip_params = self._clip_groups()  # checked now so a typo fails before the first step

    # -- feature cache (backbone.cache) ------------------------------------------------------------------
    def on_train_start(self) -> None:
        if self.backbone.feature_cache is None:
            return
        datamodule = getattr(self.trainer, "datamodule", None)
        dataset = getattr(datamodule, "train_set", None)
        if dataset is None:
            dataset = getattr(self.trainer.train_dataloader, "dataset", None)
        check_dataset(dataset)  # items that change every epoch would never be read back

    def on_train_batch_end(self, outputs, batch, batch_idx: int) -> None:
        cache = self.backbone.feature_cache
        if cache is not None and cache.epoch_hits + cache.epoch_misses:
            # On the progress bar: the first epoch computes every entry (0), later ones read them back (1).
            self.log("cached", cache.epoch_hits / (cache.epoch_hits + cache.epoch_misses), prog_bar=True,
                     logger=False)

    def on_train_epoch_end(self) -> None:
        cache = self.backbone.feature_cache
        if cache is None:
            return
        none_read = self.current_epoch > 0 and cache.epoch_hits == 0 and cache.epoch_misses > 0
        if self.trainer.is_global_zero:
            print(cache.summary())
        if none_read:
            rank_zero_warn(f"feature cache: epoch {self.current_epoch} read no sample back from {cache.directory}: "
                           "the training items differ between epochs (randomness outside set_epoch?) or the cache is "
                           "full (max_bytes); it only adds work here")
        cache.new_epoch()

    def configure_gradient_clipping(self, optimizer, gradient_clip_val=None, gradient_clip_algorithm=None) -> None:
        for prefix, params in getattr(self, "_clip_params", {}).items():
            if all(p.grad is None for p in params):
                continue  # a skipped (non-finite) step: nothing to clip or log
            norm = torch.nn.utils.clip_grad_norm_(params, self.grad_clip[prefix])
            self.log(f"grad_norm/{prefix}", norm, rank_zero_only=True)
        if gradient_clip_val:
            self.clip_gradients(optimizer, gradient_clip_val, gradient_clip_algorithm)

    # -- checkpoints ------------------------------------------------------------------------------------
    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["state_dict"], record = slim_state_dict(checkpoint["state_dict"], self.backbone)
        if record is not None:
            checkpoint[SLIM_KEY] = record
        checkpoint["vggt_ft_counters"] = {"nonfinite_total": self.nonfinite_total,
                                          "nonfinite_in_row": self.nonfinite_in_row}
        checkpoint[TASK_KEY] = {"class": task_class_path(self.task_class()), "recipe": list(self.recipe)}

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        trainer = self._trainer
        source = str((getattr(trainer, "ckpt_path", None) if trainer is not None else None) or loading_source.get()
                     or "checkpoint")
        check_task_matches(checkpoint, self.task_class(), source)
        if trainer is not None and trainer.state.fn == "fit":  # only fit restores (and later removes) those paths
            confine_callback_paths(checkpoint, trainer.callbacks, source)
        fill_slim_state_dict(checkpoint, self.backbone, source=source)
        # A Trainer restore loads strictly (unless the module opts out); load_from_checkpoint's own `strict` is not
        # visible to this hook, so that path is left to Lightning (vggt-ft export words its error).
        if trainer is not None and self.strict_loading:
            check_state_dict_fits(checkpoint["state_dict"], self, source)
        _finish_epoch_on_resume(checkpoint)
        counters = checkpoint.get("vggt_ft_counters", {})
        self.nonfinite_total = counters.get("nonfinite_total", 0)
        self.nonfinite_in_row = counters.get("nonfinite_in_row", 0)

