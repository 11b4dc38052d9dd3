"""Training progress as the ``vggt-ft`` CLI shows it (:func:`default_callbacks`, added to every recipe's callbacks).

- On a terminal, :class:`StepProgressBar`: Lightning's rich bar, but a run bounded by ``max_steps`` counts its steps
  (``Epoch 7, steps ━━━━━━ 350/500 0:01:10 • 0:00:20 5.00it/s train_loss: 0.21``) instead of Lightning's
  ``Epoch 7/-2`` and a bar that restarts every epoch.
- When stdout is not a terminal (a log file, a batch job, a pipe), where the rich bar prints nothing until the end,
  :class:`PlainProgress`: a plain line every N steps (about 20 a run; ``every_n_steps`` to choose) with the step,
  the progress-bar metrics (the training loss) and steps per second, and after each validation its main metrics::

      step 25/500  epoch 0  train_loss 0.2081  3.21 steps/s
      validation at step 100: val/loss 0.1876  val/psnr 7.287  val/ssim 0.4492

A recipe that names a progress bar callback itself (``PlainProgress`` with its own ``every_n_steps``, say, also on a
terminal: ``--trainer.callbacks+=vggt_ft.progress.PlainProgress --trainer.callbacks.every_n_steps=10``), or
``trainer.enable_progress_bar: false``, gets none of these.
"""

from __future__ import annotations

import math
import sys
import time
from typing import Any

from lightning.pytorch.callbacks import Callback, ProgressBar, RichProgressBar
from lightning.pytorch.utilities.imports import _RICH_AVAILABLE

__all__ = ["PlainProgress", "StepProgressBar", "default_callbacks", "main_metrics"]


def stdout_is_terminal() -> bool:
    try:
        return sys.stdout.isatty()
    except (AttributeError, ValueError):  # replaced or closed stdout
        return False


def _counts_steps(trainer) -> bool:
    """The run ends at ``max_steps``, epochs unbounded (Lightning's ``max_epochs`` is then -1)."""
    return trainer.max_steps > 0 and (trainer.max_epochs is None or trainer.max_epochs < 0)


class StepProgressBar(RichProgressBar):
    """Lightning's ``RichProgressBar``; where the run ends at ``max_steps`` (epochs unbounded) its training bar counts
    the run's optimiser steps (``trainer.global_step`` of ``max_steps``, one bar across epochs, with the ETA of the
    run), described ``Epoch N, steps``; with ``max_epochs`` it is Lightning's (``Epoch N/M``), without any bound
    ``Epoch N`` (never ``Epoch N/-2``)."""

    @property
    def total_train_batches(self) -> int | float:
        return self.trainer.max_steps if _counts_steps(self.trainer) else super().total_train_batches

    def _get_train_description(self, current_epoch: int) -> str:
        max_epochs = self.trainer.max_epochs
        if max_epochs is not None and max_epochs >= 0:
            return super()._get_train_description(current_epoch)
        text = f"Epoch {current_epoch}" + (", steps" if _counts_steps(self.trainer) else "")
        return f"{text:{len(self.validation_description)}}"

    def on_train_epoch_start(self, trainer, pl_module) -> None:
        if not _counts_steps(trainer) or self.is_disabled or self._leave or self.progress is None \
                or self.train_progress_bar_id is None:
            return super().on_train_epoch_start(trainer, pl_module)
        # One bar for the run: a new epoch changes its description, not its count (Lightning's resets it).
        description = self._get_train_description(trainer.current_epoch)
        if self.theme.description:
            description = f"[{self.theme.description}]{description}"
        self.progress.update(self.train_progress_bar_id, description=description, visible=True)
        self.refresh()

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx: int) -> None:
        if not _counts_steps(trainer):
            return super().on_train_batch_end(trainer, pl_module, outputs, batch, batch_idx)
        if not self.is_disabled and self.train_progress_bar_id is None:
            self._initialize_train_progress_bar_id()  # resumed mid-epoch
        self._update(self.train_progress_bar_id, trainer.global_step)
        self._update_metrics(trainer, pl_module)
        self.refresh()


def main_metrics(metrics: dict[str, Any], prefix: str = "val/") -> dict[str, float]:
    """The headline numbers of an evaluation among ``metrics``: ``<prefix><name>`` scalars, leaving out the loss
    terms (``val/loss/mse``: more than one ``/``) and the counts (``val/num_scenes``)."""
    out = {}
    for key, value in metrics.items():
        if not key.startswith(prefix) or "/" in key[len(prefix):] or key[len(prefix):].startswith("num_"):
            continue
        try:
            out[key] = float(value)
        except (TypeError, ValueError, RuntimeError):  # a tensor of several values
            continue
    return dict(sorted(out.items()))


def _number(value: Any) -> str:
    try:
        value = float(value)
    except (TypeError, ValueError, RuntimeError):
        return str(value)
    return f"{value:.4g}"


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


