"""Unpickling restricted to numpy arrays and plain containers (no code execution).

``pickle.load`` (and ``np.load(..., allow_pickle=True)``) import and call whatever globals a file names, so a
downloaded dataset file can run arbitrary code. The TAP-Vid pickles and Kubric's ``<seq>.npy`` annotations only
need numpy arrays, dtypes, numpy scalars and builtin containers (dicts, lists, tuples, bytes, str, numbers are
pickle opcodes, not globals), so :class:`SafeUnpickler` resolves a fixed allow-list of globals and refuses
everything else with :class:`pickle.UnpicklingError`.

An allow-list of names is not enough with numpy: ``dtype.__setstate__`` (called by pickle's BUILD) takes the
dtype's ``flags`` from the file, so an object dtype can be made to claim it holds no objects and raw bytes from the
file are then read as ``PyObject*``. :class:`SafeUnpickler` is therefore the pure-Python unpickler with its BUILD,
REDUCE and NEWOBJ opcodes checked: dtypes are rebuilt from a simple spec with the public constructor (never
``__setstate__``), object and structured dtypes are refused (object only in the ``.npy`` 0-d holder), and array data
must match its dtype and shape. Loading is as fast as the C unpickler for pickles of large arrays (TAP-Vid), several
times slower for pickles of many small objects.

- :func:`safe_load_pickle` ``(path_or_file)``: any pickle built from the allowed objects.
- :func:`safe_load_npy_pickle` ``(path)``: a ``.npy`` file, either a plain array (returned as ``np.ndarray``) or a
  0-d object array holding a dict (what ``np.save(path, some_dict)`` writes; the dict is returned).
"""

from __future__ import annotations

import _codecs
import functools
import math
import os
import pickle
import re
import sys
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


_CORE = _numpy_core()
_np_reconstruct = _CORE.multiarray._reconstruct
_np_scalar = _CORE.multiarray.scalar
_np_frombuffer = getattr(_CORE.numeric, "_frombuffer", None)  # protocol-5 pickles of arrays (numpy >= 1.16)

# dtype specs a pickle may ask ``numpy.dtype`` for (what ``np.dtype.__reduce__`` writes, without byte order):
# bool, signed/unsigned ints, half/single/double floats, single/double complex, fixed-width str/bytes.
# Structured / void ("V...") and object ("O") specs are refused; "O" only where the caller allows object arrays.
_SIMPLE_SPEC = re.compile(r"(?:b1|[iu][1248]|f[248]|c(?:8|16)|[US]\d{1,9})")
_OBJECT_SPEC = re.compile(r"O[48]?")
_NATIVE_ORDER = "<" if sys.byteorder == "little" else ">"


def _typed_dtype_classes() -> dict[str, type]:
    # ``numpy.dtypes.Float32DType`` & co. (numpy >= 1.25): allowed as values (a pickled dtype class) for the simple
    # kinds only, never ObjectDType / VoidDType / StringDType / datetimes. Pickles of dtype *instances* name
    # ``numpy.dtype``, not these.
    out: dict[str, type] = {}
    dtypes = getattr(np, "dtypes", None)
    for name in dir(dtypes) if dtypes is not None else ():
        cls = getattr(dtypes, name)
        if not (isinstance(cls, type) and issubclass(cls, np.dtype)):
            continue
        try:
            ref = np.dtype(cls.type)
        except Exception:  # noqa: BLE001 - a class without a plain scalar type is simply not allowed
            continue
        if type(ref) is cls and _SIMPLE_SPEC.fullmatch(ref.str[1:]):
            out[name] = cls
    return out


_TYPED_DTYPES = _typed_dtype_classes()
_ALLOWED_DTYPE_TYPES = frozenset(type(np.dtype(s)) for s in ("?", "i1", "i2", "i4", "i8", "u1", "u2", "u4", "u8",
                                                             "f2", "f4", "f8", "c8", "c16", "U1", "S1"))
_OBJECT_DTYPE_TYPE = type(np.dtype("O"))
# Builtin types a pickle may name and call (sets, complex, empty bytes via REDUCE/NEWOBJ in protocols <= 3).
_BUILTIN_TYPES: tuple[type, ...] = (set, frozenset, complex, bytes, bytearray, slice)


