"""Token merging for global attention (FastVGGT, arXiv 2509.02560): an opt-in, training-free inference speed-up.

Global attention costs ``O((S P)^2)``; from a few thousand tokens on it is most of VGGT's time. Before each global
block's attention, the *mergeable* tokens (patch tokens of frames 1..S-1, minus one kept token per
``stride x stride`` cell of each frame's patch grid) are matched to their most similar *kept* token (cosine
similarity of the block's normalised input); the ``ratio`` share of them with the highest similarity is merged:
their queries, keys and values (after RoPE) are averaged into their kept token's, attention runs on the shorter
sequence, and every merged token takes its kept token's output. Kept, as in FastVGGT: all of frame 0 (the reference
frame the cameras are expressed in) and every camera and register token. Frame attention, the MLPs and the heads
see every token.

Where ours differs from FastVGGT's code (``merging/merge.py``), by choice:

- ``ratio`` is the share of the mergeable tokens merged (FastVGGT's ``0.9`` of *all* tokens is clipped there to
  the mergeable count, so it merges all of them: our ``ratio=1.0``).
- ``proportional`` attention (ToMe, Bolya et al. 2023): a kept token standing for ``n`` tokens gets ``log n`` on
  its attention logits, so the softmax weighs it as the ``n`` keys it replaced; FastVGGT weighs it as one.
  ``benchmarks/token_merging.py`` measures both against exact attention.
- No "protected" tokens (FastVGGT's code keeps every tenth token of the sequence unmerged and also appends it a
  second time to the sequence): a token kept is a kept token here, once.
- The kept token of each cell is drawn from a generator seeded by ``seed`` (the same cells at every call and on
  every device), not from the accelerator's generator.

The exact path (no merging) is the default and is untouched by this module.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

# Rows of the [mergeable, kept] similarity matrix computed at once (bounds its memory at long sequences).
_SIMILARITY_CHUNK_ELEMENTS = 1 << 24


@dataclass(frozen=True)
class TokenMerging:
    """What to merge. ``ratio`` in ``[0, 1]``: the share of mergeable tokens merged; ``stride``: the kept-token cell
    of each non-reference frame (``2``: one kept token per 2 x 2 patches, FastVGGT's); ``start_block``: the first
    global block that merges (earlier ones are exact); ``proportional``: ``log n`` attention bias on a kept token
    standing for ``n``; ``seed``: which token of each cell is kept."""

    ratio: float
    stride: int = 2
    start_block: int = 0
    proportional: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 <= self.ratio <= 1.0 or math.isnan(self.ratio):
            raise ValueError(f"token merging ratio must be in [0, 1] (the share of mergeable tokens merged), "
                             f"got {self.ratio}")
        if self.stride < 1:
            raise ValueError(f"token merging stride must be >= 1 (patches per kept-token cell side), got {self.stride}")
        if self.start_block < 0:
            raise ValueError(f"token merging start_block must be >= 0, got {self.start_block}")

    def layout(self, num_frames: int, special_tokens: int, grid_hw: tuple[int, int], device: torch.device
               ) -> "MergeLayout":
        """The kept / mergeable split of a global sequence of ``num_frames`` frames, each ``special_tokens`` camera
        and register tokens followed by a row-major ``grid_hw`` patch grid."""
        gh, gw = grid_hw
        per_frame = special_tokens + gh * gw
        kept = torch.zeros(num_frames, per_frame, dtype=torch.bool)
        kept[0] = True
        kept[:, :special_tokens] = True
        if num_frames > 1:
            s = self.stride
            cells_y, cells_x = -(-gh // s), -(-gw // s)
            generator = torch.Generator().manual_seed(self.seed)
            pick = torch.randint(s * s, (num_frames - 1, cells_y, cells_x), generator=generator)
            ys = torch.arange(cells_y)[:, None] * s + pick // s
            xs = torch.arange(cells_x)[None, :] * s + pick % s
            # A pick that falls outside a grid cut short at the bottom / right edge keeps the cell's corner instead.
            ys = torch.minimum(ys, torch.tensor(gh - 1))
            xs = torch.minimum(xs, torch.tensor(gw - 1))
            patch = (ys * gw + xs).reshape(num_frames - 1, -1)
            kept[1:].scatter_(1, special_tokens + patch, True)
        flat = kept.reshape(-1)
        return MergeLayout(self, flat.nonzero().squeeze(1).to(device), (~flat).nonzero().squeeze(1).to(device))


@dataclass(frozen=True)
class MergeLayout:
    """Indices into the global sequence ``[S * P]``: ``kept`` and ``mergeable`` tokens (together, each token once)."""

    merging: TokenMerging
    kept: Tensor
    mergeable: Tensor

    def plan(self, metric: Tensor) -> "MergePlan":
        """Match each mergeable token of ``metric`` ``[B, N, C]`` to its most similar kept token and choose the
        ``ratio`` share with the highest similarity to merge."""
        with torch.no_grad():
            unit = torch.nn.functional.normalize(metric.float(), dim=-1)
            kept, mergeable = unit[:, self.kept], unit[:, self.mergeable]
            B, M = mergeable.shape[:2]
            best = torch.empty(B, M, device=metric.device)
            target = torch.empty(B, M, dtype=torch.long, device=metric.device)
            rows = max(1, _SIMILARITY_CHUNK_ELEMENTS // max(1, kept.shape[1]))
            for start in range(0, M, rows):
                scores = mergeable[:, start:start + rows] @ kept.transpose(1, 2)
                best[:, start:start + rows], target[:, start:start + rows] = scores.max(dim=-1)
            merged_count = int(round(self.merging.ratio * M))
            order = best.argsort(dim=-1, descending=True)
            merged, unmerged = order[:, :merged_count], order[:, merged_count:]
            target = target.gather(1, merged)
            counts = torch.ones(B, self.kept.numel(), device=metric.device)
            counts.scatter_add_(1, target, torch.ones_like(target, dtype=counts.dtype))
        return MergePlan(self, merged, unmerged, target, counts)


@dataclass(frozen=True)
class MergePlan:
    """One block's merge for a batch: positions (into ``layout.mergeable``) of the ``merged`` and ``unmerged``
    tokens ``[B, m]`` / ``[B, M - m]``, each merged token's ``target`` kept token ``[B, m]`` (into
    ``layout.kept``), and how many tokens each kept token stands for, ``counts`` ``[B, K]`` (1 + merged)."""

    layout: MergeLayout
    merged: Tensor
    unmerged: Tensor
    target: Tensor
    counts: Tensor

    @property
    def length(self) -> int:
        """Tokens in the merged sequence: kept, then the unmerged mergeable ones."""
        return self.layout.kept.numel() + self.unmerged.shape[1]

    def merge(self, x: Tensor) -> Tensor:
        """``[B, heads, N, D]`` -> ``[B, heads, length, D]``: kept tokens averaged with the tokens merged into them,
        then the unmerged ones."""
        B, H, _, D = x.shape
        kept = x[:, :, self.layout.kept]  # advanced indexing copies: safe to add into
        mergeable = x[:, :, self.layout.mergeable]
        sources = mergeable.gather(2, self.merged[:, None, :, None].expand(B, H, -1, D))
        kept.scatter_add_(2, self.target[:, None, :, None].expand(B, H, -1, D), sources)
        kept = kept / self.counts[:, None, :, None].to(x.dtype)
        rest = mergeable.gather(2, self.unmerged[:, None, :, None].expand(B, H, -1, D))
        return torch.cat([kept, rest], dim=2)

    def merge_bias(self, bias: Tensor | None) -> Tensor | None:
        """A per-key logit bias ``[B, N]`` (or ``None``) -> ``[B, length]``: merged like the keys, plus ``log n`` on a
        kept token standing for ``n`` when the merging is ``proportional``."""
        merged = None if bias is None else self.merge(bias[:, None, :, None])[:, 0, :, 0]
        if not self.layout.merging.proportional:
            return merged
        log_counts = torch.cat([self.counts.log(), self.counts.new_zeros(self.counts.shape[0], self.unmerged.shape[1])],
                               dim=1)
        log_counts = log_counts if merged is None else log_counts.to(merged.dtype)
        return log_counts if merged is None else merged + log_counts

    def unmerge(self, y: Tensor, num_tokens: int) -> Tensor:
        """``[B, length, C]`` -> ``[B, num_tokens, C]``: each merged token takes its kept token's row."""
        B, _, C = y.shape
        K = self.layout.kept.numel()
        kept, rest = y[:, :K], y[:, K:]
        out = y.new_empty(B, num_tokens, C)
        out[:, self.layout.kept] = kept
        mergeable = y.new_empty(B, self.layout.mergeable.numel(), C)
        mergeable.scatter_(1, self.unmerged[:, :, None].expand(B, -1, C), rest)
        mergeable.scatter_(1, self.merged[:, :, None].expand(B, -1, C), kept.gather(1, self.target[:, :, None].expand(B, -1, C)))
        out[:, self.layout.mergeable] = mergeable
        return out
