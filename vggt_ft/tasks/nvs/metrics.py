"""Novel-view-synthesis metrics: PSNR, SSIM and LPIPS per target image, averaged per scene, then over scenes.

As LVSM's ``utils/metric_utils.py``: PSNR on images clamped to [0, 1]; SSIM with an 11-pixel Gaussian window of
sigma 1.5 (LVSM calls scikit-image with ``gaussian_weights=True, win_size=11``, which keeps scikit-image's
sample-covariance factor 121/120; torchmetrics' SSIM, used here, follows Wang et al. without it, so values differ
slightly); LPIPS with the VGG network on [0, 1] inputs.

LPIPS needs ``torchvision`` and two weight files that nothing here downloads (there is no network):
torchvision's VGG16 ImageNet weights in the torch hub cache (:func:`vgg16_weights_path`) and torchmetrics'
bundled LPIPS linear layers. :func:`lpips_available` checks both without loading anything; where LPIPS is
unavailable it is left out of the results, never replaced by a stand-in.
"""

from __future__ import annotations

import hashlib
import importlib.util
import uuid
import warnings
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import nn
from torchmetrics import Metric
from torchmetrics.functional.image import peak_signal_noise_ratio, structural_similarity_index_measure
from torchmetrics.utilities import dim_zero_cat

from vggt_ft.errors import VggtFtError

__all__ = [
    "LPIPSUnavailableError",
    "NVSMetrics",
    "build_lpips",
    "lpips_available",
    "psnr_per_image",
    "ssim_per_image",
    "vgg16_weights_path",
]

# torchvision's VGG16_Weights.IMAGENET1K_V1 (= DEFAULT, what torchmetrics' LPIPS loads).
VGG16_WEIGHTS_URL = "https://download.pytorch.org/models/vgg16-397923af.pth"
SSIM_KERNEL_SIZE = 11
SSIM_SIGMA = 1.5


class LPIPSUnavailableError(VggtFtError, RuntimeError):
    """LPIPS cannot be built here; the message says what to install and which file to place where."""


def vgg16_weights_path() -> Path:
    """Where torchvision looks for the VGG16 ImageNet weights: ``torch.hub.get_dir()/checkpoints/<file>``, i.e.
    ``$TORCH_HOME/hub/checkpoints/vgg16-397923af.pth`` (``TORCH_HOME`` defaults to ``~/.cache/torch``)."""
    url = VGG16_WEIGHTS_URL
    if importlib.util.find_spec("torchvision") is not None:
        from torchvision.models import VGG16_Weights  # importing downloads nothing

        url = VGG16_Weights.DEFAULT.url
    return Path(torch.hub.get_dir()) / "checkpoints" / url.rsplit("/", 1)[-1]


def _lpips_linear_weights_path(net: str) -> Path | None:
    spec = importlib.util.find_spec("torchmetrics.functional.image.lpips")
    return None if spec is None or spec.origin is None else Path(spec.origin).parent / "lpips_models" / f"{net}.pth"


def lpips_available(net: str = "vgg") -> tuple[bool, str]:
    """Whether torchmetrics' LPIPS (``net`` = ``"vgg"``) can be built offline, and why not.

    Checks, without downloading or loading anything: ``torchvision`` is importable, the VGG16 ImageNet weights
    are at :func:`vgg16_weights_path`, torchmetrics' bundled ``lpips_models/vgg.pth`` exists.

    Returns:
        ``(True, "")`` or ``(False, reason)``, the reason naming each missing piece and how to supply it.
    """
    if net != "vgg":
        raise ValueError(f"only the LPIPS 'vgg' network is supported, got {net!r}")
    problems = []
    if importlib.util.find_spec("torchvision") is None:
        problems.append("torchvision is not installed (pip install torchvision)")
    weights = vgg16_weights_path()
    if not weights.is_file():
        problems.append(f"the VGG16 ImageNet weights are missing: place {weights.name} (from {VGG16_WEIGHTS_URL}) "
                        f"at {weights} (the torch hub cache, $TORCH_HOME/hub/checkpoints)")
    linear = _lpips_linear_weights_path(net)
    if linear is None or not linear.is_file():
        problems.append(f"torchmetrics' LPIPS linear weights are missing ({linear}): reinstall torchmetrics "
                        f"(pip install --force-reinstall torchmetrics)")
    if problems:
        return False, "LPIPS (VGG) is unavailable: " + "; ".join(problems)
    return True, ""


