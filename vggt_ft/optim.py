"""Optimiser parameter groups and the warm-up + cosine learning-rate schedule."""

from __future__ import annotations

import math
from collections.abc import Sequence

from torch import nn
from torch.optim import Optimizer
from torch.optim.lr_scheduler import LambdaLR


def _no_decay_names(module: nn.Module) -> set[str]:
    """Names every ``no_weight_decay()`` below ``module`` declares (timm's contract), made absolute."""
    names: set[str] = set()
    for prefix, child in module.named_modules():
        fn = getattr(child, "no_weight_decay", None)
        if callable(fn):
            for n in fn():
                names.add(f"{prefix}.{n}" if prefix else n)
    return names


def param_groups(module: nn.Module, *, backbone_prefix: str = "backbone.",
                 backbone_lr_mult: float = 1.0) -> list[dict]:
    """Trainable parameters of ``module`` in up to four AdamW groups.

    ``backbone`` / ``heads`` by whether the name starts with ``backbone_prefix.model.aggregator`` (LoRA
    adapters anywhere count as backbone), each split into decayed and not decayed: no weight decay on
    biases, norms (every tensor with fewer than 2 dims) and the tokens ``no_weight_decay()`` names.
    Decayed groups take the optimiser's weight decay; the others set it to 0. Each group carries ``name`` and
    ``lr_mult`` (the scheduler multiplies the base lr by it).
    """
    skip = _no_decay_names(module)
    buckets: dict[tuple[str, bool], list] = {}
    for name, p in module.named_parameters():
        if not p.requires_grad:
            continue
        is_backbone = name.startswith(f"{backbone_prefix}model.aggregator.") or ".lora_" in name
        decay = p.ndim >= 2 and name not in skip
        buckets.setdefault(("backbone" if is_backbone else "heads", decay), []).append(p)
    if not buckets:
        raise ValueError("no parameter is trainable: check the backbone's trainable policy and the task heads")
    groups = []
    for (part, decay), params in sorted(buckets.items()):
        group = {"params": params, "name": f"{part}{'' if decay else '_no_decay'}",
                 "lr_mult": backbone_lr_mult if part == "backbone" else 1.0}
        if not decay:
            group["weight_decay"] = 0.0
        groups.append(group)
    return groups


# Per-group learning-rate entries a scheduler derives the lr from: the chainable schedulers step ``lr``, the closed
# forms read ``initial_lr`` / ``base_lrs``, OneCycleLR interpolates between ``initial_lr``, ``max_lr`` and ``min_lr``
# (which its scalar ``max_lr`` argument set alike for every group).
_GROUP_LR_KEYS = ("lr", "initial_lr", "max_lr", "min_lr")


def apply_lr_mults(optimizer: Optimizer, scheduler) -> None:
    """Scale each parameter group's learning rate by its ``lr_mult`` under any torch scheduler, just built.

    :class:`WarmupCosine` applies ``lr_mult`` itself; every other scheduler (OneCycleLR, StepLR, CosineAnnealingLR,
    LambdaLR, ReduceLROnPlateau, ...) gets each group's lr entries and ``base_lrs`` multiplied once here, so a group
    at ``lr_mult`` 0.1 runs the same schedule at a tenth of the rate. torch has no per-group multiplier of its own.
    """
    if isinstance(scheduler, WarmupCosine):
        return
    for i, group in enumerate(optimizer.param_groups):
        mult = float(group.get("lr_mult", 1.0))
        if mult == 1.0:
            continue
        for key in _GROUP_LR_KEYS:
            if key in group:
                group[key] = group[key] * mult
        if hasattr(scheduler, "base_lrs"):
            scheduler.base_lrs[i] = scheduler.base_lrs[i] * mult
    if hasattr(scheduler, "_last_lr"):
        scheduler._last_lr = [group["lr"] for group in optimizer.param_groups]


class WarmupCosine(LambdaLR):
    """Linear warm-up (lr / warmup_steps at step 0, the full lr at step ``warmup_steps``), then cosine decay to
    ``min_lr_ratio`` x lr at ``total_steps``.

    ``restarts``: optimiser steps at which the schedule starts over (warm-up, then cosine to the next restart or
    to ``total_steps``): one schedule per training phase, e.g. ``[feature_warmup_steps]`` of a task whose
    training changes what it trains there. torch's ``CosineAnnealingWarmRestarts`` has no warm-up and only
    periodic cycles; ``SequentialLR`` cannot be written in a recipe (its schedulers take the optimiser). A
    restart at or after ``total_steps`` is never reached: a run shortened by ``max_steps`` sees its first phases.

    Each parameter group's lr is its ``initial_lr`` times ``lr_mult`` (from :func:`param_groups`) times the
    schedule. ``total_steps=None`` is filled in by the task from the trainer's estimated optimiser steps, also on
    resume (so a resumed run with a larger ``max_steps`` stretches the cosine to the new horizon).
    Stepped once per optimiser step.
    """

    def __init__(self, optimizer: Optimizer, warmup_steps: int = 0, total_steps: int | None = None,
                 min_lr_ratio: float = 0.0, restarts: Sequence[int] = ()) -> None:
        if warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {warmup_steps}")
        if not 0.0 <= min_lr_ratio <= 1.0:
            raise ValueError(f"min_lr_ratio must be in [0, 1], got {min_lr_ratio}")
        restarts = [int(r) for r in restarts]
        if any(r <= 0 for r in restarts) or restarts != sorted(set(restarts)):
            raise ValueError(f"restarts must be increasing optimiser steps > 0, got {restarts}")
        self.warmup_steps = int(warmup_steps)
        self.restarts = restarts
        self.total_steps = total_steps
        self.horizon_from_trainer = total_steps is None
        self.min_lr_ratio = float(min_lr_ratio)
        mults = [g.get("lr_mult", 1.0) for g in optimizer.param_groups]
        super().__init__(optimizer, [lambda step, m=m: m * self.factor(step) for m in mults])

    def factor(self, step: int) -> float:
        start = max([0] + [r for r in self.restarts if r <= step])
        later = [r for r in self.restarts if r > step]
        end = later[0] if later else self.total_steps
        local = step - start
        if self.warmup_steps and local < self.warmup_steps:
            return (local + 1) / self.warmup_steps
        if end is None:
            return 1.0
        span = max(end - start - self.warmup_steps, 1)
        progress = min(max(local - self.warmup_steps, 0) / span, 1.0)
        return self.min_lr_ratio + (1 - self.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))

    def set_total_steps(self, total_steps: int) -> None:
        self.total_steps = int(total_steps)
        # Recompute the current lr now that the horizon is known.
        for group, lr_lambda, base in zip(self.optimizer.param_groups, self.lr_lambdas, self.base_lrs):
            group["lr"] = base * lr_lambda(self.last_epoch)

    def state_dict(self) -> dict:
        # The lambdas are closures over this object: the state is the plain numbers beside them.
        return {k: v for k, v in self.__dict__.items() if k not in ("optimizer", "lr_lambdas")}

    def load_state_dict(self, state_dict: dict) -> None:
        state = dict(state_dict)
        if self.horizon_from_trainer and state.get("horizon_from_trainer", True):
            state.pop("total_steps", None)  # keep the horizon estimated for this run
        self.__dict__.update(state)
