"""VGGT's track head: a feature-only DPT at half resolution and an iterative CoTracker / VGGSfM-style tracker.

Tracks start at the query points (pixels of frame 0) in every frame and are refined ``iters`` times
from correlations with a feature pyramid; frame 0 stays pinned to the query.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..config import TrackHeadConfig
from ..layers import Mlp
from .dpt import DPTHead

# Flows are also fed raw, divided by this (pixels of the feature map): the reference's `max_scale`.
_FLOW_SCALE = 518.0


def sample_bilinear(x: Tensor, coords: Tensor, padding_mode: str = "border") -> Tensor:
    """Sample ``x`` ``[N, C, H, W]`` at pixel coords ``[N, h, w, 2]`` (x, y), pixel centres at integers.

    ``grid_sample`` with align_corners=True; returns ``[N, C, h, w]``.
    """
    H, W = x.shape[-2:]
    scale = torch.tensor([2 / max(W - 1, 1), 2 / max(H - 1, 1)], device=x.device, dtype=x.dtype)
    grid = coords.detach().to(x.dtype) * scale - 1
    return F.grid_sample(x, grid, align_corners=True, padding_mode=padding_mode)


def sample_points(fmap: Tensor, points: Tensor) -> Tensor:
    """Features of ``fmap`` ``[B, C, H, W]`` at points ``[B, N, 2]`` (x, y) -> ``[B, N, C]``."""
    return sample_bilinear(fmap, points[:, :, None]).squeeze(-1).transpose(1, 2)


def sincos_1d(channels: int, pos: Tensor) -> Tensor:
    """``[M]`` positions -> ``[M, channels]`` as ``[sin, cos]`` of ``pos * 10000 ** (-i / (channels / 2))``."""
    omega = 1.0 / 10000 ** (torch.arange(channels // 2, dtype=torch.float64) / (channels / 2.0))
    angles = pos.reshape(-1, 1).double() * omega[None]
    return torch.cat([angles.sin(), angles.cos()], dim=1).float()


def sincos_2d_grid(channels: int, h: int, w: int) -> Tensor:
    """MAE-style 2D sin-cos embedding ``[1, channels, h, w]``: x in the first half, y in the second."""
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    emb = torch.cat([sincos_1d(channels // 2, xs), sincos_1d(channels // 2, ys)], dim=1)
    return emb.T.reshape(1, channels, h, w)


def flow_embedding(flows: Tensor, channels: int) -> Tensor:
    """``[..., 2]`` flows -> ``[..., 2 * channels]``: interleaved sin/cos of ``v * i * 1000 / channels``."""
    freqs = torch.arange(0, channels, 2, device=flows.device, dtype=torch.float32) * (1000.0 / channels)
    out = []
    for v in flows.unbind(-1):
        angles = v[..., None] * freqs
        out.append(torch.stack([angles.sin(), angles.cos()], dim=-1).flatten(-2))
    return torch.cat(out, dim=-1)


class CorrPyramid:
    """Average-pooled feature pyramid ``[B, S, C, H / 2^l, W / 2^l]`` and local correlation sampling."""

    def __init__(self, fmaps: Tensor, num_levels: int, radius: int) -> None:
        self.radius = radius
        self.levels = [fmaps]
        for _ in range(num_levels - 1):
            B, S, C, H, W = self.levels[-1].shape
            pooled = F.avg_pool2d(self.levels[-1].reshape(B * S, C, H, W), 2, 2)
            self.levels.append(pooled.reshape(B, S, C, *pooled.shape[-2:]))
        r = torch.linspace(-radius, radius, 2 * radius + 1, device=fmaps.device, dtype=fmaps.dtype)
        # Offsets [2r+1, 2r+1, 2]: the first grid axis moves x, the second y (the released weights' order).
        dx, dy = torch.meshgrid(r, r, indexing="ij")
        self.delta = torch.stack([dx, dy], dim=-1)

    def sample(self, targets: Tensor, coords: Tensor) -> Tensor:
        """Correlations of track features ``[B, S, N, C]`` around coords ``[B, S, N, 2]`` (level-0 pixels).

        Returns ``[B, S, N, levels * (2r + 1)^2]``; each level's volume is built, sampled and dropped.
        """
        B, S, N, C = targets.shape
        side = 2 * self.radius + 1
        out = []
        for level, fmaps in enumerate(self.levels):
            H, W = fmaps.shape[-2:]
            corr = torch.matmul(targets, fmaps.reshape(B, S, C, H * W)) / math.sqrt(C)
            centres = coords.reshape(B * S * N, 1, 1, 2) / 2 ** level
            window = centres + self.delta.to(coords.dtype).view(1, side, side, 2)
            sampled = sample_bilinear(corr.reshape(B * S * N, 1, H, W), window, padding_mode="zeros")
            out.append(sampled.reshape(B, S, N, -1))
        return torch.cat(out, dim=-1)


class AttnBlock(nn.Module):
    """Self-attention block of the update transformer.

    The reference normalises ``x`` in place of the residual stream (``x = norm1(x); x = x + attn(x)``);
    the released weights depend on that, so it is kept. ``nn.MultiheadAttention`` is called as the
    reference calls it (``need_weights`` at its default): that selects the same kernels, and the
    tracker's iterations amplify a 1e-7 difference in one step to a fraction of a pixel four steps later.
    """

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: Tensor) -> Tensor:
        x = self.norm1(x)
        x = x + self.attn(x, x, x)[0]
        return x + self.mlp(self.norm2(x))


class CrossAttnBlock(nn.Module):
    """Cross-attention block (queries ``x``, keys/values ``context``), with the same normalised residual."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.norm_context = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.cross_attn = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: Tensor, context: Tensor) -> Tensor:
        x = self.norm1(x)
        context = self.norm_context(context)
        x = x + self.cross_attn(x, context, context)[0]
        return x + self.mlp(self.norm2(x))


