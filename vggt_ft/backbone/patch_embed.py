"""Per-frame patch embeddings: DINOv2 ViT with registers, or a plain patch convolution.

Both map normalised images ``[N, 3, H, W]`` to patch tokens ``[N, (H/p) * (W/p), C]`` in row-major
patch order (y then x).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from .config import PatchEmbedConfig
from .layers import Block


class ConvPatchEmbed(nn.Module):
    """Non-overlapping patch convolution (kernel = stride = patch size)."""

    def __init__(self, patch_size: int, embed_dim: int, in_chans: int = 3) -> None:
        super().__init__()
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class DinoV2PatchEmbed(nn.Module):
    """DINOv2 ViT (e.g. ViT-L/14 with 4 registers) returning its final-normed patch tokens.

    Tokens are ``[cls, registers, patches]``; the learned position embedding covers a square
    ``img_size / patch`` grid plus cls and is resized bicubically (optionally antialiased) to other grids.
    """

    def __init__(self, cfg: PatchEmbedConfig, img_size: int, patch_size: int) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.interpolate_antialias = cfg.interpolate_antialias
        self.interpolate_offset = cfg.interpolate_offset
        self.num_register_tokens = cfg.num_register_tokens
        self.grad_checkpointing = False
        dim = cfg.embed_dim
        grid = img_size // patch_size

        self.patch_embed = ConvPatchEmbed(patch_size, dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, grid * grid + 1, dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, cfg.num_register_tokens, dim)) if cfg.num_register_tokens else None
        # Kept only so DINOv2 / VGGT checkpoints load strictly; masked-image modelling is not used here.
        self.mask_token = nn.Parameter(torch.zeros(1, dim), requires_grad=False)
        self.blocks = nn.ModuleList(
            Block(dim, cfg.num_heads, cfg.mlp_ratio, init_values=cfg.init_values, norm_eps=1e-6) for _ in range(cfg.depth)
        )
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        if self.register_tokens is not None:
            nn.init.normal_(self.register_tokens, std=1e-6)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)

    def interpolate_pos_encoding(self, grid_h: int, grid_w: int, dtype: torch.dtype) -> Tensor:
        """Position embedding ``[1, 1 + grid_h * grid_w, C]`` for a ``grid_h x grid_w`` patch grid."""
        n = self.pos_embed.shape[1] - 1
        m = int(math.sqrt(n))
        if grid_h * grid_w == n and grid_h == grid_w:
            return self.pos_embed
        pos = self.pos_embed.float()
        cls_pos, patch_pos = pos[:, :1], pos[:, 1:]
        dim = pos.shape[-1]
        if self.interpolate_offset:
            # DINOv2's historical kludge: a scale factor nudged by the offset instead of an output size.
            kwargs = {"scale_factor": ((grid_h + self.interpolate_offset) / m, (grid_w + self.interpolate_offset) / m)}
        else:
            kwargs = {"size": (grid_h, grid_w)}
        patch_pos = F.interpolate(patch_pos.reshape(1, m, m, dim).permute(0, 3, 1, 2), mode="bicubic",
                                  antialias=self.interpolate_antialias, **kwargs)
        patch_pos = patch_pos.permute(0, 2, 3, 1).reshape(1, -1, dim)
        return torch.cat((cls_pos, patch_pos), dim=1).to(dtype)

    def forward(self, x: Tensor) -> Tensor:
        """``[N, 3, H, W]`` normalised images -> ``[N, (H/p)(W/p), C]`` normed patch tokens."""
        n, _, h, w = x.shape
        tokens = self.patch_embed(x)
        tokens = torch.cat((self.cls_token.expand(n, -1, -1), tokens), dim=1)
        tokens = tokens + self.interpolate_pos_encoding(h // self.patch_size, w // self.patch_size, tokens.dtype)
        if self.register_tokens is not None:
            tokens = torch.cat((tokens[:, :1], self.register_tokens.expand(n, -1, -1), tokens[:, 1:]), dim=1)
        for blk in self.blocks:
            if self.grad_checkpointing and torch.is_grad_enabled():
                tokens = checkpoint(blk, tokens, use_reentrant=False)
            else:
                tokens = blk(tokens)
        return self.norm(tokens)[:, 1 + self.num_register_tokens:]


def build_patch_embed(cfg: PatchEmbedConfig, img_size: int, patch_size: int) -> nn.Module:
    if cfg.kind == "dinov2":
        return DinoV2PatchEmbed(cfg, img_size, patch_size)
    return ConvPatchEmbed(patch_size, cfg.embed_dim)