class _Memo(dict):
    """The unpickler's memo, remembering under which keys each dtype was stored (BUILD may swap a dtype's byte order
    by replacing it, where the normal BUILD mutates it in place; the memo must then hand out the swapped one)."""

    def __init__(self) -> None:
        super().__init__()
        self.dtype_keys: dict[int, list[Any]] = {}

    def __setitem__(self, key: Any, value: Any) -> None:
        super().__setitem__(key, value)
        if isinstance(value, np.dtype):
            self.dtype_keys.setdefault(id(value), []).append(key)


@functools.lru_cache(maxsize=256)
def _reference_flags(dtype_str: str) -> int:
    return np.dtype(dtype_str).flags


def _dtype_has_object(dtype: np.dtype) -> bool:
    """Whether ``dtype`` holds Python objects anywhere, found by walking kind, fields and subdtype (not ``hasobject``,
    whose flags a pickle can forge)."""
    if dtype.kind == "O":
        return True
    if dtype.subdtype is not None and _dtype_has_object(dtype.subdtype[0]):
        return True
    if dtype.fields is not None:
        return any(_dtype_has_object(field[0]) for field in dtype.fields.values())
    return False


class SafeUnpickler(pickle._Unpickler):  # type: ignore[name-defined,misc]
    """The pure-Python :class:`pickle._Unpickler` with a fixed allow-list of globals (numpy arrays, dtypes, scalars)
    and checked opcodes, so that a crafted file can neither run code nor corrupt memory.

    - Globals come from a fixed allow-list; ``numpy.dtype``, ``_reconstruct``, ``scalar`` and ``_frombuffer`` are
      wrappers that validate their arguments. REDUCE / NEWOBJ may only call those wrappers and the builtin
      container types.
    - ``numpy.dtype(spec)`` builds a fresh dtype from a simple spec only (bool, ints, f2/f4/f8, c8/c16, ``U<n>``,
      ``S<n>``); structured/void and object specs are refused, object only with ``allow_object`` (the 0-d object
      holder of ``np.save(path, dict)``).
    - BUILD on a dtype never calls ``dtype.__setstate__`` (its ``flags`` field would let a pickle claim an object
      dtype holds no objects, after which raw bytes get read as ``PyObject*``): the state's shape is validated and
      only its byte order is used.
    - BUILD on an array is allowed once, on an array made by ``_reconstruct``, with a state whose dtype passes the
      same allow-list and whose data matches the shape: bytes for plain dtypes, a list of exactly ``size`` Python
      objects for an object dtype.
    - ``scalar`` and ``_frombuffer`` refuse any dtype holding objects.

    ``source`` names the file in error messages.
    """

    dispatch = dict(pickle._Unpickler.dispatch)  # type: ignore[attr-defined]

    def __init__(self, file: IO[bytes], source: str = "<stream>", allow_object: bool = False) -> None:
        super().__init__(file)
        self.source = source
        self.allow_object = allow_object
        self.memo = _Memo()
        self._unbuilt_arrays: dict[int, np.ndarray] = {}  # made by _reconstruct, BUILD not yet applied
        # Bound once: REDUCE checks callables by identity.
        dtype_fn = self._dtype
        wrappers = {
            "_reconstruct": self._reconstruct,
            "scalar": self._scalar,
            "_frombuffer": self._frombuffer,
        }
        allowed: dict[tuple[str, str], Any] = {
            ("numpy", "ndarray"): np.ndarray,  # only as _reconstruct's first argument: REDUCE may not call it
            ("numpy", "dtype"): dtype_fn,
            ("_codecs", "encode"): _latin1_encode,
        }
        # Protocol <= 2 pickles name the builtins module "__builtin__" (Python 2's name).
        for module in ("builtins", "__builtin__"):
            for obj in _BUILTIN_TYPES:
                allowed[(module, obj.__name__)] = obj
        for prefix in ("numpy.core", "numpy._core"):
            allowed[(f"{prefix}.multiarray", "_reconstruct")] = wrappers["_reconstruct"]
            allowed[(f"{prefix}.multiarray", "scalar")] = wrappers["scalar"]
            if _np_frombuffer is not None:
                allowed[(f"{prefix}.numeric", "_frombuffer")] = wrappers["_frombuffer"]
        for name, cls in _TYPED_DTYPES.items():
            allowed[("numpy.dtypes", name)] = cls
        self._allowed = allowed
        self._callables = {id(fn): fn for fn in (dtype_fn, _latin1_encode, *wrappers.values(), *_BUILTIN_TYPES)}

    # -- globals ---------------------------------------------------------------------------------------------------

    def _refuse(self, what: str) -> pickle.UnpicklingError:
        return pickle.UnpicklingError(f"{self.source}: {what}")

    def find_class(self, module: str, name: str) -> Any:
        try:
            return self._allowed[(module, name)]
        except KeyError:
            raise self._refuse(
                f"forbidden global '{module}.{name}' in pickle; only numpy arrays, dtypes, scalars and builtin "
                "containers may be unpickled"
            ) from None

    def persistent_load(self, pid: Any) -> Any:
        raise self._refuse(f"persistent ids are not allowed (got {pid!r})")

    def _check_dtype(self, dtype: Any, where: str, allow_object: bool) -> np.dtype:
        """``dtype`` must be a dtype instance of an allowed simple kind (or plain object dtype, where allowed) whose
        flags are those numpy gives that kind (a dtype with forged flags is refused)."""
        if not isinstance(dtype, np.dtype):
            raise self._refuse(f"{where}: expected a numpy dtype, got {type(dtype).__name__}")
        if _dtype_has_object(dtype):
            if not (allow_object and type(dtype) is _OBJECT_DTYPE_TYPE and dtype.fields is None
                    and dtype.subdtype is None):
                raise self._refuse(f"{where}: dtype {dtype!r} holds Python objects, which is not allowed here")
        elif (type(dtype) not in _ALLOWED_DTYPE_TYPES or dtype.fields is not None or dtype.subdtype is not None
              or not _SIMPLE_SPEC.fullmatch(dtype.str[1:])):
            raise self._refuse(f"{where}: dtype {dtype!r} is not an allowed simple dtype")
        if dtype.flags != _reference_flags(dtype.str):
            raise self._refuse(f"{where}: dtype {dtype!r} has forged flags {dtype.flags}")
        return dtype

    def _dtype(self, spec: Any, align: Any = False, copy: Any = False) -> np.dtype:
        """``numpy.dtype`` as a pickle may call it: a fresh dtype built by the public constructor from a simple spec."""
        if not isinstance(spec, str) or not isinstance(align, bool) or not isinstance(copy, bool):
            raise self._refuse(f"numpy.dtype{(spec, align, copy)!r}: only a spec string and two bools are allowed")
        if not (_SIMPLE_SPEC.fullmatch(spec) or (self.allow_object and _OBJECT_SPEC.fullmatch(spec))):
            kind = "structured/void" if spec.startswith("V") else "object" if spec.startswith("O") else "unsupported"
            raise self._refuse(f"{kind} dtype spec {spec!r} is not allowed (only bool, ints, f2/f4/f8, c8/c16, U<n>, "
                               "S<n>)")
        try:
            return np.dtype(spec, align=False, copy=True)
        except (TypeError, ValueError) as exc:
            raise self._refuse(f"invalid dtype spec {spec!r} ({exc})") from None

    # -- array and scalar constructors ------------------------------------------------------------------------------

    @staticmethod
    def _is_shape(shape: Any) -> bool:
        return isinstance(shape, tuple) and all(type(n) is int and n >= 0 for n in shape)

    def _reconstruct(self, subtype: Any, shape: Any, typecode: Any) -> np.ndarray:
        if subtype is not np.ndarray or not self._is_shape(shape):
            raise self._refuse(f"_reconstruct{(subtype, shape, typecode)!r}: only (numpy.ndarray, shape, typecode)")
        if isinstance(typecode, np.dtype):
            self._check_dtype(typecode, "_reconstruct", allow_object=False)
        elif type(typecode) not in (bytes, str) or typecode not in (b"b", "b"):
            # b"b" is what ndarray.__reduce__ writes; BUILD then sets the real dtype.
            raise self._refuse(f"_reconstruct typecode {typecode!r} is not allowed")
        arr = _np_reconstruct(np.ndarray, shape, typecode)
        self._unbuilt_arrays[id(arr)] = arr
        return arr

    def _scalar(self, dtype: Any, obj: Any = None) -> Any:
        self._check_dtype(dtype, "numpy scalar", allow_object=False)
        if not isinstance(obj, (bytes, str)):
            raise self._refuse(f"numpy scalar of {dtype!r}: expected bytes, got {type(obj).__name__}")
        if len(obj) != dtype.itemsize:
            raise self._refuse(f"numpy scalar of {dtype!r}: {len(obj)} bytes for an item of {dtype.itemsize}")
        return _np_scalar(dtype, obj)

    def _frombuffer(self, buf: Any, dtype: Any, shape: Any, order: Any, axis_order: Any = None) -> np.ndarray:
        self._check_dtype(dtype, "_frombuffer", allow_object=False)
        if not isinstance(buf, (bytes, bytearray)):
            raise self._refuse(f"_frombuffer: expected bytes or bytearray, got {type(buf).__name__}")
        if not self._is_shape(shape) or type(order) is not str or order not in ("C", "F", "A", "K") or not (
                axis_order is None or self._is_shape(axis_order)):
            raise self._refuse(f"_frombuffer: bad shape/order {(shape, order, axis_order)!r}")
        if len(buf) != math.prod(shape) * dtype.itemsize:
            raise self._refuse(f"_frombuffer: {len(buf)} bytes for shape {shape} of {dtype!r}")
        try:
            return _np_frombuffer(buf, dtype, shape, order, axis_order)
        except (TypeError, ValueError) as exc:
            raise self._refuse(f"_frombuffer: {exc}") from None

    # -- opcodes ----------------------------------------------------------------------------------------------------

    def _load_build(self) -> None:
        inst = self.stack[-2]
        state = self.stack[-1]
        if isinstance(inst, np.dtype):
            self.stack.pop()
            self._build_dtype(inst, state)
        elif type(inst) is np.ndarray:
            self._check_array_state(inst, state)
            pickle._Unpickler.load_build(self)  # type: ignore[attr-defined]  # the normal BUILD: __setstate__
        else:
            raise self._refuse(f"BUILD on {type(inst).__name__} is not allowed (only numpy dtypes and arrays)")

    dispatch[pickle.BUILD[0]] = _load_build

    def _build_dtype(self, dtype: np.dtype, state: Any) -> None:
        # numpy's state: (version 3, byteorder, subdescr, names, fields, elsize, alignment, flags[, metadata]).
        # Only the byte order is used; the rest must agree with the dtype the spec built (flags are ignored: they
        # are derived from the kind, and trusting them is what made objects readable from raw bytes).
        ok = isinstance(state, tuple) and (
            type(state[0]) is int if state else False) and (
            (len(state) == 8 and state[0] == 3) or (len(state) == 9 and state[0] == 4 and state[8] is None))
        if ok:
            _, order, subdescr, names, fields, elsize, alignment, flags = state[:8]
            flexible = dtype.kind in "SU"
            ok = (type(order) is str and order in ("<", ">", "|", "=")
                  and subdescr is None and names is None and fields is None
                  and type(elsize) is int and type(alignment) is int and type(flags) is int
                  and elsize in ((dtype.itemsize,) if flexible else (-1, dtype.itemsize))
                  and alignment in ((dtype.alignment,) if flexible else (-1, dtype.alignment)))
        if not ok:
            raise self._refuse(f"dtype {dtype!r}: unexpected dtype state {state!r}")
        if order in ("<", ">") and order != _NATIVE_ORDER and dtype.byteorder != "|" and dtype.itemsize > 1:
            swapped = dtype.newbyteorder(order)
            self.stack[-1] = swapped
            # The memo holds the dtype from before BUILD (normal BUILD mutates it in place): later memo gets must
            # see the swapped one.
            for key in self.memo.dtype_keys.pop(id(dtype), ()):
                if self.memo.get(key) is dtype:
                    self.memo[key] = swapped

    def _check_array_state(self, arr: np.ndarray, state: Any) -> None:
        # numpy's state: ([version,] shape, dtype, is_fortran, data).
        if self._unbuilt_arrays.pop(id(arr), None) is not arr:
            raise self._refuse("BUILD on an array not freshly made by _reconstruct (or built twice) is not allowed")
        if not (isinstance(state, tuple) and len(state) in (4, 5)) or (len(state) == 5 and type(state[0]) is not int):
            raise self._refuse(f"unexpected ndarray state of type {type(state).__name__}")
        shape, dtype, fortran, data = state[-4:]
        if not self._is_shape(shape) or not isinstance(fortran, (bool, int)):
            raise self._refuse(f"ndarray state: bad shape/order {(shape, fortran)!r}")
        self._check_dtype(dtype, "ndarray", allow_object=self.allow_object)
        size = math.prod(shape)
        if _dtype_has_object(dtype):
            # numpy copies ``size`` items out of the list without a bounds check: length must match exactly.
            if type(data) is not list or len(data) != size:
                raise self._refuse(f"ndarray of {dtype!r} with shape {shape}: expected a list of {size} objects, "
                                   f"got {type(data).__name__}")
        else:
            if not isinstance(data, (bytes, bytearray, str)) or len(data) != size * dtype.itemsize:
                got = f"{len(data)} bytes" if isinstance(data, (bytes, bytearray, str)) else type(data).__name__
                raise self._refuse(f"ndarray of {dtype!r} with shape {shape}: expected {size * dtype.itemsize} "
                                   f"bytes, got {got}")

    def _check_callable(self, func: Any, opcode: str) -> None:
        if self._callables.get(id(func)) is not func:
            raise self._refuse(f"{opcode} may not call {func!r}")

    def _load_reduce(self) -> None:
        self._check_callable(self.stack[-2], "REDUCE")
        pickle._Unpickler.load_reduce(self)  # type: ignore[attr-defined]

    def _load_newobj(self) -> None:
        cls = self.stack[-2]
        if not any(cls is t for t in _BUILTIN_TYPES):
            raise self._refuse(f"NEWOBJ may not call {cls!r}")
        pickle._Unpickler.load_newobj(self)  # type: ignore[attr-defined]

    def _load_newobj_ex(self) -> None:
        cls = self.stack[-3]
        if not any(cls is t for t in _BUILTIN_TYPES):
            raise self._refuse(f"NEWOBJ_EX may not call {cls!r}")
        pickle._Unpickler.load_newobj_ex(self)  # type: ignore[attr-defined]

    dispatch[pickle.REDUCE[0]] = _load_reduce
    dispatch[pickle.NEWOBJ[0]] = _load_newobj
    dispatch[pickle.NEWOBJ_EX[0]] = _load_newobj_ex


