"""Transformer building blocks shared by the DINOv2 patch embed, the aggregator and the camera head.

Module and parameter names follow the reference VGGT so that released checkpoints load unchanged
(``norm1``, ``attn.qkv``, ``attn.q_norm``, ``ls1.gamma``, ``mlp.fc1`` ...).
"""

from __future__ import annotations

import math

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .token_merging import MergeLayout


class Mlp(nn.Module):
    """Two-layer GELU MLP: ``[..., in] -> [..., out]``."""

    def __init__(self, in_features: int, hidden_features: int | None = None, out_features: int | None = None,
                 bias: bool = True) -> None:
        super().__init__()
        hidden_features = hidden_features or in_features
        self.fc1 = nn.Linear(in_features, hidden_features, bias=bias)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_features, out_features or in_features, bias=bias)

    def forward(self, x: Tensor) -> Tensor:
        hidden = self.fc1(x)
        if not torch.is_grad_enabled() and isinstance(self.act, nn.GELU):
            # The widest temporary of a block: reuse it (same kernel, same bits) rather than allocate another.
            return self.fc2(torch.ops.aten.gelu_(hidden, approximate=self.act.approximate))
        return self.fc2(self.act(hidden))


class LayerScale(nn.Module):
    """Per-channel residual scale ``x * gamma`` (CaiT / DINOv2)."""

    def __init__(self, dim: int, init_values: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_values)))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


@dataclass
class RopeTables:
    """Cos / sin tables of 2D RoPE for one token layout, ``[1, 1, N, head_dim / 2]`` per axis.

    Built once per forward pass and shared by every block, instead of once per block.
    """

    cos_y: Tensor
    sin_y: Tensor
    cos_x: Tensor
    sin_x: Tensor

    def repeat_tokens(self, times: int) -> "RopeTables":
        """The tables for ``times`` frames laid end to end (global attention over ``S * P`` tokens)."""
        if times == 1:
            return self
        return RopeTables(*(t.repeat(1, 1, times, 1) for t in (self.cos_y, self.sin_y, self.cos_x, self.sin_x)))


def rope_tables(positions_yx: Tensor, head_dim: int, base: float) -> RopeTables:
    """2D RoPE tables for integer token positions ``[N, 2]`` as (y, x).

    The first half of each head's channels rotates with y, the second half with x; within a half the
    frequencies are ``base ** (-2i / (head_dim / 2))``, repeated for the two rotated halves (as in the
    reference's RotaryPositionEmbedding2D). Tables are float32.
    """
    half = head_dim // 2
    exponents = torch.arange(0, half, 2, device=positions_yx.device).float() / half
    inv_freq = 1.0 / (base ** exponents)

    def axis(pos: Tensor) -> tuple[Tensor, Tensor]:
        angles = pos.to(torch.float32)[:, None] * inv_freq[None, :]
        angles = torch.cat((angles, angles), dim=-1)[None, None]
        return angles.cos(), angles.sin()

    cos_y, sin_y = axis(positions_yx[:, 0])
    cos_x, sin_x = axis(positions_yx[:, 1])
    return RopeTables(cos_y, sin_y, cos_x, sin_x)


def _rotate_half(x: Tensor) -> Tensor:
    x1, x2 = x.chunk(2, dim=-1)
    return torch.cat((-x2, x1), dim=-1)


def apply_rope(x: Tensor, rope: RopeTables) -> Tensor:
    """Rotate ``x`` ``[B, heads, N, head_dim]`` by its tokens' 2D positions."""
    y_part, x_part = x.chunk(2, dim=-1)
    cos_y, sin_y, cos_x, sin_x = (t.to(x.dtype) for t in (rope.cos_y, rope.sin_y, rope.cos_x, rope.sin_x))
    if not torch.is_grad_enabled():
        return _apply_rope_no_grad(x, ((y_part, cos_y, sin_y), (x_part, cos_x, sin_x)))
    y_part = y_part * cos_y + _rotate_half(y_part) * sin_y
    x_part = x_part * cos_x + _rotate_half(x_part) * sin_x
    return torch.cat((y_part, x_part), dim=-1)


