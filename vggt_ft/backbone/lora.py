"""Low-rank adapters (LoRA, Hu et al. 2021) for the aggregator's and camera trunk's linear layers.

Written here rather than taken from ``peft`` so that an adapted layer keeps its reference parameter names
(``attn.qkv.weight`` stays ``attn.qkv.weight``, with ``lora_A`` / ``lora_B`` beside it): released
checkpoints load into an adapted model, and :func:`merge_lora` gives back a plain VGGT state dict.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

# Target names -> the linear layers they select inside a transformer Block.
LORA_TARGETS = {"qkv": ("attn.qkv",), "proj": ("attn.proj",), "mlp": ("mlp.fc1", "mlp.fc2")}


class LoRALinear(nn.Linear):
    """``y = x W^T + b + (alpha / rank) * dropout(x) A^T B^T`` with ``B`` initialised to zero."""

    def __init__(self, in_features: int, out_features: int, bias: bool, rank: int, alpha: float,
                 dropout: float = 0.0, device=None, dtype=None) -> None:
        super().__init__(in_features, out_features, bias=bias, device=device, dtype=dtype)
        if rank <= 0:
            raise ValueError(f"LoRA rank must be positive, got {rank}")
        self.rank, self.scaling = rank, alpha / rank
        self.lora_A = nn.Parameter(torch.empty(rank, in_features, device=device, dtype=dtype))
        self.lora_B = nn.Parameter(torch.zeros(out_features, rank, device=device, dtype=dtype))
        self.lora_dropout = nn.Dropout(dropout) if dropout > 0 else nn.Identity()
        nn.init.kaiming_uniform_(self.lora_A, a=math.sqrt(5))

    @classmethod
    def wrap(cls, linear: nn.Linear, rank: int, alpha: float, dropout: float) -> "LoRALinear":
        """An adapted copy of ``linear`` that shares its weight and bias tensors."""
        new = cls(linear.in_features, linear.out_features, linear.bias is not None, rank, alpha, dropout,
                  device=linear.weight.device, dtype=linear.weight.dtype)
        new.weight = linear.weight
        new.bias = linear.bias
        return new

    def forward(self, x: Tensor) -> Tensor:
        out = F.linear(x, self.weight, self.bias)
        return out + F.linear(F.linear(self.lora_dropout(x), self.lora_A), self.lora_B) * self.scaling

    def merged(self) -> nn.Linear:
        """A plain ``nn.Linear`` with the adapter folded into the weight."""
        lin = nn.Linear(self.in_features, self.out_features, bias=self.bias is not None,
                        device=self.weight.device, dtype=self.weight.dtype)
        with torch.no_grad():
            lin.weight.copy_(self.weight + (self.lora_B @ self.lora_A) * self.scaling)
            if self.bias is not None:
                lin.bias.copy_(self.bias)
        return lin


def apply_lora(root: nn.Module, block_prefixes: Iterable[str], targets: Iterable[str], rank: int,
               alpha: float, dropout: float = 0.0) -> list[str]:
    """Replace the ``targets`` linears of every Block under ``block_prefixes`` with :class:`LoRALinear`.

    Returns the names of the adapted layers; a prefix or target that selects nothing is an error.
    """
    targets = list(targets)
    unknown = sorted(set(targets) - set(LORA_TARGETS))
    if unknown:
        raise ValueError(f"unknown LoRA targets {unknown}; choose from {sorted(LORA_TARGETS)}")
    suffixes = tuple(s for t in targets for s in LORA_TARGETS[t])
    adapted = []
    for prefix in block_prefixes:
        hits = [(name, m) for name, m in root.named_modules()
                if name.startswith(prefix + ".") and isinstance(m, nn.Linear) and not isinstance(m, LoRALinear)
                and name.endswith(suffixes)]
        if not hits:
            raise ValueError(f"LoRA targets {targets} match no linear layer under '{prefix}'")
        for name, linear in hits:
            parent_name, _, child = name.rpartition(".")
            setattr(root.get_submodule(parent_name), child, LoRALinear.wrap(linear, rank, alpha, dropout))
            adapted.append(name)
    return adapted


def merge_lora(root: nn.Module) -> int:
    """Fold every adapter under ``root`` into its base weight, in place; returns how many were merged."""
    names = [name for name, m in root.named_modules() if isinstance(m, LoRALinear)]
    for name in names:
        parent_name, _, child = name.rpartition(".")
        parent = root.get_submodule(parent_name) if parent_name else root
        setattr(parent, child, getattr(parent, child).merged())
    return len(names)