def safe_load_pickle(path_or_file: str | os.PathLike | IO[bytes]) -> Any:
    """Unpickle a file (path or binary file object) allowing only numpy arrays and builtin containers.

    Raises:
        FileNotFoundError: the path does not exist.
        pickle.UnpicklingError: the pickle names a global outside the allow-list (the file and global are named),
            asks for a structured/void or object dtype, or is otherwise malformed (forged dtype state, mismatched
            array data, a call or BUILD outside what numpy pickles contain).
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
        pickle.UnpicklingError: the payload names a forbidden global or is malformed (forged dtype state, raw bytes
            for an object array, ...).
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
        if not _dtype_has_object(dtype):
            f.seek(0)
            return np.load(f, allow_pickle=False)
        if shape != ():
            raise ValueError(f"{path}: object array of shape {shape}; expected a 0-d object array holding a dict")
        if dtype != np.dtype("O") or dtype.fields is not None:
            raise ValueError(f"{path}: header dtype {dtype!r}; expected a 0-d plain object array holding a dict")
        # Only here may the payload hold object arrays (the 0-d holder itself): see SafeUnpickler.
        payload = SafeUnpickler(f, source=str(path), allow_object=True).load()
    if isinstance(payload, np.ndarray) and payload.shape == () and payload.dtype == np.dtype("O"):
        payload = payload.item()
    if not isinstance(payload, dict):
        raise ValueError(f"{path}: the pickled object array holds {type(payload).__name__}; expected a dict")
    return payload
