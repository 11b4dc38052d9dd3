"""Building blocks of the CoTracker2 tracker, numerically identical to the released CoTracker2.

Everything here follows the operation order of github facebookresearch/co-tracker (branch
``cotracker2v1_release``): the tracker refines coordinates four times per window, and a 1e-7 difference in
one step grows to a visible fraction of a pixel, so attention is computed by hand (not with a fused kernel),
samplers normalise coordinates the same way, and buffers/parameters carry the released names.

Coordinates are ``(x, y)`` feature-map pixels (pixel centres at integers) unless stated otherwise.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

# ---------------------------------------------------------------------------------------------- embeddings


def sincos_1d(channels: int, pos: Tensor) -> Tensor:
    """``pos`` (any shape, M values) -> ``[1, M, channels]``: ``[sin | cos]`` of ``pos * 10000^(-2i/channels)``.

    Frequencies in float64 (the released buffers were built so), the result in float32.
    """
    if channels % 2:
        raise ValueError(f"sin-cos embedding: channels must be even, got {channels}")
    omega = 1.0 / 10000 ** (torch.arange(channels // 2, dtype=torch.float64) / (channels / 2.0))
    angles = pos.reshape(-1, 1).double() * omega[None]
    return torch.cat([angles.sin(), angles.cos()], dim=1)[None].float()


def sincos_2d_grid(channels: int, h: int, w: int) -> Tensor:
    """2D sin-cos embedding of an ``h x w`` grid -> ``[1, channels, h, w]``; x in the first half, y in the second."""
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    emb = torch.cat([sincos_1d(channels // 2, xs), sincos_1d(channels // 2, ys)], dim=2)  # [1, h*w, channels]
    return emb.reshape(1, h, w, channels).permute(0, 3, 1, 2)


def flow_embedding(flows: Tensor, channels: int = 64) -> Tensor:
    """Flows ``[..., 2]`` (feature pixels) -> ``[..., 2 + 2 * channels]``: the raw ``(x, y)`` then, per axis,
    interleaved ``sin, cos`` of ``v * k * 1000 / channels`` for ``k = 0, 2, 4, ...``."""
    freqs = torch.arange(0, channels, 2, device=flows.device, dtype=torch.float32) * (1000.0 / channels)
    parts = [flows]
    for v in flows.unbind(-1):
        angles = v[..., None] * freqs
        parts.append(torch.stack([angles.sin(), angles.cos()], dim=-1).flatten(-2))
    return torch.cat(parts, dim=-1)


# ------------------------------------------------------------------------------------------------ sampling


def _normalise(coords: Tensor, sizes: tuple[int, ...]) -> Tensor:
    """Pixel coords (last axis ordered as ``reversed(sizes)``) -> ``grid_sample``'s [-1, 1], align_corners=True."""
    scale = torch.tensor([2 / max(s - 1, 1) for s in reversed(sizes)], device=coords.device, dtype=coords.dtype)
    return coords * scale - 1


def sample_2d(x: Tensor, coords: Tensor, padding_mode: str = "border") -> Tensor:
    """Bilinear sample ``x`` ``[B, C, H, W]`` at ``coords`` ``[B, h, w, 2]`` (x, y) pixels -> ``[B, C, h, w]``."""
    return F.grid_sample(x, _normalise(coords, x.shape[2:]), align_corners=True, padding_mode=padding_mode)


def sample_points_2d(x: Tensor, points: Tensor) -> Tensor:
    """Features of ``x`` ``[B, C, H, W]`` at ``points`` ``[B, N, 2]`` (x, y) -> ``[B, N, C]`` (border padding)."""
    return sample_2d(x, points[:, :, None]).squeeze(-1).transpose(1, 2)


def sample_points_3d(fmaps: Tensor, points: Tensor) -> Tensor:
    """Trilinear sample of ``fmaps`` ``[B, T, C, H, W]`` at ``points`` ``[B, N, 3]`` (t, x, y) -> ``[B, N, C]``.

    ``t`` is normalised by the length ``T`` of ``fmaps`` (the reference samples the padded video's features),
    so an integer ``t`` may pick up ~1e-7 of the neighbouring frame, exactly as the reference does.
    """
    volume = fmaps.permute(0, 2, 1, 3, 4)  # [B, C, T, H, W]
    grid = _normalise(points[..., [1, 2, 0]], volume.shape[2:])[:, :, None, None]  # (x, y, t), [B, N, 1, 1, 3]
    feats = F.grid_sample(volume, grid, align_corners=True, padding_mode="border")  # [B, C, N, 1, 1]
    return feats.flatten(2).transpose(1, 2)


