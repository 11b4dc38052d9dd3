"""The toolkit's own error types: one base, so the CLI tells a user's mistake from a bug with one ``except``.

A :class:`VggtFtError` is what a user should read: it names the file, field or shape that is wrong and what was
expected, and the CLI prints it as one line (exit status 2). Anything else that escapes is a bug in vggt-ft and
keeps its traceback. Code that reads a user's file or value through a library (OpenCV, numpy, YAML, JSON, ...)
catches that library's errors there, where the file is known, and raises an :class:`InputError` naming it.
"""

from __future__ import annotations


class VggtFtError(Exception):
    """Base of every error vggt-ft raises on purpose for a user to read."""


class InputError(VggtFtError, ValueError):
    """A file or value from the user (or from a stranger: a checkpoint, a dataset, a cache) that cannot be used.

    A ``ValueError`` too, so code that catches those (and older callers) keeps working.
    """


class OutputError(VggtFtError, OSError):
    """An output that cannot be written (disk full, permissions, or it would overwrite an input)."""


def first_line(err: BaseException) -> str:
    """A library error's first line (its message, else its type's name), for a one-line report."""
    text = str(err).strip().splitlines()
    return text[0] if text else type(err).__name__
