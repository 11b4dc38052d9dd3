"""Loggers: Weights & Biases offline by default (no account needed), CSV beside it, images as PNG files.

``WandbLogger`` here is Lightning's with one change of default: it runs offline unless the environment says
otherwise (``WANDB_MODE=online``, or a ``WANDB_API_KEY``). Runs logged offline can be uploaded later with
``wandb sync``.

Step numbers: during ``fit`` (with the :class:`CompletedSteps` callback, which the ``vggt-ft`` CLI adds), both loggers
record the number of optimiser steps completed, as the checkpoint names do (``{step}`` is ``trainer.global_step``):
the training losses and learning rate of the N-th step, and a validation run after it, are in the rows of step N, so
``best-step=500.ckpt`` is the validation of the CSV's step 500. (Lightning alone logs the N-th step as N - 1.)
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.loggers import CSVLogger as _LightningCSVLogger
from lightning.pytorch.loggers import WandbLogger as _LightningWandbLogger

from vggt_ft.io import write_png

__all__ = ["CSVLogger", "CompletedSteps", "WandbLogger", "log_images", "colorize", "to_uint8", "label_rows"]


def _offline_by_default() -> bool:
    mode = os.environ.get("WANDB_MODE", "").lower()
    if mode:
        return mode in ("offline", "dryrun", "disabled")
    return not os.environ.get("WANDB_API_KEY")


class _CompletedStepNumbers:
    """``log_metrics`` adds :attr:`step_offset` to the step Lightning gives (1 while :class:`CompletedSteps` says a
    fit runs: Lightning's step is then the index of the step under way, from 0)."""

    step_offset = 0

    def log_metrics(self, metrics, step: int | None = None) -> None:
        super().log_metrics(metrics, None if step is None else step + self.step_offset)


class CompletedSteps(Callback):
    """During ``fit``, our loggers record the number of completed optimiser steps (see the module docstring), the
    number ``trainer.global_step`` and the checkpoint names say; ``validate`` / ``test`` keep Lightning's numbers.
    Other loggers are left as they are."""

    @staticmethod
    def _set(trainer, offset: int) -> None:
        for logger in trainer.loggers:
            if isinstance(logger, _CompletedStepNumbers):
                logger.step_offset = offset

    def setup(self, trainer, pl_module, stage: str) -> None:
        if stage == "fit":
            self._set(trainer, 1)

    def teardown(self, trainer, pl_module, stage: str) -> None:
        if stage == "fit":
            self._set(trainer, 0)


class WandbLogger(_CompletedStepNumbers, _LightningWandbLogger):
    """Lightning's ``WandbLogger``; ``offline=None`` (the default) means offline unless the environment opts in.

    ``save_dir=None``: the run folder (``vggt-ft`` fills it from ``trainer.default_root_dir``; else ``.``).
    """

    def __init__(self, name: str | None = None, save_dir: str | None = None, project: str = "vggt-ft",
                 offline: bool | None = None, log_model: bool = False, **kwargs) -> None:
        # Absolute: wandb's service process keeps the working folder it started in, and resolves relative paths there.
        save_dir = os.path.abspath("." if save_dir is None else save_dir)
        os.makedirs(save_dir, exist_ok=True)
        super().__init__(name=name, save_dir=save_dir, project=project,
                         offline=_offline_by_default() if offline is None else offline, log_model=log_model, **kwargs)
        if self._wandb_init.get("anonymous") is None:
            # Lightning passes anonymous=None unless asked, and wandb (0.32 here) warns about any value given
            # ("The anonymous setting has no effect and will be removed") on every run.
            self._wandb_init.pop("anonymous", None)

    def _step_as_given(self, method, *args, **kwargs):
        offset, self.step_offset = self.step_offset, 0
        try:
            return method(*args, **kwargs)
        finally:
            self.step_offset = offset

    # Media take the step their caller gives as is (log_images gives trainer.global_step: completed steps).
    def log_image(self, *args, **kwargs) -> None:
        return self._step_as_given(super().log_image, *args, **kwargs)

    def log_table(self, *args, **kwargs) -> None:
        return self._step_as_given(super().log_table, *args, **kwargs)

    def log_text(self, *args, **kwargs) -> None:
        return self._step_as_given(super().log_text, *args, **kwargs)

    def log_video(self, *args, **kwargs) -> None:
        return self._step_as_given(super().log_video, *args, **kwargs)

    def log_audio(self, *args, **kwargs) -> None:
        return self._step_as_given(super().log_audio, *args, **kwargs)


class CSVLogger(_CompletedStepNumbers, _LightningCSVLogger):
    """Lightning's ``CSVLogger`` writing ``<save_dir>/csv/version_N/metrics.csv``; ``save_dir=None``: the run folder
    (filled by ``vggt-ft`` from ``trainer.default_root_dir``; else ``.``)."""

    def __init__(self, save_dir: str | None = None, name: str = "csv", **kwargs) -> None:
        super().__init__(save_dir="." if save_dir is None else save_dir, name=name, **kwargs)


def to_uint8(image: np.ndarray) -> np.ndarray:
    """``[3, H, W]`` or ``[H, W, 3]`` float in [0, 1] -> ``[H, W, 3]`` uint8 RGB."""
    image = np.asarray(image, dtype=np.float32)
    if image.ndim == 3 and image.shape[0] in (1, 3) and image.shape[-1] not in (1, 3):
        image = image.transpose(1, 2, 0)
    if image.shape[-1] == 1:
        image = np.repeat(image, 3, axis=-1)
    return (np.clip(image, 0.0, 1.0) * 255 + 0.5).astype(np.uint8)


def colorize(values: np.ndarray, valid: np.ndarray | None = None, lo: float | None = None,
             hi: float | None = None) -> np.ndarray:
    """``[H, W]`` scalar map (e.g. depth) -> ``[H, W, 3]`` uint8 RGB (turbo colour map); invalid pixels black."""
    values = np.asarray(values, dtype=np.float32)
    mask = np.isfinite(values) if valid is None else (np.asarray(valid, bool) & np.isfinite(values))
    if mask.any():
        lo = float(np.percentile(values[mask], 2)) if lo is None else lo
        hi = float(np.percentile(values[mask], 98)) if hi is None else hi
    else:
        lo, hi = 0.0, 1.0
    scaled = np.clip((values - lo) / max(hi - lo, 1e-8), 0, 1)
    color = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1]
    return np.where(mask[..., None], color, 0).astype(np.uint8)


