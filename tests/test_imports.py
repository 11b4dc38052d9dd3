"""Every module of the package imports with the declared dependencies alone (CI runs this in a clean venv)."""

from __future__ import annotations

import importlib
import pkgutil

import pytest

import vggt_ft

MODULES = sorted(m.name for m in pkgutil.walk_packages(vggt_ft.__path__, prefix="vggt_ft."))


def test_the_package_has_its_modules():
    assert {"vggt_ft.cli", "vggt_ft.backbone", "vggt_ft.tasks.geometry", "vggt_ft.tasks.nvs",
            "vggt_ft.tasks.tracking"} <= set(MODULES)


@pytest.mark.parametrize("name", MODULES)
def test_module_imports(name):
    importlib.import_module(name)


def test_builtin_recipes_and_presets_ship_with_the_package():
    from vggt_ft.backbone.config import PRESETS_DIR
    from vggt_ft.cli import builtin_recipes

    assert {"geometry", "nvs", "tracking"} <= set(builtin_recipes())
    assert {"tiny", "small", "vggt-1b"} <= {p.stem for p in PRESETS_DIR.glob("*.yaml")}
