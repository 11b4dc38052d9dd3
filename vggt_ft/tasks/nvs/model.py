"""The NVS network: VGGT's aggregator rendering target views from Plücker-ray tokens (the paper's VGGT-NVS).

Input views enter as images (DINO patch tokens); their cameras are never given. Each target view enters only as its
camera: a Plücker ray image ``[o x d, d]`` (6 channels, :func:`~vggt_ft.tasks.nvs.rays.plucker_rays`) cut into
patch-sized tokens by :class:`RayEmbedding`. Context frames come first (frame 0, the reference, is input view 0, so
the aggregator's frame-0 camera / register tokens go to it), target frames after them; all go through the same
alternating-attention blocks (:meth:`Aggregator.forward_tokens`), and :class:`RGBHead` (a DPT) regresses the
targets' colours from the target frames' tokens only.

How targets share a sequence (``joint_targets``), a choice the paper leaves open:

- ``False`` (default, LVSM's decoder-only model, which repeats the input tokens once per target view): each target
  is rendered in its own sequence ``[context..., target_j]``. A target's image is then a function of the context
  images and its own camera alone: it does not change with the other targets, nor with how many are rendered at
  once, so an orbit video can be rendered in chunks. Cost: ``St`` sequences of ``Sc + 1`` frames.
- ``True``: all targets in one sequence ``[context..., targets...]``; targets attend to each other (global
  attention), so a target's image depends on the other target cameras. Cost: one sequence of ``Sc + St`` frames.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from vggt_ft.backbone.heads.dpt import DPTHead
from vggt_ft.backbone.module import VGGTBackbone

__all__ = ["NVSNetwork", "RGBHead", "RayEmbedding"]

RAY_CHANNELS = 6


class RayEmbedding(nn.Module):
    """Plücker ray images ``[N, 6, H, W]`` -> tokens ``[N, (H/p)(W/p), C]``: one conv, kernel = stride = patch."""

    def __init__(self, embed_dim: int, patch_size: int = 14) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(RAY_CHANNELS, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, rays: Tensor) -> Tensor:
        if rays.ndim != 4 or rays.shape[1] != RAY_CHANNELS:
            raise ValueError(f"rays must have shape [N, 6, H, W] (Plücker o x d, d), got {list(rays.shape)}")
        h, w = rays.shape[-2:]
        if h % self.patch_size or w % self.patch_size:
            raise ValueError(f"ray image size {h}x{w} must be a multiple of the patch size {self.patch_size}")
        return self.proj(rays).flatten(2).transpose(1, 2)


class RGBHead(nn.Module):
    """DPT features of target-frame tokens -> RGB ``[B, St, 3, H, W]`` in (0, 1).

    ``DPTHead(feature_only=True)`` fuses four aggregated layers into full-resolution features; a 3x3 conv, ReLU and
    1x1 conv (DPT's output block, without the confidence channel nothing would train) then a sigmoid give colours.
    """

    def __init__(self, dim_in: int, patch_size: int, features: int, out_channels: list[int],
                 layers: list[int], frames_chunk_size: int | None = 8) -> None:
        super().__init__()
        self.dpt = DPTHead(dim_in, patch_size=patch_size, features=features, out_channels=out_channels,
                           intermediate_layer_idx=layers, feature_only=True, frames_chunk_size=frames_chunk_size)
        hidden = max(features // 2, 16)
        self.to_rgb = nn.Sequential(nn.Conv2d(features, hidden, 3, padding=1), nn.ReLU(),
                                    nn.Conv2d(hidden, 3, 1))

    @property
    def layers(self) -> list[int]:
        return list(self.dpt.intermediate_layer_idx)

    def forward(self, tokens: dict[int, Tensor], image_hw: tuple[int, int], patch_start_idx: int) -> Tensor:
        feats = self.dpt(tokens, image_hw, patch_start_idx)  # [B, St, F, H, W]
        B, S = feats.shape[:2]
        rgb = self.to_rgb(feats.flatten(0, 1))
        return torch.sigmoid(rgb.float()).reshape(B, S, 3, *rgb.shape[-2:])


class NVSNetwork(nn.Module):
    """The task's own modules (ray embedding + RGB head); the backbone is passed to :meth:`forward`, not owned, so
    its tensors keep their single ``backbone.`` name in checkpoints.

    Args:
        backbone: the :class:`VGGTBackbone` whose sizes (``embed_dim``, ``token_dim``, patch size, DPT widths and
            layers of its ``dense_head`` config) the modules are built for.
        joint_targets: render all targets in one sequence instead of one sequence each (module docstring).
        head_features: DPT fusion width (default: the backbone config's ``dense_head.features``).
        frames_chunk_size: target frames per DPT chunk.
    """

    def __init__(self, backbone: VGGTBackbone, joint_targets: bool = False, head_features: int | None = None,
                 frames_chunk_size: int | None = 8) -> None:
        super().__init__()
        config = backbone.config
        dense = config.dense_head
        self.joint_targets = bool(joint_targets)
        self.patch_size = backbone.patch_size
        self.ray_embed = RayEmbedding(config.embed_dim, self.patch_size)
        self.head = RGBHead(backbone.token_dim, self.patch_size, head_features or dense.features,
                            list(dense.out_channels), list(dense.intermediate_layer_idx), frames_chunk_size)

    def forward(self, backbone: VGGTBackbone, context_images: Tensor, target_rays: Tensor) -> Tensor:
        """Render target views.

        Args:
            backbone: the aggregator's owner.
            context_images: ``[B, Sc, 3, H, W]`` in [0, 1]; view 0 is the reference frame of the target cameras.
            target_rays: ``[B, St, 6, H, W]`` Plücker rays of the targets in view 0's normalised frame.

        Returns:
            ``[B, St, 3, H, W]`` float32 RGB in (0, 1).
        """
        if context_images.ndim != 5 or context_images.shape[2] != 3:
            raise ValueError(f"context_images must have shape [B, Sc, 3, H, W], got {list(context_images.shape)}")
        if target_rays.ndim != 5 or target_rays.shape[2] != RAY_CHANNELS:
            raise ValueError(f"target_rays must have shape [B, St, 6, H, W], got {list(target_rays.shape)}")
        B, Sc, _, H, W = context_images.shape
        if target_rays.shape[0] != B or tuple(target_rays.shape[-2:]) != (H, W):
            raise ValueError(f"target_rays {list(target_rays.shape)} must match context_images "
                             f"{list(context_images.shape)} in batch size and image size")
        St = target_rays.shape[1]
        grid = (H // self.patch_size, W // self.patch_size)

        context = backbone.embed_images(context_images)  # [B, Sc, N, C]
        targets = self.ray_embed(target_rays.flatten(0, 1).to(context.dtype))
        targets = targets.reshape(B, St, *targets.shape[1:]).to(context.dtype)  # [B, St, N, C]
        if self.joint_targets:
            sequence = torch.cat([context, targets], dim=1)  # [B, Sc + St, N, C]
        else:
            # One sequence per target: the context tokens are computed once and repeated (as LVSM does).
            repeated = context[:, None].expand(B, St, *context.shape[1:]).flatten(0, 1)  # [B*St, Sc, N, C]
            sequence = torch.cat([repeated, targets.flatten(0, 1)[:, None]], dim=1)  # [B*St, Sc + 1, N, C]
        features = backbone.forward_features(patch_tokens=sequence, grid_hw=grid, layers=self.head.layers)
        tokens, patch_start = features["tokens"], features["patch_start_idx"]
        # Only the target frames reach the head: context frames would cost DPT time and train nothing.
        tokens = {layer: t[:, Sc:].reshape(B, St, *t.shape[2:]) for layer, t in tokens.items()}
        return self.head(tokens, (H, W), patch_start)