class CorrPyramid:
    """Average-pooled pyramid of one window's feature maps ``[B, S, C, H, W]`` and local correlation look-ups.

    :meth:`sample` returns ``[B * N, S, levels * (2r + 1)^2]``; per level the ``(2r+1)^2`` values are
    row-major over a window whose first axis moves x and second moves y (the released weights' order).
    """

    def __init__(self, fmaps: Tensor, num_levels: int, radius: int) -> None:
        self.radius = radius
        self.levels = [fmaps]
        for _ in range(num_levels - 1):
            B, S, C, H, W = self.levels[-1].shape
            pooled = F.avg_pool2d(self.levels[-1].reshape(B * S, C, H, W), 2, stride=2)
            self.levels.append(pooled.reshape(B, S, C, *pooled.shape[-2:]))
        r = torch.linspace(-radius, radius, 2 * radius + 1)
        dx, dy = torch.meshgrid(r, r, indexing="ij")
        self.delta = torch.stack([dx, dy], dim=-1).to(fmaps.device)  # [2r+1, 2r+1, 2]

    def sample(self, targets: Tensor, coords: Tensor) -> Tensor:
        """Correlate track features ``targets`` ``[B, S, N, C]`` with every level, then sample the volumes
        bilinearly (border padding) around ``coords`` ``[B, S, N, 2]`` (level-0 pixels)."""
        B, S, N, C = targets.shape
        side = 2 * self.radius + 1
        norm = torch.sqrt(torch.tensor(C).float())  # the reference divides by a float32 tensor
        out = []
        for level, fmaps in enumerate(self.levels):
            H, W = fmaps.shape[-2:]
            corr = torch.matmul(targets, fmaps.view(B, S, C, H * W)).view(B, S, N, H, W) / norm
            window = coords.reshape(B * S * N, 1, 1, 2) / 2**level + self.delta.view(1, side, side, 2)
            out.append(sample_2d(corr.reshape(B * S * N, 1, H, W), window).view(B, S, N, -1))
        return torch.cat(out, dim=-1).permute(0, 2, 1, 3).reshape(B * N, S, -1).float()


# ------------------------------------------------------------------------------------------------ attention