class _PerImageLPIPS(nn.Module):
    """Frozen LPIPS-VGG: ``(pred [N, 3, H, W], target [N, 3, H, W])`` in [0, 1] -> ``[N]`` distances."""

    def __init__(self) -> None:
        super().__init__()
        from torchmetrics.image.lpip import LearnedPerceptualImagePatchSimilarity

        # The metric object only averages; its network returns one value per image pair.
        self.net = LearnedPerceptualImagePatchSimilarity(net_type="vgg", normalize=True).net
        self.net.requires_grad_(False).eval()

    def forward(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return self.net(pred.float(), target.float(), normalize=True).reshape(-1)


def build_lpips() -> nn.Module:
    """The frozen per-image LPIPS-VGG module, or :class:`LPIPSUnavailableError` saying what is missing."""
    ok, reason = lpips_available()
    if not ok:
        raise LPIPSUnavailableError(reason)
    return _PerImageLPIPS()


def _as_images(name: str, x: torch.Tensor) -> torch.Tensor:
    if x.ndim < 4 or x.shape[-3] != 3:
        raise ValueError(f"{name} must have shape [..., 3, H, W], got {list(x.shape)}")
    return x.reshape(-1, *x.shape[-3:])


def psnr_per_image(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """PSNR in dB ``[N]`` of ``[..., 3, H, W]`` images (flattened to ``N``), both clamped to [0, 1] first."""
    pred, target = _as_images("pred", pred).clamp(0, 1), _as_images("target", target).clamp(0, 1)
    return peak_signal_noise_ratio(pred, target, data_range=1.0, reduction="none", dim=(1, 2, 3))


def ssim_per_image(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """SSIM ``[N]`` (Gaussian window 11, sigma 1.5, data range 1) of ``[..., 3, H, W]`` images in [0, 1]."""
    pred, target = _as_images("pred", pred).clamp(0, 1), _as_images("target", target).clamp(0, 1)
    return structural_similarity_index_measure(pred, target, gaussian_kernel=True, sigma=SSIM_SIGMA,
                                               kernel_size=SSIM_KERNEL_SIZE, data_range=1.0, reduction="none")


def _name_key(name: str) -> int:
    # A stable 63-bit hash, the same in every process, so keys survive a distributed gather.
    return int.from_bytes(hashlib.blake2b(name.encode(), digest_size=8).digest(), "little") >> 1


class NVSMetrics(Metric):
    """PSNR / SSIM / LPIPS over target views, averaged per scene, then over scenes (as LVSM's evaluation summary).

    Args:
        lpips: compute LPIPS where :func:`lpips_available` says it can be; if it cannot, a warning gives the reason
            (also in :attr:`lpips_reason`) and results have no ``"lpips"`` key.

    ``update(pred, target, scene_ids=None)``:
        pred, target: ``[B, St, 3, H, W]`` in [0, 1] (``[B, 3, H, W]`` is read as ``St = 1``).
        scene_ids: one id per batch element (``B`` strings or ints, or an int tensor ``[B]``), or per image
            (int tensor ``[B, St]``); images with the same id, in any update, form one scene. ``None``: every batch
            element is its own scene.

    ``compute()`` returns float64 scalars ``{"psnr", "ssim", ["lpips"], "num_scenes", "num_images"}``.
    """

    is_differentiable = False
    higher_is_better = None
    full_state_update = False

    def __init__(self, lpips: bool = True, **kwargs) -> None:
        super().__init__(**kwargs)
        if lpips:
            self.lpips_enabled, self.lpips_reason = lpips_available()
            if not self.lpips_enabled:
                warnings.warn(f"NVSMetrics reports no LPIPS. {self.lpips_reason}", stacklevel=2)
        else:
            self.lpips_enabled, self.lpips_reason = False, "LPIPS disabled (lpips=False)"
        # Held outside the module tree so checkpoints of whatever owns this metric do not carry VGG's weights.
        self._lpips_holder = [build_lpips()] if self.lpips_enabled else []
        for state in ("psnr", "ssim", "lpips", "scene"):
            self.add_state(state, default=[], dist_reduce_fx="cat")
        self._anonymous = uuid.uuid4().hex  # unnamed scenes: unique keys per process
        self._anonymous_count = 0

    def _scene_keys(self, scene_ids, batch: int, per_scene: int) -> torch.Tensor:
        if scene_ids is None:
            names = [f"{self._anonymous}:{self._anonymous_count + b}" for b in range(batch)]
            self._anonymous_count += batch
            scene_ids = names
        if isinstance(scene_ids, torch.Tensor):
            keys = scene_ids.to(torch.int64).cpu()
            if tuple(keys.shape) == (batch,):
                keys = keys[:, None].expand(batch, per_scene)
            elif tuple(keys.shape) != (batch, per_scene):
                raise ValueError(f"scene_ids must have shape [{batch}] or [{batch}, {per_scene}], "
                                 f"got {list(keys.shape)}")
            return keys.reshape(-1)
        if isinstance(scene_ids, (str, int)) or len(scene_ids) != batch:
            raise ValueError(f"scene_ids must hold one id per batch element ({batch}), got {scene_ids!r}")
        keys = [_name_key(s) if isinstance(s, str) else int(s) for s in scene_ids]
        return torch.tensor(keys, dtype=torch.int64)[:, None].expand(batch, per_scene).reshape(-1)

    def update(self, pred: torch.Tensor, target: torch.Tensor, scene_ids: Sequence | torch.Tensor | None = None):
        if pred.shape != target.shape:
            raise ValueError(f"pred {list(pred.shape)} and target {list(target.shape)} must have the same shape")
        if pred.ndim == 4:
            pred, target = pred[:, None], target[:, None]
        if pred.ndim != 5 or pred.shape[2] != 3:
            raise ValueError(f"pred must have shape [B, St, 3, H, W], got {list(pred.shape)}")
        batch, per_scene = pred.shape[:2]
        pred, target = pred.detach().float(), target.detach().float()
        self.scene.append(self._scene_keys(scene_ids, batch, per_scene).to(self.device))
        self.psnr.append(psnr_per_image(pred, target).double())
        self.ssim.append(ssim_per_image(pred, target).double())
        if self._lpips_holder:
            net = self._lpips_holder[0].to(pred.device)
            with torch.no_grad():
                flat = pred.reshape(-1, *pred.shape[2:]).clamp(0, 1), target.reshape(-1, *pred.shape[2:]).clamp(0, 1)
                self.lpips.append(net(*flat).double())

    def compute(self) -> dict[str, torch.Tensor]:
        # After a DDP sync torchmetrics has already concatenated list states into one tensor.
        if (self.scene.numel() == 0) if isinstance(self.scene, torch.Tensor) else not self.scene:
            raise RuntimeError("NVSMetrics.compute() before any update(): no images to average")
        keys = dim_zero_cat(self.scene)
        _, scene_of_image = torch.unique(keys, return_inverse=True)
        num_scenes = int(scene_of_image.max()) + 1
        counts = torch.bincount(scene_of_image, minlength=num_scenes).double()

        def per_scene_then_mean(values: torch.Tensor) -> torch.Tensor:
            sums = torch.zeros(num_scenes, dtype=torch.float64, device=values.device)
            sums.index_add_(0, scene_of_image.to(values.device), values.double())
            return (sums / counts.to(values.device)).mean()

        results = {"psnr": per_scene_then_mean(dim_zero_cat(self.psnr)),
                   "ssim": per_scene_then_mean(dim_zero_cat(self.ssim))}
        if self._lpips_holder:
            results["lpips"] = per_scene_then_mean(dim_zero_cat(self.lpips))
        results["num_scenes"] = torch.tensor(float(num_scenes), dtype=torch.float64)
        results["num_images"] = torch.tensor(float(keys.numel()), dtype=torch.float64)
        return results