class UpdateFormer(nn.Module):
    """Time attention along each track, and space attention between tracks through virtual tracks.

    ``[B, N, S, input_dim] -> [B, N, S, output_dim]``.
    """

    def __init__(self, input_dim: int, hidden_size: int, output_dim: int, depth: int = 6, num_heads: int = 8,
                 num_virtual_tracks: int = 64, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.input_norm = nn.LayerNorm(input_dim)
        self.input_transform = nn.Linear(input_dim, hidden_size)
        self.output_norm = nn.LayerNorm(hidden_size)
        self.flow_head = nn.Linear(hidden_size, output_dim)
        self.virual_tracks = nn.Parameter(torch.randn(1, num_virtual_tracks, 1, hidden_size))  # sic: reference name
        self.time_blocks = nn.ModuleList(AttnBlock(hidden_size, num_heads, mlp_ratio) for _ in range(depth))
        self.space_virtual_blocks = nn.ModuleList(AttnBlock(hidden_size, num_heads, mlp_ratio) for _ in range(depth))
        self.space_point2virtual_blocks = nn.ModuleList(
            CrossAttnBlock(hidden_size, num_heads, mlp_ratio) for _ in range(depth))
        self.space_virtual2point_blocks = nn.ModuleList(
            CrossAttnBlock(hidden_size, num_heads, mlp_ratio) for _ in range(depth))
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        nn.init.trunc_normal_(self.flow_head.weight, std=0.001)

    def forward(self, x: Tensor) -> Tensor:
        init = self.input_transform(self.input_norm(x))
        B, N, T, D = init.shape
        V = self.virual_tracks.shape[1]
        tokens = torch.cat([init, self.virual_tracks.repeat(B, 1, T, 1)], dim=1)
        for i in range(len(self.time_blocks)):
            tokens = self.time_blocks[i](tokens.reshape(B * (N + V), T, D)).reshape(B, N + V, T, D)
            space = tokens.permute(0, 2, 1, 3).reshape(B * T, N + V, D)
            points, virtual = space[:, :N], space[:, N:]
            virtual = self.space_virtual2point_blocks[i](virtual, points)
            virtual = self.space_virtual_blocks[i](virtual)
            points = self.space_point2virtual_blocks[i](points, virtual)
            tokens = torch.cat([points, virtual], dim=1).reshape(B, T, N + V, D).permute(0, 2, 1, 3)
        return self.flow_head(self.output_norm(tokens[:, :N] + init))


class Tracker(nn.Module):
    """Iterative tracker over feature maps ``[B, S, C, h, w]`` at ``1 / stride`` of the image."""

    def __init__(self, latent_dim: int, hidden_size: int, stride: int, corr_levels: int, corr_radius: int,
                 depth: int = 6, predict_conf: bool = True) -> None:
        super().__init__()
        self.stride = stride
        self.latent_dim = latent_dim
        self.corr_levels = corr_levels
        self.corr_radius = corr_radius
        self.transformer_dim = 3 * latent_dim + 4
        self.corr_mlp = Mlp(corr_levels * (2 * corr_radius + 1) ** 2, hidden_size, latent_dim)
        # Index 0: the query frame's token; index 1: every other frame's.
        self.query_ref_token = nn.Parameter(torch.randn(1, 2, self.transformer_dim))
        self.updateformer = UpdateFormer(self.transformer_dim, hidden_size, latent_dim + 2, depth=depth)
        self.fmap_norm = nn.LayerNorm(latent_dim)
        self.ffeat_norm = nn.GroupNorm(1, latent_dim)
        self.ffeat_updater = nn.Sequential(nn.Linear(latent_dim, latent_dim), nn.GELU())
        self.vis_predictor = nn.Sequential(nn.Linear(latent_dim, 1))
        self.conf_predictor = nn.Sequential(nn.Linear(latent_dim, 1)) if predict_conf else None

    def forward(self, query_points: Tensor, fmaps: Tensor, iters: int = 4
                ) -> tuple[list[Tensor], Tensor, Tensor | None]:
        """Queries ``[B, N, 2]`` pixels (x, y) in frame 0 -> (per-iteration tracks ``[B, S, N, 2]`` pixels,
        visibility ``[B, S, N]`` and confidence ``[B, S, N]`` in (0, 1))."""
        B, N, _ = query_points.shape
        _, S, C, h, w = fmaps.shape
        fmaps = self.fmap_norm(fmaps.permute(0, 1, 3, 4, 2)).permute(0, 1, 4, 2, 3)
        queries = query_points / float(self.stride)
        coords = queries[:, None].repeat(1, S, 1, 1)  # [B, S, N, 2] in feature pixels
        track_feats = sample_points(fmaps[:, 0], queries)[:, None].repeat(1, S, 1, 1)  # [B, S, N, C]
        pyramid = CorrPyramid(fmaps, self.corr_levels, self.corr_radius)

        pos_grid = sincos_2d_grid(self.transformer_dim, h, w).to(fmaps.device).expand(B, -1, -1, -1)
        pos_emb = sample_points(pos_grid, queries).reshape(B * N, 1, -1)
        ref_token = torch.cat([self.query_ref_token[:, :1], self.query_ref_token[:, 1:].expand(-1, S - 1, -1)], dim=1)

        predictions = []
        for _ in range(iters):
            coords = coords.detach()
            corr = self.corr_mlp(pyramid.sample(track_feats, coords).permute(0, 2, 1, 3).reshape(B * N, S, -1))
            flows = (coords - coords[:, :1]).permute(0, 2, 1, 3).reshape(B * N, S, 2)
            flows_in = torch.cat([flow_embedding(flows, self.latent_dim // 2), flows / _FLOW_SCALE,
                                  flows / _FLOW_SCALE], dim=-1)
            feats = track_feats.permute(0, 2, 1, 3).reshape(B * N, S, C)
            x = torch.cat([flows_in, corr, feats], dim=-1) + pos_emb + ref_token.to(flows_in.dtype)
            delta = self.updateformer(x.reshape(B, N, S, -1)).reshape(B * N, S, -1)
            feats = feats.reshape(-1, C) + self.ffeat_updater(self.ffeat_norm(delta[..., 2:].reshape(-1, C)))
            track_feats = feats.reshape(B, N, S, C).permute(0, 2, 1, 3)
            coords = coords + delta[..., :2].reshape(B, N, S, 2).permute(0, 2, 1, 3)
            coords = torch.cat([queries[:, None], coords[:, 1:]], dim=1)  # the query frame stays pinned
            predictions.append(coords * self.stride)

        flat = track_feats.reshape(B * S * N, C)
        vis = torch.sigmoid(self.vis_predictor(flat).reshape(B, S, N))
        conf = torch.sigmoid(self.conf_predictor(flat).reshape(B, S, N)) if self.conf_predictor is not None else None
        return predictions, vis, conf


class TrackHead(nn.Module):
    """Feature-only DPT (``features`` channels at half resolution, no position embedding) + :class:`Tracker`."""

    def __init__(self, dim_in: int, patch_size: int, cfg: TrackHeadConfig, out_channels, intermediate_layer_idx,
                 frames_chunk_size: int | None = 8) -> None:
        super().__init__()
        self.iters = cfg.iters
        self.feature_extractor = DPTHead(dim_in, patch_size, features=cfg.features, out_channels=out_channels,
                                         intermediate_layer_idx=intermediate_layer_idx, pos_embed=False,
                                         feature_only=True, down_ratio=2, frames_chunk_size=frames_chunk_size)
        self.tracker = Tracker(cfg.features, cfg.hidden_size, cfg.stride, cfg.corr_levels, cfg.corr_radius)

    def forward(self, layers, image_hw: tuple[int, int], patch_start_idx: int, query_points: Tensor,
                iters: int | None = None) -> tuple[list[Tensor], Tensor, Tensor | None]:
        fmaps = self.feature_extractor(layers, image_hw, patch_start_idx)
        return self.tracker(query_points, fmaps, iters or self.iters)
