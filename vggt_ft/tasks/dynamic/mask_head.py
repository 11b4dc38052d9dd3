"""``DynamicMaskHead``: what moves, predicted inside the aggregator, and used to bias its global attention.

Following PAGE4D's dynamics-aware aggregator: a small head reads the patch tokens entering global block
``mask_block`` and predicts a per-patch dynamic logit; the global blocks ``bias_blocks`` then add
``-strength * sigmoid(logit)`` to the attention paid *to* each patch token (every query, every head), so that
cross-frame attention, which carries the camera and the static structure, can learn to lean on static patches.
``strength`` is a learnt scalar that starts at 0: at initialisation the aggregator computes VGGT's function (up to
float rounding: the biased attention runs with one more channel).
The per-pixel mask is the patch logits upsampled bilinearly to the image (patches are 14 px).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["DynamicMaskHead"]


class DynamicMaskHead(nn.Module):
    """Args:
        dim: the aggregator's token width (``embed_dim``).
        depth: the aggregator's number of global blocks.
        patch_start_idx: index of the first patch token in a frame (camera and register tokens come first).
        mask_block: global block whose input tokens the head reads (``None``: ``floor(depth * 10 / 24)``, block 10
            of VGGT-1B's 24, where PAGE4D's trained middle blocks begin).
        bias_blocks: global blocks whose attention the mask biases (``None``: ``mask_block`` up to
            ``ceil(depth * 20 / 24) - 1``, blocks 10-19 of 24); ``[]`` predicts the mask without biasing anything.
        hidden: width of the head's MLP.
    """

    def __init__(self, dim: int, depth: int, patch_start_idx: int, mask_block: int | None = None,
                 bias_blocks: Sequence[int] | None = None, hidden: int | None = None) -> None:
        super().__init__()
        self.mask_block = int(depth * 10 // 24) if mask_block is None else int(mask_block)
        if not 0 <= self.mask_block < depth:
            raise ValueError(f"mask_block must be in [0, {depth - 1}] for a {depth}-block aggregator, got {mask_block}")
        if bias_blocks is None:
            bias_blocks = range(self.mask_block, math.ceil(depth * 20 / 24))
        self.bias_blocks = sorted({int(b) for b in bias_blocks})
        bad = [b for b in self.bias_blocks if not self.mask_block <= b < depth]
        if bad:
            raise ValueError(f"bias_blocks {bad} must lie in [mask_block={self.mask_block}, {depth - 1}]: the mask "
                             "is predicted at mask_block")
        self.patch_start_idx = int(patch_start_idx)
        hidden = hidden or max(dim // 2, 16)
        self.norm = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, 1))
        # Only built when it is used: DDP refuses parameters that never receive a gradient. Shape [1], not a
        # scalar: FSDP2 shards no 0-d parameter (checkpoints holding a scalar still load).
        self.strength = nn.Parameter(torch.zeros(1)) if self.bias_blocks else None
        self._logits: Tensor | None = None
        self.register_load_state_dict_pre_hook(_scalar_strength_as_vector)

    def global_bias(self, block: int, tokens: Tensor) -> Tensor | None:
        """The aggregator's hook (see :meth:`~vggt_ft.backbone.aggregator.Aggregator.forward_tokens`): predicts the
        patch logits at ``mask_block`` and returns the key bias ``[B, S, P]`` for the biased blocks."""
        if block == self.mask_block:
            patches = tokens[:, :, self.patch_start_idx:]
            self._logits = self.mlp(self.norm(patches.float()))[..., 0]  # [B, S, N]
        if block not in self.bias_blocks or self._logits is None:
            return None
        bias = -self.strength * torch.sigmoid(self._logits)
        special = bias.new_zeros(*bias.shape[:2], self.patch_start_idx)
        return torch.cat([special, bias], dim=-1)

    def take_logits(self, grid_hw: tuple[int, int], image_hw: tuple[int, int]) -> Tensor:
        """The per-pixel dynamic logits ``[B, S, H, W]`` of the last forward (patch logits upsampled bilinearly)."""
        if self._logits is None:
            raise RuntimeError("DynamicMaskHead: no logits; the aggregator did not reach mask_block")
        logits, self._logits = self._logits, None
        B, S, _ = logits.shape
        grid = logits.reshape(B * S, 1, *grid_hw)
        return F.interpolate(grid, size=image_hw, mode="bilinear", align_corners=False).reshape(B, S, *image_hw)


def _scalar_strength_as_vector(module, state_dict, prefix, *_) -> None:
    """Checkpoints written before ``strength`` became ``[1]`` hold it as a 0-d tensor."""
    key = prefix + "strength"
    if key in state_dict and state_dict[key].dim() == 0:
        state_dict[key] = state_dict[key].reshape(1)
