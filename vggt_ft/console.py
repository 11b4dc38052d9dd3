"""What vggt-ft's Lightning commands print besides their results: third-party noise left out, our own warnings as one
line, and where the backbone's weights really come from.

Standard library only: :mod:`vggt_ft.backbone` imports it.

:func:`quiet_noise` (called where ``vggt-ft fit|validate|test|predict`` start) leaves out, by their exact text and
origin, messages that say nothing to a vggt-ft user:

- torch's ``isinstance(treespec, LeafSpec)`` deprecation, raised by Lightning's own ``utilities/_pytree.py`` on every
  run (Lightning's to change, not the user's);
- Lightning's ``💡 Tip: For seamless cloud logging ... litlogger`` advertisement, printed at every Trainer start.

(wandb's ``The anonymous setting has no effect`` is fixed at its cause in :class:`vggt_ft.loggers.WandbLogger`.)
Every other warning is kept. Warnings raised by vggt-ft itself are written for the user: they are shown as one line,
``vggt-ft: warning: <message>``, without Python's file, line and source line (e.g. the NVS recipe's "NVSMetrics
reports no LPIPS ...: torchvision is not installed", which says what validation leaves out and how to get it).
"""

from __future__ import annotations

import contextlib
import contextvars
import logging
import os
import warnings
from collections.abc import Iterator

PACKAGE_DIR = os.path.dirname(os.path.realpath(__file__))

#: (message regex, category, module regex) of the warnings left out.
NOISE_WARNINGS = (
    (r"`isinstance\(treespec, LeafSpec\)` is deprecated", FutureWarning, r"lightning\.pytorch\.utilities\._pytree"),
)
#: Start of the log records left out, and the loggers Lightning's rank-zero messages go through.
NOISE_LOG_PREFIXES = ("💡 Tip: For seamless cloud logging",)
RANK_ZERO_LOGGERS = ("lightning.pytorch.utilities.rank_zero", "lightning.fabric.utilities.rank_zero",
                     "lightning_utilities.core.rank_zero")


class _DropNoise(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        try:
            message = record.getMessage()
        except Exception:  # noqa: BLE001 - a record that does not format is not ours to judge
            return True
        return not message.startswith(NOISE_LOG_PREFIXES)


_DROP_NOISE = _DropNoise()


def _ours(filename: str) -> bool:
    return os.path.realpath(filename).startswith(PACKAGE_DIR + os.sep)


def _one_line_format(format_warning):
    def format(message, category, filename, lineno, line=None):  # noqa: A001 - warnings.formatwarning's signature
        if _ours(filename):
            return f"vggt-ft: warning: {message}\n"
        return format_warning(message, category, filename, lineno, line)

    format.vggt_ft_one_line = True
    return format


def quiet_noise() -> None:
    """Install the filters described in the module docstring (idempotent; warnings still reach a
    ``warnings.catch_warnings(record=True)``, e.g. ``pytest.warns``, unchanged: only their display changes)."""
    for message, category, module in NOISE_WARNINGS:
        warnings.filterwarnings("ignore", message=message, category=category, module=module)
    for name in RANK_ZERO_LOGGERS:
        logger = logging.getLogger(name)
        if _DROP_NOISE not in logger.filters:
            logger.addFilter(_DROP_NOISE)
    if not getattr(warnings.formatwarning, "vggt_ft_one_line", False):
        warnings.formatwarning = _one_line_format(warnings.formatwarning)


# -- where the backbone's weights come from ---------------------------------------------------------------------
#: The ``--ckpt_path`` of the command building the model, while it builds it (set by the CLI).
checkpoint_in_use: contextvars.ContextVar[str | None] = contextvars.ContextVar("checkpoint_in_use", default=None)
CHECKPOINT_ALIASES = ("last", "best", "hpc", "registry")


@contextlib.contextmanager
def weights_from_checkpoint(ckpt_path: object) -> Iterator[None]:
    """While the model is built for a command given ``--ckpt_path`` (``None`` / ``""``: none), backbones say that
    their weights come from it (:func:`describe_weights`): Lightning loads it only after building the model."""
    token = checkpoint_in_use.set(None if ckpt_path in (None, "") else str(ckpt_path))
    try:
        yield
    finally:
        checkpoint_in_use.reset(token)


def describe_weights(weights: str | None) -> str:
    """The backbone's weights, as the line ``vggt-ft backbone: ...`` says them: ``random init``, the weights source,
    or, for a command given ``--ckpt_path``, the checkpoint (whose tensors replace the built ones; a slim checkpoint's
    frozen tensors are the backbone weights' own, hence "built on")."""
    ckpt = checkpoint_in_use.get()
    if ckpt is None:
        return weights or "random init"
    source = f"--ckpt_path {ckpt}" if ckpt in CHECKPOINT_ALIASES or ckpt.startswith("registry") else \
        f"the checkpoint {ckpt}"
    return f"from {source}" + (f", built on {weights}" if weights else "")
