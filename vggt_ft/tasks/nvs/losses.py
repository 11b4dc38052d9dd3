"""The novel-view-synthesis training loss: ``mse_weight * MSE + perceptual_weight * LPIPS-VGG``.

LVSM's configs (``configs/LVSM_scene_*.yaml``) use ``l2_loss_weight: 1.0`` and ``perceptual_loss_weight: 0.5``;
note that LVSM's "perceptual" term is its own VGG19 feature loss (``model/loss.py``, MatConvNet weights) while its
``lpips_loss_weight`` is 0. Here the perceptual term is LPIPS with the VGG network (torchmetrics), with LVSM's 0.5.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from vggt_ft.tasks.nvs.metrics import LPIPSUnavailableError, build_lpips, lpips_available

__all__ = ["NVSLoss"]


class NVSLoss(nn.Module):
    """MSE plus weighted LPIPS-VGG between rendered and target images.

    Args:
        perceptual_weight: weight of LPIPS (LVSM: 0.5). ``> 0`` needs LPIPS: where :func:`lpips_available` says it is
            missing, construction raises :class:`LPIPSUnavailableError` naming the file to place and the package to
            install. ``0`` gives an MSE-only loss with no extra dependency.
        mse_weight: weight of the mean squared error (LVSM: 1.0).

    ``forward(pred, target)`` takes ``[..., 3, H, W]`` images in [0, 1] (e.g. ``[B, St, 3, H, W]``) and returns
    ``{"loss", "mse", "lpips" (when perceptual_weight > 0), "psnr"}``: ``loss`` differentiable, the rest detached;
    ``psnr = -10 log10(mse)`` of the batch, as LVSM logs it.
    """

    def __init__(self, perceptual_weight: float = 0.5, mse_weight: float = 1.0) -> None:
        super().__init__()
        if perceptual_weight < 0 or mse_weight < 0:
            raise ValueError(f"loss weights must be >= 0, got perceptual_weight={perceptual_weight}, "
                             f"mse_weight={mse_weight}")
        self.perceptual_weight, self.mse_weight = float(perceptual_weight), float(mse_weight)
        self._lpips_holder: list[nn.Module] = []
        if self.perceptual_weight > 0:
            ok, reason = lpips_available()
            if not ok:
                raise LPIPSUnavailableError(f"NVSLoss(perceptual_weight={perceptual_weight}) needs LPIPS. {reason}. "
                                            f"Or use NVSLoss(perceptual_weight=0) for an MSE-only loss.")
            # Outside the module tree: frozen, and kept out of the trained model's checkpoints.
            self._lpips_holder.append(build_lpips())

    def forward(self, pred: torch.Tensor, target: torch.Tensor) -> dict[str, torch.Tensor]:
        if pred.shape != target.shape:
            raise ValueError(f"pred {list(pred.shape)} and target {list(target.shape)} must have the same shape")
        if pred.ndim < 4 or pred.shape[-3] != 3:
            raise ValueError(f"pred must have shape [..., 3, H, W], got {list(pred.shape)}")
        mse = F.mse_loss(pred.float(), target.float())
        loss = self.mse_weight * mse
        out = {"mse": mse.detach(), "psnr": (-10 * torch.log10(mse.detach().clamp_min(1e-10)))}
        if self._lpips_holder:
            net = self._lpips_holder[0].to(pred.device)
            flat = pred.reshape(-1, *pred.shape[-3:]), target.reshape(-1, *target.shape[-3:])
            lpips = net(*flat).mean()
            loss = loss + self.perceptual_weight * lpips
            out["lpips"] = lpips.detach()
        out["loss"] = loss
        return out