class Mlp(nn.Module):
    """``fc1 -> tanh-GELU -> fc2``: ``[..., dim] -> [..., dim]``."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU(approximate="tanh")
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class Attention(nn.Module):
    """Multi-head attention ``[B, Nq, D]`` x context ``[B, Nk, D]`` -> ``[B, Nq, D]``, with an additive bias.

    Written out (q k^T * scale, + bias, softmax, @ v) as the reference does: a fused kernel differs by
    ~1e-7, which the iterative updates amplify.
    """

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.heads = num_heads
        self.scale = (dim // num_heads) ** -0.5
        self.to_q = nn.Linear(dim, dim)
        self.to_kv = nn.Linear(dim, 2 * dim)
        self.to_out = nn.Linear(dim, dim)

    def forward(self, x: Tensor, context: Tensor | None = None, attn_bias: Tensor | None = None) -> Tensor:
        B, Nq, D = x.shape
        h = self.heads
        context = x if context is None else context
        Nk = context.shape[1]
        q = self.to_q(x).reshape(B, Nq, h, D // h).permute(0, 2, 1, 3)
        k, v = self.to_kv(context).chunk(2, dim=-1)
        k = k.reshape(B, Nk, h, D // h).permute(0, 2, 1, 3)
        v = v.reshape(B, Nk, h, D // h).permute(0, 2, 1, 3)
        sim = (q @ k.transpose(-2, -1)) * self.scale
        if attn_bias is not None:
            sim = sim + attn_bias
        return self.to_out((sim.softmax(dim=-1) @ v).transpose(1, 2).reshape(B, Nq, D))


class AttnBlock(nn.Module):
    """Pre-norm self-attention block (LayerNorms without affine, eps 1e-6): ``[B, L, D] -> [B, L, D]``."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.attn = Attention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class CrossAttnBlock(nn.Module):
    """Pre-norm cross-attention block: queries ``x`` ``[B, Lq, D]``, ``context`` ``[B, Lk, D]``, and a boolean
    track ``mask`` ``[B, N_points]`` (True = the track is active)."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.norm_context = nn.LayerNorm(dim)
        self.cross_attn = Attention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: Tensor, context: Tensor, mask: Tensor) -> Tensor:
        h = self.cross_attn.heads
        # The reference decides by length which side the mask belongs to: the query side when it matches
        # x's length, the key side otherwise. With as many tracks as virtual tracks it therefore masks the
        # virtual queries in virtual<-point attention; the released weights were trained with that rule.
        if mask.shape[1] == x.shape[1]:
            mask = mask[:, None, :, None].expand(-1, h, -1, context.shape[1])
        else:
            mask = mask[:, None, None].expand(-1, h, x.shape[1], -1)
        # Added (not filled) as the reference does: -max swamps any score, so rows with every key masked
        # become uniform. Built in x's dtype (the reference's float32 bias is -inf in float64, giving NaNs).
        attn_bias = (~mask).to(x.dtype) * -torch.finfo(x.dtype).max
        x = x + self.cross_attn(self.norm1(x), context=self.norm_context(context), attn_bias=attn_bias)
        return x + self.mlp(self.norm2(x))


class EfficientUpdateFormer(nn.Module):
    """CoTracker2's update transformer: ``[B, N, S, input_dim] -> [B, N, S, output_dim]``.

    Time attention along each track (real and virtual); every ``time_depth // space_depth`` time blocks,
    space attention between tracks through ``num_virtual_tracks`` learned virtual tracks
    (virtual <- points, virtual <-> virtual, points <- virtual). ``mask`` ``[B * S, N]`` marks active tracks.
    """

    def __init__(self, input_dim: int, hidden_size: int, output_dim: int, num_heads: int, time_depth: int,
                 space_depth: int, num_virtual_tracks: int, mlp_ratio: float = 4.0,
                 add_space_attn: bool = True) -> None:
        super().__init__()
        self.add_space_attn = add_space_attn
        self.num_virtual_tracks = num_virtual_tracks
        self.input_transform = nn.Linear(input_dim, hidden_size)
        self.flow_head = nn.Linear(hidden_size, output_dim)
        self.virual_tracks = nn.Parameter(torch.randn(1, num_virtual_tracks, 1, hidden_size))  # sic: released name
        self.time_blocks = nn.ModuleList(AttnBlock(hidden_size, num_heads, mlp_ratio) for _ in range(time_depth))
        if add_space_attn:
            self.space_virtual_blocks = nn.ModuleList(
                AttnBlock(hidden_size, num_heads, mlp_ratio) for _ in range(space_depth))
            self.space_point2virtual_blocks = nn.ModuleList(
                CrossAttnBlock(hidden_size, num_heads, mlp_ratio) for _ in range(space_depth))
            self.space_virtual2point_blocks = nn.ModuleList(
                CrossAttnBlock(hidden_size, num_heads, mlp_ratio) for _ in range(space_depth))
            self.space_every = time_depth // space_depth
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:
        tokens = self.input_transform(x)
        B, N, T, D = tokens.shape
        V = self.num_virtual_tracks
        tokens = torch.cat([tokens, self.virual_tracks.repeat(B, 1, T, 1)], dim=1)
        space_block = 0
        for i, time_block in enumerate(self.time_blocks):
            tokens = time_block(tokens.contiguous().view(B * (N + V), T, D)).view(B, N + V, T, D)
            if self.add_space_attn and i % self.space_every == 0:
                space = tokens.permute(0, 2, 1, 3).contiguous().view(B * T, N + V, D)
                points, virtual = space[:, :N], space[:, N:]
                virtual = self.space_virtual2point_blocks[space_block](virtual, points, mask)
                virtual = self.space_virtual_blocks[space_block](virtual)
                points = self.space_point2virtual_blocks[space_block](points, virtual, mask)
                tokens = torch.cat([points, virtual], dim=1).view(B, T, N + V, D).permute(0, 2, 1, 3)
                space_block += 1
        return self.flow_head(tokens[:, :N])


__all__ = [
    "sincos_1d", "sincos_2d_grid", "flow_embedding", "sample_2d", "sample_points_2d", "sample_points_3d",
    "CorrPyramid", "Mlp", "Attention", "AttnBlock", "CrossAttnBlock", "EfficientUpdateFormer",
]
