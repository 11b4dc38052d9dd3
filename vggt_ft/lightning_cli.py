"""The LightningCLI behind ``vggt-ft fit|validate|test|predict``.

Recipes are LightningCLI configs: ``model`` (a :class:`~vggt_ft.tasks.base.TaskModule` subclass with its
``backbone``), ``data`` (a LightningDataModule) and ``trainer``. Unknown keys, wrong types and missing files
are parse errors that name the key path and exit with status 2 (jsonargparse's behaviour).
"""

from __future__ import annotations

import importlib
import os
import sys
from pathlib import Path

from lightning.pytorch import LightningDataModule
from lightning.pytorch.cli import LightningCLI

from vggt_ft.tasks.base import TaskModule

# Imported so that recipes may name their classes briefly (``class_path: GeometryTask``).
TASK_PACKAGES = ("vggt_ft.tasks.geometry", "vggt_ft.tasks.nvs", "vggt_ft.tasks.tracking")


def import_tasks() -> None:
    for name in TASK_PACKAGES:
        importlib.import_module(name)


PACKAGE_DIR = str(Path(__file__).resolve().parent)


def _raised_by_us(err: BaseException) -> bool:
    tb = err.__traceback__
    last = None
    while tb is not None:
        last, tb = tb, tb.tb_next
    return last is not None and last.tb_frame.f_code.co_filename.startswith(PACKAGE_DIR)


def user_error(err: BaseException) -> BaseException | None:
    """The error a user should read, if ``err`` is (or wraps) one raised by vggt-ft's own checks: a ``ValueError``
    / ``FileNotFoundError`` / ``KeyError`` from our code, or an error type of ours (LPIPS missing, checkpoint
    mismatch). jsonargparse wraps errors raised while building recipe classes in its own, burying the message."""
    from vggt_ft.tasks.nvs.metrics import LPIPSUnavailableError

    seen = set()
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        if isinstance(err, LPIPSUnavailableError) or (
                isinstance(err, (ValueError, FileNotFoundError, KeyError)) and _raised_by_us(err)):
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
        if cause is None or os.environ.get("VGGT_FT_TRACEBACK"):
            raise
        print(f"vggt-ft {argv[0]}: error: {cause}\n(set VGGT_FT_TRACEBACK=1 for the traceback)", file=sys.stderr)
        return 2
    return 0
