"""The LightningCLI behind ``vggt-ft fit|validate|test|predict``.

Recipes are LightningCLI configs: ``model`` (a :class:`~vggt_ft.tasks.base.TaskModule` subclass with its
``backbone``), ``data`` (a LightningDataModule) and ``trainer``. Unknown keys, wrong types and missing files
are parse errors that name the key path and exit with status 2 (jsonargparse's behaviour).
"""

from __future__ import annotations

import importlib
import sys

from lightning.pytorch import LightningDataModule
from lightning.pytorch.cli import LightningCLI

from vggt_ft.tasks.base import TaskModule

# Imported so that recipes may name their classes briefly (``class_path: GeometryTask``).
TASK_PACKAGES = ("vggt_ft.tasks.geometry", "vggt_ft.tasks.nvs", "vggt_ft.tasks.tracking")


def import_tasks() -> None:
    for name in TASK_PACKAGES:
        importlib.import_module(name)


def user_error(err: BaseException) -> BaseException | None:
    """The error a user should read, if ``err`` is (or wraps) one of ours: jsonargparse wraps exceptions raised
    while instantiating recipe classes in its own ``ValueError``s, burying the message that says what to fix."""
    from vggt_ft.backbone.weights import CheckpointMismatchError
    from vggt_ft.tasks.nvs.data import NVSDataError
    from vggt_ft.tasks.nvs.metrics import LPIPSUnavailableError

    ours = (CheckpointMismatchError, NVSDataError, LPIPSUnavailableError, FileNotFoundError)
    seen = set()
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        if isinstance(err, ours):
            return err
        err = err.__cause__ or err.__context__
    return None


def run_lightning(argv: list[str]) -> int:
    """Run LightningCLI on ``argv`` (``[subcommand, --config, recipe.yaml, ...]``); 2 on a user error."""
    import_tasks()
    try:
        LightningCLI(TaskModule, LightningDataModule, subclass_mode_model=True, subclass_mode_data=True,
                     args=argv, seed_everything_default=0, save_config_kwargs={"overwrite": True})
    except Exception as err:  # noqa: BLE001 - re-raised unless it is one of ours
        cause = user_error(err)
        if cause is None:
            raise
        print(f"vggt-ft {argv[0]}: error: {cause}", file=sys.stderr)
        return 2
    return 0