def label_rows(image: np.ndarray, labels: list[tuple[str, int]], width: int = 0) -> np.ndarray:
    """``[H, W, 3]`` uint8 with a white column on its left naming its rows: ``(text, top row)`` each, the text
    written from that row down, one line per ``"\\n"``. ``width``: the column's, in pixels (0: the longest line's)."""
    font, scale, thick, line = cv2.FONT_HERSHEY_SIMPLEX, 0.35, 1, 12
    lines = [(part, top + 10 + i * line) for text, top in labels for i, part in enumerate(text.split("\n"))]
    width = width or 6 + max((cv2.getTextSize(t, font, scale, thick)[0][0] for t, _ in lines), default=0)
    column = np.full((image.shape[0], width, 3), 255, np.uint8)
    for text, y in lines:
        cv2.putText(column, text, (3, y), font, scale, (40, 40, 40), thick, cv2.LINE_AA)
    return np.concatenate([column, image], axis=1)


def log_images(module, key: str, images: list[np.ndarray], caption: str | None = None) -> list[Path]:
    """Log ``[H, W, 3]`` uint8 RGB ``images`` under ``key`` at the current global step.

    They always go to ``<trainer.default_root_dir>/images/<key>/step<N>_<i>.png`` (the run directory is where a person looks
    first), and to every logger that takes images (wandb).
    """
    trainer = module.trainer
    step = trainer.global_step
    written = []
    if trainer.is_global_zero:
        root = Path(trainer.default_root_dir) / "images" / key.replace("/", "_")
        for i, image in enumerate(images):
            written.append(write_png(root / f"step{step:07d}_{i}.png", image))
    for logger in trainer.loggers:
        if isinstance(logger, _LightningWandbLogger):
            logger.log_image(key=key, images=list(images), step=step,
                             caption=[caption] * len(images) if caption else None)
    return written
