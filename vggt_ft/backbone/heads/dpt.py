"""DPT head (Ranftl et al. 2021, as in Depth Anything V2 and VGGT) over four aggregated layers.

Dense mode predicts ``[B, S, H, W, C]`` values plus a ``[B, S, H, W]`` confidence; feature-only mode
returns the fused feature map ``[B, S, features, H / down_ratio, W / down_ratio]``. Frames are processed
in chunks so that the full-resolution activations stay bounded in the number of frames ``S``; with gradient
checkpointing each chunk is recomputed in backward, so that only one chunk's activations exist at a time.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

# Pixels per DPT chunk without autograd, or with each chunk recomputed in backward: one 336 x 518 frame (VGGT's
# inference size), 20 frames at 112 x 112.
_SMALL_CHUNK_PIXELS = 2 ** 18
# Above this many output elements F.interpolate can overflow int32 indexing on CUDA.
_INTERPOLATE_MAX_ELEMENTS = 1_610_612_736


def interpolate(x: Tensor, size: tuple[int, int]) -> Tensor:
    """Bilinear, align_corners=True resize of ``[N, C, h, w]``, split over N when it would overflow."""
    if size[0] * size[1] * x.shape[0] * x.shape[1] <= _INTERPOLATE_MAX_ELEMENTS:
        return F.interpolate(x, size=size, mode="bilinear", align_corners=True)
    chunks = size[0] * size[1] * x.shape[0] * x.shape[1] // _INTERPOLATE_MAX_ELEMENTS + 1
    return torch.cat([F.interpolate(c, size=size, mode="bilinear", align_corners=True)
                      for c in x.chunk(chunks, dim=0)], dim=0)


def uv_sincos_embed(h: int, w: int, channels: int, aspect_ratio: float, device: torch.device) -> Tensor:
    """Sin-cos embedding ``[channels, h, w]`` of a centred uv grid normalised by the image diagonal.

    The grid spans ``±aspect/diag`` in x and ``±1/diag`` in y at pixel centres; x fills the first half of
    the channels, y the second, each half ``[sin, cos]`` of ``pos * 100 ** (-i / (channels / 4))``.
    """
    diag = (aspect_ratio ** 2 + 1.0) ** 0.5
    span_x, span_y = aspect_ratio / diag, 1.0 / diag
    xs = torch.linspace(-span_x * (w - 1) / w, span_x * (w - 1) / w, w, device=device)
    ys = torch.linspace(-span_y * (h - 1) / h, span_y * (h - 1) / h, h, device=device)
    quarter = channels // 4
    omega = 1.0 / 100.0 ** (torch.arange(quarter, dtype=torch.float64, device=device) / quarter)

    def embed(pos: Tensor) -> Tensor:  # [n] -> [channels / 2, n]
        angles = pos.reshape(-1, 1).double() * omega[None]
        return torch.cat([angles.sin(), angles.cos()], dim=1).float().T

    # Separable: the x half depends on the column only, the y half on the row only (sin / cos of w + h
    # positions rather than of all h * w pixels; the same values).
    half = channels // 2
    return torch.cat([embed(xs)[:, None, :].expand(half, h, w), embed(ys)[:, :, None].expand(half, h, w)], dim=0)


def _channels_last(weight: Tensor, x: Tensor) -> Tensor:
    # The feature maps are channels-last (a view of the [N, P, C] tokens, kept so by every op after it). With
    # NCHW weights oneDNN's CPU convolutions take a slower path: a VGGT-1B head runs ~1.15x faster per 336x518
    # frame when the weights are passed channels-last too. Copied per call (~35 MB per head, differentiable)
    # rather than stored so, because a state dict of channels-last tensors cannot be saved by safetensors.
    return weight.contiguous(memory_format=torch.channels_last) if x.device.type == "cpu" else weight


class Conv2d(nn.Conv2d):
    """``nn.Conv2d`` (same parameters and names) that hands oneDNN channels-last weights on the CPU."""

    def forward(self, x: Tensor) -> Tensor:
        return self._conv_forward(x, _channels_last(self.weight, x), self.bias)


class ConvTranspose2d(nn.ConvTranspose2d):
    """``nn.ConvTranspose2d`` (same parameters and names) that hands oneDNN channels-last weights on the CPU."""

    def forward(self, x: Tensor) -> Tensor:
        return F.conv_transpose2d(x, _channels_last(self.weight, x), self.bias, self.stride, self.padding,
                                  self.output_padding, self.groups, self.dilation)


class ResidualConvUnit(nn.Module):
    """``relu(x) + conv2(relu(conv1(relu(x))))``.

    The reference applies an in-place ReLU to its input before the skip connection, so the skip carries
    ``relu(x)``, not ``x``; released weights are trained with that, and we keep it (out of place).
    """

    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = Conv2d(features, features, 3, padding=1)
        self.conv2 = Conv2d(features, features, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        x = F.relu(x)
        return x + self.conv2(F.relu(self.conv1(x)))


class FeatureFusionBlock(nn.Module):
    """Adds a skip feature (after a residual unit), refines, upsamples and projects (1x1)."""

    def __init__(self, features: int, has_residual: bool = True) -> None:
        super().__init__()
        self.out_conv = Conv2d(features, features, 1)
        self.resConfUnit1 = ResidualConvUnit(features) if has_residual else None
        self.resConfUnit2 = ResidualConvUnit(features)

    def forward(self, x: Tensor, skip: Tensor | None = None, size: tuple[int, int] | None = None) -> Tensor:
        if self.resConfUnit1 is not None and skip is not None:
            x = x + self.resConfUnit1(skip)
        x = self.resConfUnit2(x)
        # The reference upsamples, then applies the 1x1 out_conv. Both are linear per pixel and the bilinear
        # weights of each output pixel sum to 1, so projecting first gives the same values (to rounding) at a
        # quarter of the cost: 5.6 of a VGGT-1B DPT head's 193 GFLOP per 336x518 frame.
        return interpolate(self.out_conv(x), size or (x.shape[-2] * 2, x.shape[-1] * 2))


class DPTHead(nn.Module):
    """DPT over tokens ``[B, S, P, dim_in]`` of four layers; patch tokens start at ``patch_start_idx``.

    Activations: ``exp`` (depth), ``inv_log`` (points: ``sign(y) * (exp|y| - 1)``), ``sigmoid``, ``linear``;
    confidence ``expp1`` (``1 + exp``), ``expp0`` or ``sigmoid``.
    """

    def __init__(self, dim_in: int, patch_size: int = 14, output_dim: int = 4, activation: str = "inv_log",
                 conf_activation: str = "expp1", features: int = 256,
                 out_channels: Sequence[int] = (256, 512, 1024, 1024),
                 intermediate_layer_idx: Sequence[int] = (4, 11, 17, 23), pos_embed: bool = True,
                 feature_only: bool = False, down_ratio: int = 1, frames_chunk_size: int | None = 8) -> None:
        super().__init__()
        if activation not in _ACTIVATIONS or conf_activation not in _CONF_ACTIVATIONS:
            raise ValueError(f"unknown DPT activation {activation!r}/{conf_activation!r}; "
                             f"choose from {sorted(_ACTIVATIONS)} / {sorted(_CONF_ACTIVATIONS)}")
        self.patch_size = patch_size
        self.activation = activation
        self.conf_activation = conf_activation
        self.use_pos_embed = pos_embed
        self.feature_only = feature_only
        self.down_ratio = down_ratio
        self.intermediate_layer_idx = list(intermediate_layer_idx)
        self.frames_chunk_size = frames_chunk_size
        self.grad_checkpointing = False

        self.norm = nn.LayerNorm(dim_in)
        self.projects = nn.ModuleList(Conv2d(dim_in, oc, 1) for oc in out_channels)
        self.resize_layers = nn.ModuleList([
            ConvTranspose2d(out_channels[0], out_channels[0], kernel_size=4, stride=4),
            ConvTranspose2d(out_channels[1], out_channels[1], kernel_size=2, stride=2),
            nn.Identity(),
            Conv2d(out_channels[3], out_channels[3], kernel_size=3, stride=2, padding=1),
        ])
        self.scratch = nn.Module()
        for i, oc in enumerate(out_channels, start=1):
            setattr(self.scratch, f"layer{i}_rn", Conv2d(oc, features, 3, padding=1, bias=False))
        self.scratch.refinenet1 = FeatureFusionBlock(features)
        self.scratch.refinenet2 = FeatureFusionBlock(features)
        self.scratch.refinenet3 = FeatureFusionBlock(features)
        self.scratch.refinenet4 = FeatureFusionBlock(features, has_residual=False)
        if feature_only:
            self.scratch.output_conv1 = Conv2d(features, features, 3, padding=1)
        else:
            self.scratch.output_conv1 = Conv2d(features, features // 2, 3, padding=1)
            self.scratch.output_conv2 = nn.Sequential(
                Conv2d(features // 2, 32, 3, padding=1), nn.ReLU(), Conv2d(32, output_dim, 1)
            )

    def forward(self, layers: Mapping[int, Tensor], image_hw: tuple[int, int], patch_start_idx: int,
                frames_chunk_size: int | None = None) -> Tensor | tuple[Tensor, Tensor]:
        """Run on ``{layer: [B, S, P, dim_in]}``; ``image_hw`` is the input image size in pixels."""
        missing = [i for i in self.intermediate_layer_idx if i not in layers]
        if missing:
            raise KeyError(f"DPT head needs aggregated layers {missing}, which were not kept")
        S = layers[self.intermediate_layer_idx[0]].shape[1]
        chunk = frames_chunk_size or self.frames_chunk_size or S
        recompute = self.grad_checkpointing and torch.is_grad_enabled()
        if not torch.is_grad_enabled() or recompute:
            # Without autograd nothing is kept for a backward pass, and recomputed chunks keep only their outputs:
            # then fewer frames per chunk lower the peak (the full-resolution maps: 0.2 GB per 336x518 frame) at no
            # cost in speed.
            chunk = min(chunk, max(1, _SMALL_CHUNK_PIXELS // (image_hw[0] * image_hw[1])))
        embeds: dict = {}  # position embeddings, computed once for all chunks (constants: a recompute reuses them)

        def run(start: int, end: int):
            if recompute:
                return checkpoint(self._forward_frames, layers, image_hw, patch_start_idx, start, end, embeds,
                                  use_reentrant=False)
            return self._forward_frames(layers, image_hw, patch_start_idx, start, end, embeds)

        if chunk >= S:
            return run(0, S)
        parts = [run(s, min(s + chunk, S)) for s in range(0, S, chunk)]
        if self.feature_only:
            return torch.cat(parts, dim=1)
        return torch.cat([p[0] for p in parts], dim=1), torch.cat([p[1] for p in parts], dim=1)

    def _forward_frames(self, layers: Mapping[int, Tensor], image_hw: tuple[int, int], patch_start_idx: int,
                        start: int, end: int, embeds: dict) -> Tensor | tuple[Tensor, Tensor]:
        H, W = image_hw
        ph, pw = H // self.patch_size, W // self.patch_size
        feats = []
        for level, layer_idx in enumerate(self.intermediate_layer_idx):
            x = layers[layer_idx][:, start:end, patch_start_idx:]
            B, S = x.shape[:2]
            x = self.norm(x.reshape(B * S, -1, x.shape[-1]))
            # A view: [N, P, C] tokens are channels-last memory for the [N, C, ph, pw] map (as the weights are).
            x = self.projects[level](x.permute(0, 2, 1).reshape(B * S, x.shape[-1], ph, pw))
            if self.use_pos_embed:
                x = self._add_pos_embed(x, W / H, embeds)
            feats.append(self.resize_layers[level](x))
        out = self._fuse(feats)
        out = interpolate(out, (int(ph * self.patch_size / self.down_ratio), int(pw * self.patch_size / self.down_ratio)))
        if self.use_pos_embed:
            out = self._add_pos_embed(out, W / H, embeds)
        if self.feature_only:
            return out.reshape(B, S, *out.shape[1:])
        out = self.scratch.output_conv2(out).permute(0, 2, 3, 1)  # [B*S, h, w, output_dim]
        values = _ACTIVATIONS[self.activation](out[..., :-1])
        conf = _CONF_ACTIVATIONS[self.conf_activation](out[..., -1])
        return values.reshape(B, S, *values.shape[1:]), conf.reshape(B, S, *conf.shape[1:])

    def _fuse(self, feats: list[Tensor]) -> Tensor:
        s = self.scratch
        l1, l2, l3, l4 = (getattr(s, f"layer{i + 1}_rn")(f) for i, f in enumerate(feats))
        out = s.refinenet4(l4, size=l3.shape[2:])
        out = s.refinenet3(out, l3, size=l2.shape[2:])
        out = s.refinenet2(out, l2, size=l1.shape[2:])
        out = s.refinenet1(out, l1)
        return s.output_conv1(out)

    @staticmethod
    def _add_pos_embed(x: Tensor, aspect_ratio: float, embeds: dict, ratio: float = 0.1) -> Tensor:
        key = (x.shape[1:], aspect_ratio, x.dtype, x.device)
        if key not in embeds:
            emb = uv_sincos_embed(x.shape[-2], x.shape[-1], x.shape[1], aspect_ratio, x.device)
            embeds[key] = (emb * ratio).to(x.dtype)[None]
        if not torch.is_grad_enabled():
            return x.add_(embeds[key])  # x is this head's own temporary; same bits as x + emb
        return x + embeds[key]


def inverse_log(y: Tensor) -> Tensor:
    """``sign(y) * (exp(|y|) - 1)``: the inverse of ``sign(x) log(1 + |x|)``."""
    return torch.sign(y) * torch.expm1(torch.abs(y))


_ACTIVATIONS = {"exp": torch.exp, "inv_log": inverse_log, "sigmoid": torch.sigmoid, "linear": lambda x: x}
_CONF_ACTIVATIONS = {"expp1": lambda c: 1 + c.exp(), "expp0": torch.exp, "sigmoid": torch.sigmoid}
