"""Which backbone parameters train: ``frozen``, ``full``, ``last_k``, glob ``patterns`` or ``lora``.

A policy governs the aggregator (and, for LoRA, the camera trunk); task heads are left as they are.
Everything that selects parameters fails loudly when it selects nothing.
"""

from __future__ import annotations

import fnmatch
from dataclasses import dataclass, field
from typing import Literal

from torch import nn

from .lora import apply_lora

Policy = Literal["frozen", "full", "last_k", "patterns", "lora"]
# Kept frozen whatever the policy: DINOv2's mask token is unused here (the reference freezes it too).
ALWAYS_FROZEN = ("aggregator.patch_embed.mask_token",)


@dataclass
class LoRAConfig:
    """Adapters on the ``targets`` linears (among qkv / proj / mlp) of the aggregator blocks and camera trunk."""

    rank: int = 8
    alpha: float = 16.0
    dropout: float = 0.0
    targets: list[str] = field(default_factory=lambda: ["qkv", "proj", "mlp"])
    camera_trunk: bool = True


@dataclass
class TrainableSummary:
    trainable: int
    total: int
    frozen_modules: list[str]  # modules with no trainable parameter left, to keep in eval mode

    def __str__(self) -> str:
        return f"trainable parameters: {self.trainable:,} of {self.total:,} ({100 * self.trainable / max(self.total, 1):.2f}%)"


def set_trainable(model: nn.Module, policy: Policy = "frozen", *, last_k: int = 0,
                  patterns: list[str] | None = None, lora: LoRAConfig | None = None) -> TrainableSummary:
    """Apply ``policy`` to ``model`` (anything with an ``aggregator`` attribute, e.g. :class:`VGGT`)."""
    agg = model.aggregator
    if policy == "lora":
        cfg = lora or LoRAConfig()
        prefixes = ["aggregator.frame_blocks", "aggregator.global_blocks"]
        if cfg.camera_trunk and getattr(model, "camera_head", None) is not None:
            prefixes.append("camera_head.trunk")
        apply_lora(model, prefixes, cfg.targets, cfg.rank, cfg.alpha, cfg.dropout)
        for name, p in model.named_parameters():
            if name.startswith(("aggregator.", "camera_head.trunk.")):
                p.requires_grad_("lora_" in name.rsplit(".", 1)[-1])
    elif policy == "frozen":
        agg.requires_grad_(False)
    elif policy == "full":
        agg.requires_grad_(True)
    elif policy == "last_k":
        if not 0 < last_k <= len(agg.frame_blocks):
            raise ValueError(f"last_k must be in 1..{len(agg.frame_blocks)} (the aggregator depth), got {last_k}")
        agg.requires_grad_(False)
        for blocks in (agg.frame_blocks, agg.global_blocks):
            for block in blocks[-last_k:]:
                block.requires_grad_(True)
    elif policy == "patterns":
        if not patterns:
            raise ValueError("policy 'patterns' needs at least one glob pattern over parameter names")
        agg.requires_grad_(False)
        params = dict(model.named_parameters())
        for pattern in patterns:
            hits = fnmatch.filter(params, pattern)
            if not hits:
                raise ValueError(f"trainable pattern {pattern!r} matches no parameter "
                                 f"(names look like {next(iter(params))!r})")
            for name in hits:
                params[name].requires_grad_(True)
    else:
        raise ValueError(f"unknown trainable policy {policy!r}; choose from frozen, full, last_k, patterns, lora")

    for name, p in model.named_parameters():
        if name in ALWAYS_FROZEN:
            p.requires_grad_(False)
    total = sum(p.numel() for p in model.parameters())
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    return TrainableSummary(trainable, total, frozen_children(model))


def frozen_children(model: nn.Module) -> list[str]:
    """Names of ``model``'s direct children that have parameters but none trainable (to keep in eval mode)."""
    return [name for name, m in model.named_children()
            if any(True for _ in m.parameters()) and not any(p.requires_grad for p in m.parameters())]
