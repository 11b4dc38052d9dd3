"""A CoTracker2 tracker (the released model minus its CNN encoder ``fnet``), numerically identical to
github facebookresearch/co-tracker, branch ``cotracker2v1_release``, so the released checkpoint loads strictly.

Pipeline, per sliding window of ``window_len`` frames moving by ``window_len // 2``:
feature maps at ``1 / stride`` -> track features sampled at the query (t, x, y) -> ``iters`` updates, each
from a 4-level correlation pyramid (radius 3), flow / correlation / track-feature / visibility tokens plus 2D
position and time embeddings, through the :class:`EfficientUpdateFormer`; coordinates and visibility logits
of the overlapping half-window are carried into the next window.

Conventions (``vggt_ft.backbone``): queries ``[B, N, 3]`` = (t, x, y), t a frame index, (x, y) image pixels;
tracks ``[B, T, N, 2]`` pixels; visibility ``[B, T, N]`` probabilities; videos ``[B, T, 3, H, W]`` in [0, 1].
The reference samples its position embedding (a grid of ``model_resolution / stride``) at feature-pixel
coordinates, so feature maps should be those of a video at ``model_resolution``, as CoTracker2 assumes.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping

import torch
from torch import Tensor, nn

from ...backbone.weights import CheckpointMismatchError, load_into, read_state_dict
from .cotracker_blocks import (
    CorrPyramid, EfficientUpdateFormer, flow_embedding, sample_points_2d, sample_points_3d, sincos_1d,
    sincos_2d_grid,
)

# Channels of the flow's sin-cos embedding per axis (fixed in CoTracker2, independent of latent_dim).
FLOW_EMBED_DIM = 64
# Visibility logit the first window starts from (the reference's "visible" prior).
VIS_INIT_LOGIT = 10.0


@dataclass
class CoTrackerConfig:
    """CoTracker2's architecture; defaults are the released model. Field names follow the reference data's
    ``cotracker2-tiny/config.json``; unknown fields are errors."""

    window_len: int = 8
    stride: int = 4
    model_resolution: tuple[int, int] = (384, 512)  # (H, W) pixels the position embedding is built for
    num_virtual_tracks: int = 64
    hidden_size: int = 384
    space_depth: int = 6
    time_depth: int = 6
    num_heads: int = 8
    iters: int = 4
    latent_dim: int = 128  # feature channels of fmaps
    corr_levels: int = 4
    corr_radius: int = 3
    mlp_ratio: float = 4.0
    add_space_attn: bool = True
    weights_seed: int | None = None  # provenance of seeded test weights; unused by the model

    def __post_init__(self) -> None:
        self.model_resolution = tuple(int(v) for v in self.model_resolution)
        self.validate()

    @property
    def input_dim(self) -> int:
        """Transformer token width: flow embedding + correlations + track feature + (track mask, vis)."""
        return (2 + 2 * FLOW_EMBED_DIM) + self.corr_levels * (2 * self.corr_radius + 1) ** 2 + self.latent_dim + 2

    def validate(self) -> None:
        def need(cond: bool, msg: str) -> None:
            if not cond:
                raise ValueError(f"CoTrackerConfig: {msg}")

        need(self.window_len >= 2, f"window_len must be >= 2 (a track needs two frames), got {self.window_len}")
        need(self.stride >= 1, f"stride must be >= 1, got {self.stride}")
        need(len(self.model_resolution) == 2 and min(self.model_resolution) >= self.stride,
             f"model_resolution must be (H, W) of at least stride={self.stride}, got {self.model_resolution}")
        need(self.hidden_size % self.num_heads == 0,
             f"hidden_size ({self.hidden_size}) must be divisible by num_heads ({self.num_heads})")
        need(self.input_dim % 4 == 0, f"input_dim ({self.input_dim}) must be divisible by 4 (2D sin-cos embedding)")
        need(self.time_depth >= 1, f"time_depth must be >= 1, got {self.time_depth}")
        if self.add_space_attn:
            # Space blocks run after every (time_depth // space_depth)-th time block: only a divisor uses each once.
            need(self.space_depth >= 1 and self.time_depth % self.space_depth == 0,
                 f"space_depth ({self.space_depth}) must divide time_depth ({self.time_depth})")
        need(self.iters >= 1, f"iters must be >= 1, got {self.iters}")

    @classmethod
    def from_dict(cls, data: Mapping, *, source: str = "config") -> "CoTrackerConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"{source}: unknown field(s) {unknown} for CoTrackerConfig; known: {sorted(known)}")
        return cls(**dict(data))

    @classmethod
    def from_file(cls, path: str | Path) -> "CoTrackerConfig":
        """Read a ``.json`` or ``.yaml`` file of config fields."""
        path = Path(path)
        text = path.read_text()
        if path.suffix in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text) or {}
        else:
            data = json.loads(text)
        if not isinstance(data, dict):
            raise ValueError(f"{path}: expected a mapping of config fields, got {type(data).__name__}")
        return cls.from_dict(data, source=str(path))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class WindowPredictions:
    """Every window's every-iteration predictions, what CoTracker2's training losses consume.

    ``coords[w][i]``: ``[B, S_w, N, 2]`` pixels of window ``w`` (frames ``starts[w] .. starts[w] + S_w``)
    after update ``i``; ``vis_logits[w]``: ``[B, S_w, N]``; ``valid``: ``[B, T, N]`` bool, True from each
    track's query frame on. The reference hands ``sigmoid(vis_logits)`` (:attr:`vis`) to its balanced BCE,
    which treats them as logits; ``vis_logits`` is there for a proper BCE. ``fmaps``: ``[B, T', C, h, w]`` the
    feature maps of the (padded) clip the windows read, when the caller keeps them (:class:`TrackingTask` does).
    """

    starts: list[int] = field(default_factory=list)
    coords: list[list[Tensor]] = field(default_factory=list)
    vis_logits: list[Tensor] = field(default_factory=list)
    valid: Tensor | None = None
    fmaps: Tensor | None = None

    @property
    def vis(self) -> list[Tensor]:
        return [torch.sigmoid(v) for v in self.vis_logits]


class CoTracker2Tracker(nn.Module):
    """CoTracker2 without ``fnet``; its state dict is the released one minus ``fnet.*``, in order."""

    def __init__(self, config: CoTrackerConfig | None = None) -> None:
        super().__init__()
        cfg = config or CoTrackerConfig()
        self.config = cfg
        self.window_len, self.stride, self.latent_dim = cfg.window_len, cfg.stride, cfg.latent_dim
        D = cfg.input_dim
        self.updateformer = EfficientUpdateFormer(
            input_dim=D, hidden_size=cfg.hidden_size, output_dim=cfg.latent_dim + 2, num_heads=cfg.num_heads,
            time_depth=cfg.time_depth, space_depth=cfg.space_depth, num_virtual_tracks=cfg.num_virtual_tracks,
            mlp_ratio=cfg.mlp_ratio, add_space_attn=cfg.add_space_attn)
        # Buffers of the released checkpoint (it stores them): [1, window_len, D] and [1, D, H/stride, W/stride].
        self.register_buffer("time_emb", sincos_1d(D, torch.linspace(0, cfg.window_len - 1, cfg.window_len)))
        H, W = cfg.model_resolution
        self.register_buffer("pos_emb", sincos_2d_grid(D, H // cfg.stride, W // cfg.stride))
        self.norm = nn.GroupNorm(1, cfg.latent_dim)
        self.track_feat_updater = nn.Sequential(nn.Linear(cfg.latent_dim, cfg.latent_dim), nn.GELU())
        self.vis_predictor = nn.Sequential(nn.Linear(cfg.latent_dim, 1))

    # ------------------------------------------------------------------------------------------ helpers

    def padded_length(self, num_frames: int) -> int:
        """Frames after padding a ``num_frames`` video to whole windows (the reference's rule)."""
        S = self.window_len
        return num_frames + (S - num_frames % S) % S

    def window_starts(self, num_frames: int) -> list[int]:
        """First frame of every sliding window over ``num_frames`` frames."""
        S, step = self.window_len, self.window_len // 2
        num_windows = (num_frames - S + step - 1) // step + 1
        return list(range(0, step * num_windows, step))

    def _check_inputs(self, fmaps: Tensor, queries: Tensor, num_frames: int) -> None:
        if fmaps.ndim != 5 or fmaps.shape[2] != self.latent_dim:
            raise ValueError(f"fmaps: expected [B, T', {self.latent_dim}, H/{self.stride}, W/{self.stride}], "
                             f"got {tuple(fmaps.shape)}")
        if queries.ndim != 3 or queries.shape[-1] != 3 or queries.shape[0] != fmaps.shape[0]:
            raise ValueError(f"queries: expected [B={fmaps.shape[0]}, N, 3] as (t, x, y), got {tuple(queries.shape)}")
        if not self.window_starts(num_frames):
            raise ValueError(f"num_frames: the reference's sliding window needs more than window_len // 2 = "
                             f"{self.window_len // 2} frames, got {num_frames}")
        if fmaps.shape[1] != self.padded_length(num_frames):
            raise ValueError(f"fmaps: expected {self.padded_length(num_frames)} frames (num_frames={num_frames} "
                             f"padded to whole windows of {self.window_len}), got shape {tuple(fmaps.shape)}")
        t = queries[..., 0]
        if not torch.isfinite(queries).all() or (t < 0).any() or (t >= num_frames).any():
            raise ValueError(f"queries: t (queries[..., 0], shape {tuple(t.shape)}) must lie in [0, {num_frames}) "
                             f"and all values be finite; got t in [{t.min().item()}, {t.max().item()}]")

    # ------------------------------------------------------------------------------------------ windows

    def _forward_window(self, fmaps: Tensor, coords: Tensor, track_feat: Tensor, vis: Tensor, track_mask: Tensor,
                        attention_mask: Tensor, iters: int) -> tuple[list[Tensor], Tensor]:
        """One window. ``fmaps`` ``[B, S, C, h, w]``, ``coords`` ``[B, S, N, 2]`` feature pixels, ``track_feat``
        ``[B, S, N, C]``, ``vis`` / ``track_mask`` ``[B, S, N, 1]``, ``attention_mask`` ``[B, S, N]`` bool.
        Returns (per-update coords ``[B, S, N, 2]`` image pixels, visibility logits ``[B, S, N]``)."""
        B, S, N, _ = coords.shape
        C = self.latent_dim
        mask_vis = torch.cat([track_mask.to(vis.dtype), vis], dim=-1).permute(0, 2, 1, 3).reshape(B * N, S, 2)
        pyramid = CorrPyramid(fmaps, self.config.corr_levels, self.config.corr_radius)
        # The position embedding is taken at the window's first-frame coordinates, once per window.
        pos = sample_points_2d(self.pos_emb.repeat(B, 1, 1, 1), coords[:, 0]).reshape(B * N, -1)[:, None]

        preds = []
        for _ in range(iters):
            coords = coords.detach()  # gradients flow through each update, not along the chain of updates
            fcorrs = pyramid.sample(track_feat, coords)  # [B*N, S, levels * (2r+1)^2]
            flows = (coords - coords[:, :1]).permute(0, 2, 1, 3).reshape(B * N, S, 2)
            feats = track_feat.permute(0, 2, 1, 3).reshape(B * N, S, C)
            tokens = torch.cat([flow_embedding(flows, FLOW_EMBED_DIM), fcorrs, feats, mask_vis], dim=2)
            x = (tokens + pos + self.time_emb).view(B, N, S, -1)
            delta = self.updateformer(x, attention_mask.reshape(B * S, N))  # [B, N, S, 2 + C]

            coords = coords + delta[..., :2].permute(0, 2, 1, 3)
            preds.append(coords * self.stride)
            feats = track_feat.permute(0, 2, 1, 3).reshape(B * N * S, C)
            feats = self.track_feat_updater(self.norm(delta[..., 2:].reshape(B * N * S, C))) + feats
            track_feat = feats.reshape(B, N, S, C).permute(0, 2, 1, 3)
        return preds, self.vis_predictor(track_feat).reshape(B, S, N)

    def forward_fmaps(self, fmaps: Tensor, queries: Tensor, num_frames: int, iters: int | None = None,
                      return_all: bool = False):
        """Track ``queries`` ``[B, N, 3]`` (t, x, y) through feature maps ``fmaps`` ``[B, T', C, h, w]``.

        ``fmaps`` are those of the video padded to whole windows (``T' = padded_length(num_frames)``,
        the last frame repeated), at ``1 / stride`` of the image. Returns ``(coords [B, T, N, 2] pixels,
        vis [B, T, N] probabilities)``, plus a :class:`WindowPredictions` when ``return_all``.
        """
        self._check_inputs(fmaps, queries, num_frames)
        iters = self.config.iters if iters is None else iters
        if iters < 1:
            raise ValueError(f"iters: expected at least one update per window, got {iters}")
        B, N, _ = queries.shape
        T, S, step = num_frames, self.window_len, self.window_len // 2
        overlap = S - step
        device, dtype = fmaps.device, fmaps.dtype

        queried_frames = queries[:, :, 0].long()
        queried_coords = queries[..., 1:] / self.stride
        # Sampled from the padded stack: the time axis is normalised by its length T', as in the reference.
        track_feat = sample_points_3d(fmaps, torch.cat([queried_frames[..., None].to(dtype), queried_coords], -1))
        track_feat = track_feat[:, None].repeat(1, S, 1, 1)  # [B, S, N, C]

        coords_out = torch.zeros((B, T, N, 2), device=device, dtype=dtype)
        vis_out = torch.zeros((B, T, N), device=device, dtype=dtype)  # logits until the end
        coords_init = queried_coords.reshape(B, 1, N, 2).expand(B, S, N, 2).to(dtype)
        vis_init = torch.full((B, S, N, 1), VIS_INIT_LOGIT, device=device, dtype=dtype)
        record = WindowPredictions() if return_all else None
        for ind in self.window_starts(T):
            if ind > 0:
                # Tracks queried before the end of the overlap start from the previous window's estimates;
                # the frames past the overlap repeat its last frame.
                copy_over = (queried_frames < ind + overlap)[:, None, :, None]  # [B, 1, N, 1]
                prev = coords_out[:, ind:ind + overlap] / self.stride
                prev = torch.cat([prev, prev[:, -1:].expand(-1, step, -1, -1)], dim=1)
                prev_vis = vis_out[:, ind:ind + overlap, :, None].clone()
                prev_vis = torch.cat([prev_vis, prev_vis[:, -1:].expand(-1, step, -1, -1)], dim=1)
                coords_init = torch.where(copy_over.expand_as(coords_init), prev, coords_init)
                vis_init = torch.where(copy_over.expand_as(vis_init), prev_vis, vis_init)

            # Tracks queried by the window's end take part; their features are zero otherwise.
            attention_mask = (queried_frames < ind + S).reshape(B, 1, N).repeat(1, S, 1)  # [B, S, N]
            # Frames that need an estimate: at or after the query, and not already in the previous window.
            track_mask = (queried_frames[:, None, :, None]
                          <= torch.arange(ind, ind + S, device=device)[None, :, None, None]).contiguous()
            if ind > 0:
                track_mask[:, :overlap] = False

            preds, vis = self._forward_window(fmaps[:, ind:ind + S], coords_init,
                                              attention_mask[..., None] * track_feat, vis_init, track_mask,
                                              attention_mask, iters)
            kept = min(T - ind, S)  # the last window may run into the padding
            coords_out[:, ind:ind + S] = preds[-1][:, :kept]
            vis_out[:, ind:ind + S] = vis[:, :kept]
            if record is not None:
                record.starts.append(ind)
                record.coords.append([p[:, :kept] for p in preds])
                record.vis_logits.append(vis[:, :kept])

        vis_out = torch.sigmoid(vis_out)
        if record is None:
            return coords_out, vis_out
        record.valid = queried_frames[:, None] <= torch.arange(T, device=device)[None, :, None]
        return coords_out, vis_out, record

    def forward(self, video: Tensor, queries: Tensor, fnet: Callable[[Tensor], Tensor], iters: int | None = None,
                return_all: bool = False):
        """Track ``queries`` ``[B, N, 3]`` (t, x, y pixels) through ``video`` ``[B, T, 3, H, W]`` in [0, 1].

        The video is padded to whole windows by repeating its last frame (as the reference does), then
        ``fnet`` maps the padded ``[B, T', 3, H, W]`` video (still in [0, 1]) to ``[B, T', C, H/stride, W/stride]``.
        CoTracker2's own ``BasicEncoder`` works per frame on ``2 * v - 1`` in [-1, 1]: wrap it in
        :class:`PerFrameEncoder` with ``signed=True`` (bit-identical to the reference's ``2 * (v / 255) - 1``
        for ``v = video_255 / 255``). Returns as :meth:`forward_fmaps`.
        """
        if video.ndim != 5 or video.shape[2] != 3:
            raise ValueError(f"video: expected [B, T, 3, H, W] in [0, 1], got {tuple(video.shape)}")
        B, T, _, H, W = video.shape
        pad = self.padded_length(T) - T
        if pad:
            video = torch.cat([video, video[:, -1:].expand(-1, pad, -1, -1, -1)], dim=1)
        fmaps = fnet(video)
        expected = (B, T + pad, self.latent_dim, H // self.stride, W // self.stride)
        if tuple(fmaps.shape) != expected:
            raise ValueError(f"fnet output: expected {list(expected)} for video {tuple(video.shape)}, "
                             f"got {tuple(fmaps.shape)}")
        return self.forward_fmaps(fmaps, queries, T, iters=iters, return_all=return_all)


class PerFrameEncoder(nn.Module):
    """Apply a per-image encoder ``[N, 3, H, W] -> [N, C, h, w]`` to videos ``[B, T, 3, H, W]`` in [0, 1].

    ``signed=True`` feeds ``2 * v - 1`` (CoTracker2's ``BasicEncoder`` expects [-1, 1]).
    """

    def __init__(self, encoder: nn.Module, signed: bool = False) -> None:
        super().__init__()
        self.encoder = encoder
        self.signed = signed

    def forward(self, video: Tensor) -> Tensor:
        B, T = video.shape[:2]
        x = 2 * video - 1 if self.signed else video
        out = self.encoder(x.reshape(B * T, *video.shape[2:]))
        return out.reshape(B, T, *out.shape[1:])


def load_cotracker2_weights(tracker: CoTracker2Tracker,
                            source: str | Path | Mapping[str, Tensor]) -> CoTracker2Tracker:
    """Load the released CoTracker2 checkpoint (``.pth`` with or without a ``"model"`` key, ``.safetensors``,
    or a state dict) into ``tracker``: ``fnet.*`` is dropped, everything else must fit exactly.

    Floating tensors are cast to the tracker's dtype (float16 files load as exact float32 values); a meta-device
    tracker gets the checkpoint's tensors assigned. Raises :class:`CheckpointMismatchError` (a ``ValueError``)
    listing missing, unexpected and mis-shaped keys.
    """
    name = "state dict" if isinstance(source, Mapping) else str(source)
    state = dict(source) if isinstance(source, Mapping) else read_state_dict(source)
    if isinstance(state.get("model"), Mapping):
        state = dict(state["model"])
    state = {k: v for k, v in state.items() if not k.startswith("fnet.")}
    on_meta = any(t.is_meta for t in tracker.state_dict().values())
    load_into(tracker, state, source=f"CoTracker2 checkpoint {name}", assign=on_meta)
    return tracker


__all__ = ["CoTrackerConfig", "CoTracker2Tracker", "WindowPredictions", "PerFrameEncoder",
           "load_cotracker2_weights", "CheckpointMismatchError"]
