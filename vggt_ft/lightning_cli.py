"""The LightningCLI behind ``vggt-ft fit|validate|test|predict``.

Recipes are LightningCLI configs: ``model`` (a :class:`~vggt_ft.tasks.base.TaskModule` subclass with its
``backbone``), ``data`` (a LightningDataModule) and ``trainer``. Unknown keys, wrong types and missing files
are parse errors that name the key path and exit with status 2 (jsonargparse's behaviour).
"""

from __future__ import annotations

import importlib

from lightning.pytorch import LightningDataModule
from lightning.pytorch.cli import LightningCLI

from vggt_ft.tasks.base import TaskModule

# Imported so that recipes may name their classes briefly (``class_path: GeometryTask``).
TASK_PACKAGES = ("vggt_ft.tasks.geometry", "vggt_ft.tasks.nvs", "vggt_ft.tasks.tracking")


def import_tasks() -> None:
    for name in TASK_PACKAGES:
        importlib.import_module(name)


def run_lightning(argv: list[str]) -> int:
    """Run LightningCLI on ``argv`` (``[subcommand, --config, recipe.yaml, ...]``)."""
    import_tasks()
    LightningCLI(TaskModule, LightningDataModule, subclass_mode_model=True, subclass_mode_data=True,
                 args=argv, seed_everything_default=0, save_config_kwargs={"overwrite": True})
    return 0
