"""The VGGT aggregator: per-frame patch tokens plus camera / register tokens through alternating attention.

Layer ``l`` of the output is the token state after frame block ``l`` concatenated with the state after
global block ``l``: ``[B, S, P, 2C]`` with ``P = 1 camera + R registers + patches``. Only the layers a
caller asks for are kept (the reference keeps all ``depth`` of them, which dominates activation memory).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from .config import VGGTConfig
from .layers import Block, RopeTables, rope_tables
from .patch_embed import build_patch_embed
from .token_merging import MergeLayout, TokenMerging

# (global block index, tokens [B, S, P, C]) -> additive key bias [B, S, P], or None for no bias.
GlobalBias = Callable[[int, Tensor], "Tensor | None"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class Aggregator(nn.Module):
    """Alternating frame-wise / global self-attention over ``S`` frames.

    Entry points: :meth:`forward` for images, :meth:`embed_images` + :meth:`forward_tokens` for callers
    that replace some frames' patch tokens with their own (e.g. Plücker-ray tokens of target views).
    """

    def __init__(self, config: VGGTConfig) -> None:
        super().__init__()
        c = config
        self.config = c
        self.patch_size = c.patch_size
        self.embed_dim = c.embed_dim
        self.depth = c.depth
        self.aa_order = list(c.aa_order)
        self.aa_block_size = c.aa_block_size
        self.rope_freq = c.rope_freq
        self.head_dim = c.embed_dim // c.num_heads
        self.patch_start_idx = 1 + c.num_register_tokens
        self.grad_checkpointing = False
        self.token_merging: TokenMerging | None = None

        self.patch_embed = build_patch_embed(c.patch_embed, c.img_size, c.patch_size)
        make = lambda: Block(c.embed_dim, c.num_heads, c.mlp_ratio, init_values=c.init_values, qk_norm=c.qk_norm)  # noqa: E731
        self.frame_blocks = nn.ModuleList(make() for _ in range(c.depth))
        self.global_blocks = nn.ModuleList(make() for _ in range(c.depth))
        # Index 0: the learned tokens of frame 0 (the reference frame); index 1: those of all other frames.
        self.camera_token = nn.Parameter(torch.randn(1, 2, 1, c.embed_dim) * 1e-6)
        self.register_token = nn.Parameter(torch.randn(1, 2, c.num_register_tokens, c.embed_dim) * 1e-6)

    # --------------------------------------------------------------------------------------------------
    def set_grad_checkpointing(self, enable: bool = True) -> None:
        """Recompute every block in backward (independent of train/eval mode, unlike the reference)."""
        self.grad_checkpointing = enable
        if hasattr(self.patch_embed, "grad_checkpointing"):
            self.patch_embed.grad_checkpointing = enable

    def set_token_merging(self, merging: TokenMerging | None) -> None:
        """Merge tokens in global attention (:mod:`.token_merging`; inference only), or ``None``: exact (default).
        A ratio of 0 merges nothing and is the exact path itself."""
        if merging is not None and merging.start_block >= self.depth:
            raise ValueError(f"token merging start_block={merging.start_block}, but there are only {self.depth} "
                             f"global blocks (0..{self.depth - 1})")
        self.token_merging = merging if merging is not None and merging.ratio > 0 else None

    def no_weight_decay(self) -> set[str]:
        names = {"camera_token", "register_token"}
        if hasattr(self.patch_embed, "pos_embed"):
            names |= {"patch_embed.pos_embed", "patch_embed.cls_token", "patch_embed.register_tokens",
                      "patch_embed.mask_token"}
        return names

    # --------------------------------------------------------------------------------------------------
    def normalize(self, images: Tensor) -> Tensor:
        """``[..., 3, H, W]`` in [0, 1] -> ImageNet-normalised."""
        mean = torch.tensor(IMAGENET_MEAN, device=images.device, dtype=images.dtype).view(3, 1, 1)
        std = torch.tensor(IMAGENET_STD, device=images.device, dtype=images.dtype).view(3, 1, 1)
        return (images - mean) / std

    def embed_images(self, images: Tensor) -> Tensor:
        """``[B, S, 3, H, W]`` in [0, 1] -> patch tokens ``[B, S, (H/p)(W/p), C]``."""
        B, S, _, H, W = images.shape
        x = self.normalize(images).reshape(B * S, 3, H, W)
        weight_dtype = next(self.patch_embed.parameters()).dtype
        if weight_dtype != x.dtype and not torch.is_autocast_enabled(x.device.type):
            x = x.to(weight_dtype)  # bfloat16 weights for inference (VGGT.from_pretrained(dtype=...))
        tokens = self.patch_embed(x)
        return tokens.reshape(B, S, tokens.shape[1], tokens.shape[2])

    def forward(self, images: Tensor, layers: Iterable[int] | None = None,
                global_bias: GlobalBias | None = None, patch_offset: Tensor | None = None
                ) -> tuple[dict[int, Tensor], int]:
        """``[B, S, 3, H, W]`` in [0, 1] -> (``{layer: [B, S, P, 2C]}``, ``patch_start_idx``).

        ``layers``: which aggregated layers to return (default: all, like the reference).
        ``global_bias``: see :meth:`forward_tokens`.
        ``patch_offset``: ``[B, S, (H/p)(W/p), C]`` (or broadcastable) added to the patch tokens before the first
        block: how a task feeds in what it knows per patch (the priors task's adapters). ``None``: VGGT's own.
        """
        _, _, _, H, W = images.shape
        tokens = self.embed_images(images)
        if patch_offset is not None:
            tokens = tokens + patch_offset.to(tokens.dtype)
        return self.forward_tokens(tokens, (H // self.patch_size, W // self.patch_size), layers, global_bias)

    def forward_tokens(self, patch_tokens: Tensor, grid_hw: tuple[int, int],
                       layers: Iterable[int] | None = None,
                       global_bias: GlobalBias | None = None) -> tuple[dict[int, Tensor], int]:
        """Alternating attention over given patch tokens ``[B, S, grid_h * grid_w, C]`` (row-major grid).

        ``global_bias(block_index, tokens [B, S, P, C]) -> [B, S, P] or None`` is asked before each global block for
        an additive bias on the attention *to* each token (every query, every head): how a task tells global
        attention which tokens to trust (the dynamic task down-weights moving ones). ``None``: VGGT unchanged.
        """
        B, S, N, C = patch_tokens.shape
        gh, gw = grid_hw
        if N != gh * gw:
            raise ValueError(f"patch_tokens has {N} tokens per frame, but grid_hw={grid_hw} needs {gh * gw}")
        if C != self.embed_dim:
            raise ValueError(f"patch_tokens has {C} channels, the aggregator expects embed_dim={self.embed_dim}")
        keep = set(range(self.depth)) if layers is None else set(layers)
        bad = sorted(i for i in keep if not 0 <= i < self.depth)
        if bad:
            raise ValueError(f"aggregated layers {bad} do not exist; valid indices are 0..{self.depth - 1}")

        special = torch.cat([_per_frame(self.camera_token, B, S), _per_frame(self.register_token, B, S)], dim=2)
        tokens = torch.cat([special.to(patch_tokens.dtype), patch_tokens], dim=2)  # [B, S, P, C]
        P = tokens.shape[2]
        rope = self._rope(gh, gw, tokens.device) if self.rope_freq > 0 else None
        layout = None
        if self.token_merging is not None:
            if torch.is_grad_enabled():
                raise RuntimeError("token merging is an inference option (training-free, FastVGGT): run the model "
                                   "under torch.no_grad() or torch.inference_mode(), or set_token_merging(None) to train")
            layout = self.token_merging.layout(S, self.patch_start_idx, grid_hw, tokens.device)

        outputs: dict[int, Tensor] = {}
        frame_idx = global_idx = 0
        for _ in range(self.depth // self.aa_block_size):
            states: dict[str, list[Tensor]] = {}
            for kind in self.aa_order:
                if kind == "frame":
                    x = tokens.reshape(B * S, P, C)
                    blocks, idx, r = self.frame_blocks, frame_idx, rope
                    frame_idx += self.aa_block_size
                else:
                    x = tokens.reshape(B, S * P, C)
                    blocks, idx, r = self.global_blocks, global_idx, rope.repeat_tokens(S) if rope else None
                    global_idx += self.aa_block_size
                states[kind] = []
                for i in range(idx, idx + self.aa_block_size):
                    bias = None
                    if kind == "global" and global_bias is not None:
                        key_bias = global_bias(i, x.reshape(B, S, P, C))
                        bias = None if key_bias is None else key_bias.reshape(B, S * P)
                    merge = (layout if kind == "global" and layout is not None and i >= layout.merging.start_block
                             else None)
                    x = self._run_block(blocks[i], x, r, bias, merge)
                    states[kind].append(x.reshape(B, S, P, C))
                tokens = states[kind][-1]
            first_layer = frame_idx - self.aa_block_size
            for j in range(self.aa_block_size):
                if first_layer + j in keep:
                    outputs[first_layer + j] = torch.cat([states["frame"][j], states["global"][j]], dim=-1)
        return outputs, self.patch_start_idx

    def _run_block(self, block: Block, x: Tensor, rope: RopeTables | None, bias: Tensor | None = None,
                   merge: MergeLayout | None = None) -> Tensor:
        if self.grad_checkpointing and torch.is_grad_enabled():
            return checkpoint(block, x, rope, bias, use_reentrant=False)
        return block(x, rope, bias, merge)

    def _rope(self, gh: int, gw: int, device: torch.device) -> RopeTables:
        # Patch (y, x) positions start at 1; the camera and register tokens all sit at position 0.
        ys, xs = torch.meshgrid(torch.arange(gh, device=device), torch.arange(gw, device=device), indexing="ij")
        patch_pos = torch.stack([ys.reshape(-1), xs.reshape(-1)], dim=-1) + 1
        special_pos = torch.zeros(self.patch_start_idx, 2, dtype=patch_pos.dtype, device=device)
        return rope_tables(torch.cat([special_pos, patch_pos]), self.head_dim, self.rope_freq)


def _per_frame(token: Tensor, B: int, S: int) -> Tensor:
    """``[1, 2, X, C]`` learned tokens -> ``[B, S, X, C]``: index 0 for frame 0, index 1 for frames 1..S-1."""
    first = token[:, :1].expand(B, 1, -1, -1)
    rest = token[:, 1:].expand(B, S - 1, -1, -1)
    return torch.cat([first, rest], dim=1)
