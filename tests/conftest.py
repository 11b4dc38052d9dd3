"""Shared test fixtures. Tests never reach the network: the Hub is forced offline here."""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "offline")
os.environ.setdefault("JSONARGPARSE_DEPRECATION_WARNINGS", "off")  # LightningCLI still uses the old API

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
import torch  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
REFERENCE = SHARED / "reference"
IMAGES = SHARED / "images"
SHARED_MISSING = (f"needs the shared data folder {SHARED} beside the repository (reference fixtures and photos); "
                  "a bare clone has none")


def need_shared(*parts: str) -> Path:
    """``../shared/<parts>``, or skip the calling test (module, when called at import) naming the folder.

    Under ``CI=true`` a missing ``../shared`` already failed in :func:`pytest_configure`, so CI never skips these.
    """
    if not SHARED.is_dir():
        pytest.skip(SHARED_MISSING, allow_module_level=True)
    return SHARED.joinpath(*parts)


def pytest_addoption(parser) -> None:
    parser.addoption("--run-long", action="store_true", default=bool(os.environ.get("VGGT_FT_LONG_TESTS")),
                     help="also run the tests marked long: a recipe's whole training (tens of CPU minutes each); "
                          "or set VGGT_FT_LONG_TESTS=1")


def pytest_configure(config) -> None:
    if os.environ.get("CI", "").lower() == "true" and not SHARED.is_dir():
        raise pytest.UsageError(f"CI=true, but {SHARED} is missing: CI must run the tests that read it")


def pytest_collection_modifyitems(config, items) -> None:
    if config.getoption("--run-long"):
        return
    skip = pytest.mark.skip(reason="a recipe's whole training, tens of CPU minutes: run with --run-long "
                                   "(or VGGT_FT_LONG_TESTS=1)")
    for item in items:
        if "long" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture(scope="session")
def tiny_config():
    from vggt_ft.backbone import VGGTConfig

    return VGGTConfig.from_preset("tiny")
