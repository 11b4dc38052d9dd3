"""NVS metrics and loss (vggt_ft.tasks.nvs.metrics / losses); LPIPS only where its weights are present."""

from __future__ import annotations

import importlib.util
import math
import warnings

import pytest
import torch

from vggt_ft.tasks.nvs.losses import NVSLoss
from vggt_ft.tasks.nvs.metrics import (
    LPIPSUnavailableError,
    NVSMetrics,
    lpips_available,
    psnr_per_image,
    ssim_per_image,
    vgg16_weights_path,
)

HAS_TORCHVISION = importlib.util.find_spec("torchvision") is not None


@pytest.fixture
def empty_torch_home(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    monkeypatch.setattr(torch.hub, "_hub_dir", None)  # a set_dir() elsewhere must not hide TORCH_HOME
    return tmp_path


def _images(*shape, seed=0):
    return torch.rand(*shape, generator=torch.Generator().manual_seed(seed)) * 0.8 + 0.1


def _no_lpips_metrics() -> NVSMetrics:
    return NVSMetrics(lpips=False)


def test_lpips_available_names_the_weight_file_without_downloading(empty_torch_home):
    path = vgg16_weights_path()
    assert path == empty_torch_home / "hub" / "checkpoints" / "vgg16-397923af.pth"
    ok, reason = lpips_available()
    assert not ok
    assert "place vgg16-397923af.pth" in reason and str(path) in reason
    assert ("pip install torchvision" in reason) == (not HAS_TORCHVISION)
    assert not any(empty_torch_home.rglob("*.pth"))  # nothing was fetched
    # With a file at that exact path the weights no longer count as missing.
    path.parent.mkdir(parents=True)
    path.write_bytes(b"")
    ok, reason = lpips_available()
    assert "VGG16 ImageNet weights are missing" not in reason
    assert ok == HAS_TORCHVISION


def test_metrics_without_lpips_report_it_unavailable(empty_torch_home):
    with pytest.warns(UserWarning, match="vgg16-397923af.pth"):
        metric = NVSMetrics(lpips=True)
    assert not metric.lpips_enabled and "hub/checkpoints" in metric.lpips_reason
    target = _images(1, 2, 3, 28, 28)
    metric.update(target, target, ["a"])
    assert "lpips" not in metric.compute()


def test_psnr_of_constant_offset_and_ssim_of_identical_images():
    target = torch.full((4, 3, 32, 32), 0.5)
    torch.testing.assert_close(psnr_per_image(target + 0.1, target), torch.full((4,), 20.0))
    torch.testing.assert_close(psnr_per_image(target + 0.01, target), torch.full((4,), 40.0))
    images = _images(3, 3, 40, 40)
    torch.testing.assert_close(ssim_per_image(images, images), torch.ones(3))
    assert (ssim_per_image(images, _images(3, 3, 40, 40, seed=1)) < 0.5).all()
    # Out-of-range predictions are clamped first, as LVSM does.
    torch.testing.assert_close(psnr_per_image(torch.full((1, 3, 8, 8), 1.3), torch.full((1, 3, 8, 8), 0.9)),
                               torch.tensor([20.0]))


def test_per_scene_averaging_with_different_image_counts():
    metric = _no_lpips_metrics()
    target = torch.full((1, 3, 3, 16, 16), 0.5)
    # Scene "a": one image at 20 dB. Scene "b": three images at 40 dB, one of them in a later update.
    first = target[:, :1]
    metric.update(torch.cat([first + 0.1, first + 0.01]), torch.cat([first, first]), ["a", "b"])
    metric.update(target[:, :2] + 0.01, target[:, :2], ["b"])
    result = metric.compute()
    torch.testing.assert_close(result["psnr"], torch.tensor(30.0, dtype=torch.float64), rtol=1e-6, atol=1e-5)  # not the per-image 35
    assert result["num_scenes"] == 2 and result["num_images"] == 4
    assert result["ssim"].dtype == torch.float64
    metric.reset()
    # Without ids each batch element is a scene; ids may also be given per image.
    metric.update(torch.cat([target + 0.1, target + 0.01]), torch.cat([target, target]))
    torch.testing.assert_close(metric.compute()["psnr"], torch.tensor(30.0, dtype=torch.float64), rtol=1e-6, atol=1e-5)
    metric.reset()
    per_image = torch.tensor([[7, 7, 8]])
    metric.update(torch.cat([target[:, :2] + 0.1, target[:, :1] + 0.01], 1), target, per_image)
    torch.testing.assert_close(metric.compute()["psnr"], torch.tensor(30.0, dtype=torch.float64), rtol=1e-6, atol=1e-5)


def test_metric_input_errors():
    metric = _no_lpips_metrics()
    with pytest.raises(RuntimeError, match="before any update"), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torchmetrics' own compute-before-update warning
        metric.compute()
    with pytest.raises(ValueError, match="same shape"):
        metric.update(torch.zeros(1, 2, 3, 8, 8), torch.zeros(1, 1, 3, 8, 8))
    with pytest.raises(ValueError, match="one id per batch element"):
        metric.update(torch.zeros(2, 1, 3, 8, 8), torch.zeros(2, 1, 3, 8, 8), ["a"])
    with pytest.raises(ValueError, match="scene_ids must have shape"):
        metric.update(torch.zeros(2, 1, 3, 8, 8), torch.zeros(2, 1, 3, 8, 8), torch.zeros(3, dtype=torch.long))


def test_mse_loss_value_psnr_and_gradient():
    loss_fn = NVSLoss(perceptual_weight=0.0)
    target = torch.full((2, 3, 3, 14, 14), 0.5)
    pred = (target + 0.1).requires_grad_()
    out = loss_fn(pred, target)
    torch.testing.assert_close(out["loss"], torch.tensor(0.01))
    torch.testing.assert_close(out["mse"], torch.tensor(0.01))
    torch.testing.assert_close(out["psnr"], torch.tensor(20.0))
    assert "lpips" not in out
    out["loss"].backward()
    torch.testing.assert_close(pred.grad, torch.full_like(pred, 2 * 0.1 / pred.numel()))
    torch.testing.assert_close(NVSLoss(0.0, mse_weight=2.0)(target + 0.1, target)["loss"], torch.tensor(0.02))
    with pytest.raises(ValueError, match="same shape"):
        loss_fn(pred, target[:1])


def test_perceptual_loss_without_lpips_weights_raises_a_clear_error(empty_torch_home):
    with pytest.raises(LPIPSUnavailableError) as err:
        NVSLoss(perceptual_weight=0.5)
    message = str(err.value)
    assert "vgg16-397923af.pth" in message
    assert str(empty_torch_home / "hub" / "checkpoints" / "vgg16-397923af.pth") in message
    assert "perceptual_weight=0" in message
    if not HAS_TORCHVISION:
        assert "pip install torchvision" in message


@pytest.mark.skipif(not lpips_available()[0], reason="LPIPS weights not present (see lpips_available())")
def test_lpips_when_available():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        metric = NVSMetrics(lpips=True)
    images = _images(1, 2, 3, 64, 64)
    metric.update(images, images, ["a"])
    assert math.isclose(float(metric.compute()["lpips"]), 0.0, abs_tol=1e-6)
    pred = _images(1, 2, 3, 64, 64, seed=3).requires_grad_()
    out = NVSLoss(perceptual_weight=0.5)(pred, images)
    assert out["lpips"] > 0
    out["loss"].backward()
    assert pred.grad is not None and torch.isfinite(pred.grad).all()
