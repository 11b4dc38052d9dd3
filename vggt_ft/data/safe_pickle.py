"""Unpickling restricted to numpy arrays and plain containers (no code execution).

``pickle.load`` (and ``np.load(..., allow_pickle=True)``) import and call whatever globals a file names, so a
downloaded dataset file can run arbitrary code. The TAP-Vid pickles and Kubric's ``<seq>.npy`` annotations only
need numpy arrays, dtypes, numpy scalars and builtin containers (dicts, lists, tuples, bytes, str, numbers are
pickle opcodes, not globals), so :class:`SafeUnpickler` resolves a fixed allow-list of globals and refuses
everything else with :class:`pickle.UnpicklingError`.

- :func:`safe_load_pickle` ``(path_or_file)``: any pickle built from the allowed objects.
- :func:`safe_load_npy_pickle` ``(path)``: a ``.npy`` file, either a plain array (returned as ``np.ndarray``) or a
  0-d object array holding a dict (what ``np.save(path, some_dict)`` writes; the dict is returned).
"""

from __future__ import annotations

import _codecs
import os
import pickle
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = ["SafeUnpickler", "safe_load_npy_pickle", "safe_load_pickle"]


def _latin1_encode(obj: Any, encoding: str = "utf-8", errors: str = "strict") -> bytes:
    # Protocol-2 pickles store bytes as ``_codecs.encode(str, "latin1")``. Only that use is allowed: other codec
    # names would make the codec registry import ``encodings.<name>`` modules on our behalf.
    if not isinstance(obj, str) or encoding.replace("-", "").replace("_", "").lower() != "latin1":
        raise pickle.UnpicklingError(f"_codecs.encode is only allowed on str with latin1, got {type(obj).__name__}, "
                                     f"{encoding!r}")
    return _codecs.encode(obj, "latin1", errors)


def _numpy_core():
    # numpy >= 2 moved numpy.core to numpy._core (numpy.core remains as a deprecated alias).
    try:
        from numpy import _core as core  # type: ignore[attr-defined]
    except ImportError:  # numpy 1.x
        from numpy import core  # type: ignore[no-redef]
    return core


def _allowed_globals() -> dict[tuple[str, str], Any]:
    core = _numpy_core()
    allowed: dict[tuple[str, str], Any] = {
        ("numpy", "ndarray"): np.ndarray,
        ("numpy", "dtype"): np.dtype,
        ("_codecs", "encode"): _latin1_encode,
    }
    # Protocol <= 2 pickles name the builtins module "__builtin__" (Python 2's name).
    for module in ("builtins", "__builtin__"):
        for obj in (set, frozenset, complex, bytearray, slice):
            allowed[(module, obj.__name__)] = obj
    for prefix in ("numpy.core", "numpy._core"):
        allowed[(f"{prefix}.multiarray", "_reconstruct")] = core.multiarray._reconstruct
        allowed[(f"{prefix}.multiarray", "scalar")] = core.multiarray.scalar
        if hasattr(core.numeric, "_frombuffer"):  # protocol-5 pickles of arrays
            allowed[(f"{prefix}.numeric", "_frombuffer")] = core.numeric._frombuffer
    # Typed dtype classes (``numpy.dtypes.Float32DType``) appear in pickles of dtypes written by numpy >= 1.25.
    dtypes = getattr(np, "dtypes", None)
    if dtypes is not None:
        for name in dir(dtypes):
            obj = getattr(dtypes, name)
            if isinstance(obj, type) and issubclass(obj, np.dtype):
                allowed[("numpy.dtypes", name)] = obj
    return allowed


_ALLOWED = _allowed_globals()


class SafeUnpickler(pickle.Unpickler):
    """A :class:`pickle.Unpickler` whose globals come from a fixed allow-list (numpy arrays, dtypes, scalars).

    ``source`` names the file in error messages.
    """

    def __init__(self, file: IO[bytes], source: str = "<stream>") -> None:
        super().__init__(file)
        self.source = source

    def find_class(self, module: str, name: str) -> Any:
        try:
            return _ALLOWED[(module, name)]
        except KeyError:
            raise pickle.UnpicklingError(
                f"{self.source}: forbidden global '{module}.{name}' in pickle; only numpy arrays, dtypes, scalars "
                "and builtin containers may be unpickled"
            ) from None

    def persistent_load(self, pid: Any) -> Any:
        raise pickle.UnpicklingError(f"{self.source}: persistent ids are not allowed (got {pid!r})")


def safe_load_pickle(path_or_file: str | os.PathLike | IO[bytes]) -> Any:
    """Unpickle a file (path or binary file object) allowing only numpy arrays and builtin containers.

    Raises:
        FileNotFoundError: the path does not exist.
        pickle.UnpicklingError: the pickle names a global outside the allow-list (the file and global are named).
    """
    if isinstance(path_or_file, (str, os.PathLike)):
        path = Path(path_or_file)
        if not path.is_file():
            raise FileNotFoundError(f"pickle file not found: {path}")
        with open(path, "rb") as f:
            return SafeUnpickler(f, source=str(path)).load()
    source = str(getattr(path_or_file, "name", "<stream>"))
    return SafeUnpickler(path_or_file, source=source).load()


def safe_load_npy_pickle(path: str | os.PathLike) -> dict | np.ndarray:
    """Read a ``.npy`` file without ``allow_pickle``'s code execution.

    A plain (non-object) array is returned as it is. An object array must be 0-d and hold a dict (Kubric's
    ``<seq>.npy``: ``np.save`` of ``{"coords": [N, T, 2], "visibility": [N, T], ...}``); its pickled payload is
    read with :class:`SafeUnpickler` and the dict is returned.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not a ``.npy`` file, or an object array that is not a 0-d array holding a dict.
        pickle.UnpicklingError: the payload names a forbidden global.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"npy file not found: {path}")
    with open(path, "rb") as f:
        try:
            version = np.lib.format.read_magic(f)
            # Header parsing is literal-only (no code): shape, fortran order and dtype descriptor.
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
            else:
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
        except ValueError as exc:
            raise ValueError(f"{path}: not a valid .npy file ({exc})") from None
        if not dtype.hasobject:
            f.seek(0)
            return np.load(f, allow_pickle=False)
        if shape != ():
            raise ValueError(f"{path}: object array of shape {shape}; expected a 0-d object array holding a dict")
        payload = SafeUnpickler(f, source=str(path)).load()
    if isinstance(payload, np.ndarray) and payload.shape == () and payload.dtype.hasobject:
        payload = payload.item()
    if not isinstance(payload, dict):
        raise ValueError(f"{path}: the pickled object array holds {type(payload).__name__}; expected a dict")
    return payload