class PlainProgress(ProgressBar):
    """Progress as plain lines on stdout (flushed at once), for output that is not a terminal.

    Args:
        every_n_steps: a line every this many optimiser steps; ``None``: about ``lines`` lines over the run (its
            ``max_steps``, else the steps its epochs make), at least one a step.
        lines: how many lines ``every_n_steps=None`` aims at.

    Each line: ``step N/TOTAL  epoch E  <progress-bar metrics, e.g. train_loss>  S steps/s`` (steps per second since
    the previous line, validation time left out); after each validation in ``fit``, ``validation at step N:`` and
    its :func:`main_metrics`; at the end, the steps run and the time they took. Only the first process prints.
    """

    def __init__(self, every_n_steps: int | None = None, lines: int = 20) -> None:
        super().__init__()
        if every_n_steps is not None and (not isinstance(every_n_steps, int) or every_n_steps < 1):
            raise ValueError(f"PlainProgress every_n_steps must be an integer >= 1 or None, got {every_n_steps!r}")
        if not isinstance(lines, int) or lines < 1:
            raise ValueError(f"PlainProgress lines must be an integer >= 1, got {lines!r}")
        self.every_n_steps = every_n_steps
        self.lines = lines
        self._enabled = True
        self.interval = every_n_steps or 1
        self.total: int | None = None
        self._last_step = 0
        self._last_time = 0.0
        self._start_step = 0
        self._start_time = 0.0
        self._paused = 0.0  # validation seconds since the last line
        self._val_start: float | None = None

    # ProgressBar's contract
    @property
    def is_enabled(self) -> bool:
        return self._enabled

    @property
    def is_disabled(self) -> bool:
        return not self._enabled

    def disable(self) -> None:
        self._enabled = False

    def enable(self) -> None:
        self._enabled = True

    def print(self, *args: Any, **kwargs: Any) -> None:
        if self._enabled:
            print(*args, **kwargs, flush=True)

    # training
    def _run_total(self, trainer) -> int | None:
        if trainer.max_steps > 0:
            return int(trainer.max_steps)
        try:
            total = trainer.estimated_stepping_batches
        except Exception:  # noqa: BLE001 - a loader without a length: no total to show
            return None
        return int(total) if math.isfinite(total) else None

    def on_train_start(self, trainer, pl_module) -> None:
        self.total = self._run_total(trainer)
        if self.every_n_steps is not None:
            self.interval = self.every_n_steps
        elif self.total:
            self.interval = max(1, math.ceil((self.total - trainer.global_step) / self.lines))
        else:
            self.interval = max(1, trainer.log_every_n_steps or 50)
        self._start_step = self._last_step = trainer.global_step
        self._start_time = self._last_time = time.monotonic()
        self._paused = 0.0
        if trainer.global_step:
            what = f"training from step {trainer.global_step}" + (f" to {self.total}" if self.total else "")
        else:
            what = f"training {self.total} steps" if self.total else "training"
        self.print(f"{what}: a line every {self.interval} step{'s' * (self.interval > 1)}")

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx: int) -> None:
        step = trainer.global_step
        if self.is_disabled or step == self._last_step:  # an accumulation batch: no optimiser step yet
            return
        if step % self.interval and step != self.total and not trainer.should_stop:
            return
        now = time.monotonic()
        seconds = now - self._last_time - self._paused
        rate = (step - self._last_step) / seconds if seconds > 0 else float("nan")
        metrics = {k: v for k, v in self.get_metrics(trainer, pl_module).items() if k != "v_num"}
        parts = [f"step {step}/{self.total}" if self.total else f"step {step}", f"epoch {trainer.current_epoch}"]
        parts += [f"{k} {_number(v)}" for k, v in metrics.items()]
        parts.append(f"{rate:.3g} steps/s")
        self.print("  ".join(parts))
        self._last_step, self._last_time, self._paused = step, now, 0.0

    def on_train_end(self, trainer, pl_module) -> None:
        steps = trainer.global_step - self._start_step
        self.print(f"trained {steps} step{'s' * (steps != 1)} in {_duration(time.monotonic() - self._start_time)}"
                   f" (to step {trainer.global_step})")

    # validation inside fit
    def on_validation_start(self, trainer, pl_module) -> None:
        self._val_start = time.monotonic()

    def on_validation_end(self, trainer, pl_module) -> None:
        if self._val_start is not None:
            self._paused += time.monotonic() - self._val_start
            self._val_start = None
        if trainer.sanity_checking or trainer.state.fn != "fit":
            return  # validate / test print Lightning's table of results
        metrics = main_metrics(trainer.callback_metrics)
        text = "  ".join(f"{k} {_number(v)}" for k, v in metrics.items()) or "(no val/ metric logged)"
        self.print(f"validation at step {trainer.global_step}: {text}")


def default_callbacks(trainer: Any) -> list[Callback]:
    """The callbacks the CLI adds to a recipe's, given its instantiated trainer settings (``callbacks``,
    ``enable_progress_bar``): :class:`~vggt_ft.loggers.CompletedSteps`, and the progress display (see the module
    docstring) unless the recipe names a progress bar itself or turns it off."""
    from vggt_ft.loggers import CompletedSteps

    def get(key: str, default: Any = None) -> Any:
        return trainer.get(key, default) if hasattr(trainer, "get") else getattr(trainer, key, default)

    callbacks = get("callbacks") or []
    callbacks = list(callbacks) if isinstance(callbacks, (list, tuple)) else [callbacks]
    out: list[Callback] = []
    if not any(isinstance(c, CompletedSteps) for c in callbacks):
        out.append(CompletedSteps())
    if get("enable_progress_bar") is False or any(isinstance(c, ProgressBar) for c in callbacks):
        return out
    if not stdout_is_terminal():
        out.append(PlainProgress())
    elif _RICH_AVAILABLE:
        out.append(StepProgressBar())
    return out  # a terminal without rich: Lightning's tqdm bar, whose "Epoch N" has no bogus total
