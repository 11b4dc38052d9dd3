"""Camera head: iterative refinement of the 9-d ``absT_quaR_FoV`` pose encoding from camera tokens."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..config import CameraHeadConfig
from ..layers import Block, Mlp

POSE_ENCODING_DIM = 9  # translation (3), quaternion xyzw (4), FoV h / w (2)


class CameraHead(nn.Module):
    """A transformer trunk over the last layer's camera tokens, modulated (adaLN) by the previous estimate.

    Each iteration predicts a delta of the raw encoding; the returned encodings are activated
    (translation and quaternion linear, FoV through ReLU so it stays non-negative).
    """

    def __init__(self, dim_in: int, cfg: CameraHeadConfig) -> None:
        super().__init__()
        self.trunk = nn.Sequential(
            *(Block(dim_in, cfg.num_heads, cfg.mlp_ratio, init_values=cfg.init_values) for _ in range(cfg.trunk_depth))
        )
        self.token_norm = nn.LayerNorm(dim_in)
        self.trunk_norm = nn.LayerNorm(dim_in)
        self.empty_pose_tokens = nn.Parameter(torch.zeros(1, 1, POSE_ENCODING_DIM))
        self.embed_pose = nn.Linear(POSE_ENCODING_DIM, dim_in)
        self.poseLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim_in, 3 * dim_in))
        self.adaln_norm = nn.LayerNorm(dim_in, elementwise_affine=False, eps=1e-6)
        self.pose_branch = Mlp(dim_in, dim_in // 2, POSE_ENCODING_DIM)

    def no_weight_decay(self) -> set[str]:
        return {"empty_pose_tokens"}

    def forward(self, last_layer_tokens: Tensor, num_iterations: int = 4) -> list[Tensor]:
        """``[B, S, P, 2C]`` tokens of the last layer -> ``num_iterations`` encodings ``[B, S, 9]``."""
        pose_tokens = self.token_norm(last_layer_tokens[:, :, 0])
        B, S, _ = pose_tokens.shape
        raw: Tensor | None = None
        outputs = []
        for _ in range(num_iterations):
            # The previous estimate conditions the next one without back-propagating through it.
            cond = self.empty_pose_tokens.expand(B, S, -1) if raw is None else raw.detach()
            shift, scale, gate = self.poseLN_modulation(self.embed_pose(cond)).chunk(3, dim=-1)
            x = gate * (self.adaln_norm(pose_tokens) * (1 + scale) + shift) + pose_tokens
            delta = self.pose_branch(self.trunk_norm(self.trunk(x)))
            raw = delta if raw is None else raw + delta
            outputs.append(activate_pose(raw))
        return outputs


def activate_pose(raw: Tensor) -> Tensor:
    """Raw ``[..., 9]`` -> encoding: translation and quaternion as they are, FoV through ReLU."""
    return torch.cat([raw[..., :7], F.relu(raw[..., 7:])], dim=-1)