def _apply_rope_no_grad(x: Tensor, parts: tuple[tuple[Tensor, Tensor, Tensor], ...]) -> Tensor:
    """:func:`apply_rope`'s arithmetic, operation for operation (so the same bits), written into one output
    instead of through ~10 temporaries of ``x``'s size: q and k of every block pass through here."""
    out = torch.empty(x.shape, dtype=x.dtype, device=x.device)
    rotated = torch.empty(x.shape[:-1] + (x.shape[-1] // 2,), dtype=x.dtype, device=x.device)
    half = x.shape[-1] // 2
    for i, (part, cos, sin) in enumerate(parts):
        quarter = part.shape[-1] // 2
        torch.neg(part[..., quarter:], out=rotated[..., :quarter])
        rotated[..., quarter:].copy_(part[..., :quarter])
        rotated.mul_(sin)
        dest = out[..., i * half:(i + 1) * half]
        torch.mul(part, cos, out=dest)
        dest.add_(rotated)
    return out


def _attention_with_key_bias(q: Tensor, k: Tensor, v: Tensor, key_bias: Tensor) -> Tensor:
    """``softmax(q k^T / sqrt(D) + b) v`` for a per-key bias ``b [B, N]``, as one more query/key channel (query 1,
    key ``b sqrt(D)``) so that SDPA keeps its fused kernels: an ``attn_mask`` that requires grad would be expanded to
    ``[B, heads, N, N]`` and its gradient allocated at that size. Padded to 8 channels for the kernels' alignment."""
    B, H, N, D = q.shape
    pad = 8
    bias = (key_bias.to(q.dtype) * math.sqrt(D))[:, None, :, None].expand(B, H, N, 1)
    q = torch.cat([q, torch.ones_like(q[..., :1]), q.new_zeros(B, H, N, pad - 1)], dim=-1)
    k = torch.cat([k, bias, k.new_zeros(B, H, N, pad - 1)], dim=-1)
    v = torch.cat([v, v.new_zeros(B, H, N, pad)], dim=-1)
    return F.scaled_dot_product_attention(q, k, v, scale=1 / math.sqrt(D))[..., :D]


class Attention(nn.Module):
    """Multi-head self-attention with optional QK LayerNorm and 2D RoPE, via ``scaled_dot_product_attention``."""

    def __init__(self, dim: int, num_heads: int, qkv_bias: bool = True, proj_bias: bool = True,
                 qk_norm: bool = False) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=qkv_bias)
        self.q_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim, bias=proj_bias)

    def forward(self, x: Tensor, rope: RopeTables | None = None, key_bias: Tensor | None = None,
                merge: MergeLayout | None = None) -> Tensor:
        """``key_bias``: ``[B, N]`` added to the attention logits of every query towards each key, or ``None``.
        ``merge``: attend over merged tokens (:mod:`.token_merging`, inference only), or ``None`` (exact)."""
        B, N, C = x.shape
        plan = merge.plan(x) if merge is not None else None
        qkv = self.qkv(x).reshape(B, N, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        q, k = self.q_norm(q), self.k_norm(k)
        if rope is not None:
            q, k = apply_rope(q, rope), apply_rope(k, rope)
        if plan is not None:
            q, k, v = plan.merge(q), plan.merge(k), plan.merge(v)
            key_bias = plan.merge_bias(key_bias)
        if key_bias is None:
            x = F.scaled_dot_product_attention(q, k, v)
        else:
            x = _attention_with_key_bias(q, k, v, key_bias)
        x = self.proj(x.transpose(1, 2).reshape(B, q.shape[2], C))
        return x if plan is None else plan.unmerge(x, N)


class Block(nn.Module):
    """Pre-norm transformer block: ``x + ls1(attn(norm1(x)))`` then ``x + ls2(mlp(norm2(x)))``."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0, init_values: float | None = None,
                 qk_norm: bool = False, norm_eps: float = 1e-5) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=norm_eps)
        self.attn = Attention(dim, num_heads, qk_norm=qk_norm)
        self.ls1 = LayerScale(dim, init_values) if init_values else nn.Identity()
        self.norm2 = nn.LayerNorm(dim, eps=norm_eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim, init_values) if init_values else nn.Identity()

    def forward(self, x: Tensor, rope: RopeTables | None = None, key_bias: Tensor | None = None,
                merge: MergeLayout | None = None) -> Tensor:
        if not torch.is_grad_enabled():
            # Without autograd the branch outputs are temporaries: scale and add into them (x + y * g computed as
            # (y * g) + x, the same bits) instead of allocating two more full-size tensors per branch.
            x = _scale_(self.ls1, self.attn(self.norm1(x), rope, key_bias, merge)).add_(x)
            return _scale_(self.ls2, self.mlp(self.norm2(x))).add_(x)
        x = x + self.ls1(self.attn(self.norm1(x), rope, key_bias, merge))
        return x + self.ls2(self.mlp(self.norm2(x)))


def _scale_(scale: nn.Module, y: Tensor) -> Tensor:
    """``scale(y)`` in place for a :class:`LayerScale`, ``y`` itself for an identity."""
    if isinstance(scale, LayerScale):
        return y.mul_(scale.gamma)
    if isinstance(scale, nn.Identity):
        return y
    return scale(y)
