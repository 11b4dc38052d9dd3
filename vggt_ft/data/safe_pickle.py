"""Unpickling restricted to numpy arrays and plain containers (no code execution, no crash, one error type).

``pickle.load`` (and ``np.load(..., allow_pickle=True)``) import and call whatever globals a file names, so a
downloaded dataset file can run arbitrary code. The TAP-Vid pickles and Kubric's ``<seq>.npy`` annotations only
need numpy arrays, dtypes, numpy scalars and builtin containers (dicts, lists, tuples, bytes, str, numbers are
pickle opcodes, not globals), so :class:`SafeUnpickler` resolves a fixed allow-list of globals and refuses
everything else.

An allow-list of names is not enough. Threats, and what answers each:

- *Calling an allowed name with hostile arguments.* ``numpy.ndarray((), dtype('O'), buffer=b'AAAAAAAA')`` makes
  an object array whose item pointer comes from the file. Every opcode that calls or constructs (REDUCE, NEWOBJ,
  NEWOBJ_EX, INST, OBJ) goes through one check: only validating wrappers of the numpy constructors and a few
  builtin types (whose arguments are checked too) may be called; ``numpy.ndarray`` is only ever a value.
- *Forged numpy state.* ``dtype.__setstate__`` (pickle's BUILD) takes the dtype's ``flags`` from the file, so an
  object dtype can claim it holds no objects and raw bytes from the file are read as ``PyObject*``. BUILD on a
  dtype never calls ``__setstate__``: dtypes are rebuilt from a simple spec with the public constructor, object and
  structured dtypes are refused, and array data must match dtype and shape. Object dtypes are never built from a
  buffer: the only object array allowed is the ``.npy`` 0-d holder, from a one-item list.
- *Side doors of the pure-Python unpickler.* EXT1/2/4 hand out objects from ``copyreg``'s extension cache without
  asking ``find_class``; APPEND(S) / SETITEM(S) / ADDITEMS call ``append`` / ``extend`` / ``__setitem__`` / ``add``
  on whatever object is on the stack; persistent ids and out-of-band buffers reach outside the file. EXT*,
  buffers and persistent ids are refused, and the container opcodes only act on real ``list`` / ``dict`` / ``set``
  objects.
- *Crashing the interpreter without numpy.* Hashing a tuple nested a million deep overflows the C stack (tuple hash
  has no recursion guard), and colliding keys make dict inserts quadratic: dict keys and set members are plain
  scalars and strings, or a bounded number of small tuples / frozensets / complex numbers.
- *Resource exhaustion.* A length field may ask for 10**12 bytes (and file objects allocate what ``read(n)`` asks
  for before reading): no read asks for more bytes than the file or frame holds, a ``.npy`` header promising more
  data than the file holds is refused, ``_reconstruct`` may only make empty arrays, numbers written as text and memo
  indices are bounded, and the data a pickle builds by calls (copies of one memoised buffer, say) is bounded by a
  multiple of the bytes read so far.

Every refusal and every malformed-pickle error (truncation, stack underflow, bad memo index, wrong argument types,
nesting, memory, decoding) surfaces as :class:`pickle.UnpicklingError` whose message starts with the file path, says
what is wrong and roughly where, and which carries no ``__context__`` (nothing upstream digs out a bare
``KeyError``); a bad ``.npy`` header is a ``ValueError``, named the same way. Loading is as fast as the C unpickler
for pickles of large arrays (TAP-Vid), about ten times slower for pickles of many small objects.

- :func:`safe_load_pickle` ``(path_or_file)``: any pickle built from the allowed objects.
- :func:`safe_load_npy_pickle` ``(path)``: a ``.npy`` file, either a plain array (returned as ``np.ndarray``) or a
  0-d object array holding a dict (what ``np.save(path, some_dict)`` writes; the dict is returned).
"""

from __future__ import annotations

import _codecs
import functools
import io
import math
import os
import pickle
import pickletools
import re
import struct
import sys
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = ["SafeUnpickler", "safe_load_npy_pickle", "safe_load_pickle"]


class _Refused(pickle.UnpicklingError):
    """A refusal raised by our checks; ``what`` is the message without the file name. Only :meth:`SafeUnpickler.load`
    sees it: what leaves ``load`` is a plain :class:`pickle.UnpicklingError`."""

    def __init__(self, what: str, source: str | None = None) -> None:
        super().__init__(what if source is None else f"{source}: {what}")
        self.what = what


class _Done(Exception):
    """STOP: carries the unpickled value out of the opcode loop."""

    def __init__(self, value: Any) -> None:
        super().__init__()
        self.value = value


def _brief(obj: Any, depth: int = 0) -> str:
    """A short description of an untrusted object for an error message. ``repr`` is not safe here: a pickle can
    build a list of a million references to a megabyte string, or an int too long for ``str``."""
    t = type(obj)
    try:
        if t in (str, bytes, bytearray):
            return repr(obj[:60]) + (f"... ({len(obj)} long)" if len(obj) > 60 else "")
        if t is int:
            return repr(obj) if obj.bit_length() <= 128 else f"<int of {obj.bit_length()} bits>"
        if t in (float, bool, complex) or obj is None:
            return repr(obj)
        if t in (tuple, list):
            if depth >= 2:
                return f"<{t.__name__} of {len(obj)}>"
            inner = ", ".join(_brief(x, depth + 1) for x in obj[:4]) + (", ..." if len(obj) > 4 else "")
            return f"({inner}{',' if len(obj) == 1 else ''})" if t is tuple else f"[{inner}]"
        if t in (dict, set, frozenset):
            return f"<{t.__name__} of {len(obj)}>"
        if isinstance(obj, np.ndarray):
            return f"<array of shape {_brief(obj.shape, depth + 1)}, dtype {obj.dtype.str}>"
        if isinstance(obj, np.dtype):
            return f"dtype({obj.str!r})"
        if isinstance(obj, type):
            return f"{obj.__module__}.{obj.__qualname__}"
        if isinstance(obj, np.generic):
            return f"<numpy {t.__name__}>"
        if callable(obj):
            return f"<callable {getattr(obj, '__qualname__', t.__name__)}>"
    except Exception:  # noqa: BLE001 - describing must never fail
        pass
    return f"<{t.__name__}>"


def _latin1_encode(obj: Any, encoding: Any = "utf-8", errors: Any = "strict") -> bytes:
    # Protocol <= 2 pickles store bytes as ``_codecs.encode(str, "latin1")``. Only that use is allowed: other codec
    # or error-handler names would make the codec registry import ``encodings.<name>`` modules on our behalf.
    if type(obj) is not str or not _is_latin1_name(encoding) or type(errors) is not str or errors != "strict":
        raise _Refused(f"_codecs.encode is only allowed on str with latin1, got ({type(obj).__name__}, "
                       f"{_brief(encoding)}, {_brief(errors)})")
    return _codecs.encode(obj, "latin1", "strict")


def _is_latin1_name(encoding: Any) -> bool:
    return (type(encoding) is str and len(encoding) < 16
            and encoding.replace("-", "").replace("_", "").lower() == "latin1")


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
_MAX_DIMS = 64  # numpy 2's NPY_MAXDIMS; numpy refuses more anyway, but only after we would have multiplied them


def _typed_dtype_classes() -> dict[str, type]:
    # ``numpy.dtypes.Float32DType`` & co. (numpy >= 1.25): allowed as values (a pickled dtype class) for the simple
    # kinds only, never ObjectDType / VoidDType / StringDType / datetimes. Pickles of dtype *instances* name
    # ``numpy.dtype``, not these. They are never callable from a pickle.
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
# Builtin types a pickle may name and call (sets, complex, empty bytes via REDUCE/NEWOBJ in protocols <= 3), each
# with its arguments checked by ``SafeUnpickler._check_builtin_args``.
_BUILTIN_TYPES: tuple[type, ...] = (set, frozenset, complex, bytes, bytearray, slice)

# Dict keys / set members whose hash is O(1) after the first use and cannot be made to collide in bulk: strings
# (randomised hashes), floats and numpy's fixed-width numbers (a handful of values per hash at most). Python ints
# hash to themselves modulo 2**61 - 1, so only ints below that are distinct by hash.
_FLAT_KEY_TYPES = frozenset({str, bytes, bool, float, type(None), np.str_, np.bytes_, np.bool_, np.float16,
                             np.float32, np.float64, np.int8, np.int16, np.int32, np.int64, np.uint8, np.uint16,
                             np.uint32, np.uint64})
_INT_HASH_MODULUS = (1 << 61) - 1
# Other hashable keys (tuples, frozensets, complex, long ints, dtypes) can collide at will or hash slowly: a pickle
# may use a few of them (real datasets use none), each tuple of a bounded size counted with repeats, which bounds
# hash recursion and the cost of an exponential DAG of tuples.
_MAX_STRUCTURED_KEYS = 1024
_MAX_KEY_TUPLE_NODES = 256
# Ints: about Python's default int_max_str_digits (4300) for decimal text, also where a process lifted that limit
# (parsing is quadratic), and 8192 bits for binary LONG4 (so their hash and repr stay cheap). Memo indices fit 32
# bits, as LONG_BINPUT writes them.
_MAX_INT_TEXT = 4400
_MAX_LONG_BYTES = 1024
_MAX_MEMO_INDEX = 1 << 32
# Data a pickle builds by calls (encoded strings, copied buffers, array contents, set members) may be at most this
# multiple of the bytes read so far, plus a constant: any real pickle's data comes from its bytes roughly once, a
# hostile one could otherwise copy one memoised megabyte a million times.
_WORK_PER_BYTE = 4
_WORK_SLACK = 16 << 20
# A read of up to this many bytes cannot allocate much; a longer one is first checked against what is left.
_READ_CHUNK = 1 << 20

_OPCODE_NAMES = {ord(op.code): op.name for op in pickletools.opcodes}


class _Position:
    """Where a load is in its file, and how much is left: for error messages, for refusing a length field larger
    than the rest of the file before anything is allocated, and for the work budget."""

    def __init__(self, file: IO[bytes]) -> None:
        self._tell = getattr(file, "tell", None)
        self.counted = 0  # bytes read by length-prefixed opcodes, where the file cannot tell its position
        self.start: int | None = None
        self.size: int | None = None
        try:
            start = file.tell()
            end = file.seek(0, os.SEEK_END)
            file.seek(start)
        except (AttributeError, OSError, ValueError, TypeError):
            return
        if type(start) is int and type(end) is int and end >= start:
            self.start, self.size = start, end - start

    def consumed(self) -> int:
        if self.start is not None:
            try:
                return self._tell() - self.start
            except (OSError, ValueError, TypeError):
                pass
        return self.counted

    def left(self) -> int | None:
        return None if self.size is None else self.size - self.consumed()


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


def _is_shape(shape: Any) -> bool:
    return (type(shape) is tuple and len(shape) <= _MAX_DIMS
            and all(type(n) is int and 0 <= n < (1 << 63) for n in shape))


class SafeUnpickler(pickle._Unpickler):  # type: ignore[name-defined,misc]
    """The pure-Python :class:`pickle._Unpickler` with a fixed allow-list of globals (numpy arrays, dtypes, scalars)
    and checked opcodes, so that a crafted file can neither run code, corrupt memory nor crash the interpreter.

    - Globals come from a fixed allow-list; ``numpy.dtype``, ``_reconstruct``, ``scalar`` and ``_frombuffer`` are
      wrappers that validate their arguments. REDUCE, NEWOBJ, NEWOBJ_EX, INST and OBJ may only call those wrappers
      and the builtin types ``set``, ``frozenset``, ``complex``, ``bytes``, ``bytearray``, ``slice`` with plain
      arguments (no ``bytes(10**12)``, no codec lookups); ``numpy.ndarray`` may only be passed to ``_reconstruct``.
    - ``numpy.dtype(spec)`` builds a fresh dtype from a simple spec only (bool, ints, f2/f4/f8, c8/c16, ``U<n>``,
      ``S<n>``); structured/void and object specs are refused, object only with ``allow_object`` (the 0-d object
      holder of ``np.save(path, dict)``).
    - BUILD on a dtype never calls ``dtype.__setstate__`` (its ``flags`` field would let a pickle claim an object
      dtype holds no objects, after which raw bytes get read as ``PyObject*``): the state's shape is validated and
      only its byte order is used.
    - BUILD on an array is allowed once, on an (empty) array made by ``_reconstruct``, with a state whose dtype passes
      the same allow-list and whose data matches the shape: bytes for plain dtypes; for an object dtype (only with
      ``allow_object``, at most one per load) a 0-d shape and a list of one object.
    - ``scalar`` and ``_frombuffer`` refuse any dtype holding objects.
    - EXT1/2/4, persistent ids and out-of-band buffers are refused; APPEND(S), SETITEM(S) and ADDITEMS only act on
      real lists, dicts and sets; dict keys and set members are checked (see the module docstring).
    - :meth:`load` raises only :class:`pickle.UnpicklingError`, its message starting with ``source`` (the file
      named in error messages), with no ``__context__``.

    ``object_arrays`` counts the object arrays built (0 or 1).
    """

    dispatch = dict(pickle._Unpickler.dispatch)  # type: ignore[attr-defined]

    def __init__(self, file: IO[bytes], source: str = "<stream>", allow_object: bool = False) -> None:
        super().__init__(file)
        self._file = file
        self.source = source
        self.allow_object = allow_object
        self.memo = _Memo()
        self.object_arrays = 0
        self._unbuilt_arrays: dict[int, np.ndarray] = {}  # made by _reconstruct, BUILD not yet applied
        self._structured_keys = 0
        self._work = 0
        self._position: _Position | None = None
        self._opcode = -1
        # Bound once: calls are checked by identity.
        dtype_fn = self._dtype
        wrappers = {
            "_reconstruct": self._reconstruct,
            "scalar": self._scalar,
            "_frombuffer": self._frombuffer,
        }
        allowed: dict[tuple[str, str], Any] = {
            ("numpy", "ndarray"): np.ndarray,  # only as _reconstruct's first argument: nothing may call it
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

    # -- loading and error reporting --------------------------------------------------------------------------------

    def load(self) -> Any:
        """Unpickle one object; any failure is a :class:`pickle.UnpicklingError` naming ``source``."""
        try:
            return self._load()
        except Exception as exc:  # noqa: BLE001 - every failure becomes one error type, raised below
            try:
                message = self._error_message(exc)
            except Exception:  # noqa: BLE001 - describing the error must not become the error
                message = f"{self.source}: malformed pickle ({type(exc).__name__})"
            self.stack, self.metastack = [], []  # drop what a hostile pickle built before the error
        # Raised outside the handler: no __context__ for anyone to dig a bare KeyError out of.
        raise pickle.UnpicklingError(message) from None

    def _load(self) -> Any:
        self._position = _Position(self._file)
        self._unframer = pickle._Unframer(self._file_read, self._file_readline)  # type: ignore[attr-defined]
        self.read = self._unframer.read
        self.readinto = self._unframer.readinto
        self.readline = self._unframer.readline
        self.metastack = []
        self.stack = []
        self.append = self.stack.append
        self.proto = 0
        read = self.read
        dispatch = self.dispatch
        try:
            while True:
                key = read(1)
                if not key:
                    raise _Refused("truncated pickle: the data ends before its STOP opcode")
                self._opcode = key[0]
                dispatch[key[0]](self)
        except _Done as done:
            return done.value

    def _error_message(self, exc: BaseException) -> str:
        if isinstance(exc, _Refused):
            what = exc.what
        else:
            try:
                msg = str(exc)[:200]
            except Exception:  # noqa: BLE001
                msg = ""
            detail = f"{type(exc).__name__}: {msg}" if msg else type(exc).__name__
            if isinstance(exc, pickle.UnpicklingError):  # the pure unpickler's own checks (memo, frames, ...)
                what = f"malformed pickle: {msg or 'unpickling error'}"
            elif isinstance(exc, RecursionError):
                what = f"malformed pickle: nested too deeply ({detail})"
            elif isinstance(exc, MemoryError):
                what = f"malformed pickle: ran out of memory ({detail})"
            elif isinstance(exc, struct.error):  # a fixed-size argument cut short
                what = f"truncated or malformed pickle ({detail})"
            elif isinstance(exc, IndexError):
                what = f"malformed pickle: stack or mark underflow ({detail})"
            else:
                what = f"malformed pickle ({detail})"
        return f"{self.source}: {what}{self._where()}"

    def _where(self) -> str:
        if self._position is None:
            return ""
        pos = self._position.consumed() - self._frame_left()
        name = _OPCODE_NAMES.get(self._opcode, f"unknown opcode 0x{self._opcode:02x}") if self._opcode >= 0 else ""
        return f" (near pickle byte {pos}{', opcode ' + name if name else ''})"

    def _frame_left(self) -> int:
        frame = getattr(getattr(self, "_unframer", None), "current_frame", None)
        if frame is None:
            return 0
        with frame.getbuffer() as view:
            return view.nbytes - frame.tell()

    def _read_exactly(self, n: int, opcode: str) -> bytes:
        """``n`` bytes, ``n`` from the file: refused if the rest of the frame or file is shorter, before anything
        is allocated (the pure unpickler asks the file for ``n`` bytes, and file objects allocate that up front)."""
        if n < 0:
            raise self._refuse(f"{opcode} with negative length {n}")
        if n > _READ_CHUNK:
            left = self._frame_left() or (self._position.left() if self._position is not None else None)
            if left is not None and n > left:
                raise _Refused(f"truncated pickle: {opcode} wants {n} bytes, {left} left")
            if left is None:  # a stream that cannot tell: read in chunks, so memory grows only with real data
                parts, got = [], 0
                while got < n:
                    part = self.read(min(_READ_CHUNK, n - got))
                    if not part:
                        break
                    parts.append(part)
                    got += len(part)
                data = b"".join(parts)
            else:
                data = self.read(n)
        else:
            data = self.read(n)
        if len(data) != n:
            raise _Refused(f"truncated pickle: {opcode} wants {n} bytes, {len(data)} left")
        if self._position is not None:
            self._position.counted += n
        return data

    def _refuse(self, what: str) -> _Refused:
        return _Refused(what, self.source)

    def _charge(self, n: int, what: str) -> None:
        self._work += n
        read = self._position.consumed() if self._position is not None else 0
        if self._work > _WORK_PER_BYTE * read + _WORK_SLACK:
            raise self._refuse(f"{what}: the pickle builds far more data than it holds ({self._work} bytes from "
                               f"{read} read); refusing a decompression bomb")

    # -- globals ---------------------------------------------------------------------------------------------------

    def find_class(self, module: str, name: str) -> Any:
        obj = self._allowed.get((module, name))
        if obj is None:
            raise self._refuse(
                f"forbidden global '{str(module)[:100]}.{str(name)[:100]}' in pickle; only numpy arrays, dtypes, "
                "scalars and builtin containers may be unpickled"
            )
        return obj

    def persistent_load(self, pid: Any) -> Any:
        raise self._refuse(f"persistent ids are not allowed (got {_brief(pid)})")

    def _check_dtype(self, dtype: Any, where: str, allow_object: bool, sized: bool = False) -> np.dtype:
        """``dtype`` must be a dtype instance of an allowed simple kind (or plain object dtype, where allowed) whose
        flags are those numpy gives that kind (a dtype with forged flags is refused). ``sized``: arrays, which numpy
        never makes of the unsized ``S0`` / ``U0`` (scalars of them are ``b''`` / ``''``)."""
        if not isinstance(dtype, np.dtype):
            raise self._refuse(f"{where}: expected a numpy dtype, got {_brief(dtype)}")
        if _dtype_has_object(dtype):
            if not (allow_object and type(dtype) is _OBJECT_DTYPE_TYPE and dtype.fields is None
                    and dtype.subdtype is None):
                raise self._refuse(f"{where}: dtype {dtype!r} holds Python objects, which is not allowed here")
        elif (type(dtype) not in _ALLOWED_DTYPE_TYPES or dtype.fields is not None or dtype.subdtype is not None
              or not _SIMPLE_SPEC.fullmatch(dtype.str[1:])):
            raise self._refuse(f"{where}: dtype {dtype!r} is not an allowed simple dtype")
        if dtype.flags != _reference_flags(dtype.str):
            raise self._refuse(f"{where}: dtype {dtype!r} has forged flags {dtype.flags}")
        if sized and dtype.itemsize == 0:
            raise self._refuse(f"{where}: an array of the unsized dtype {dtype!r}")
        return dtype

    def _dtype(self, spec: Any, align: Any = False, copy: Any = False) -> np.dtype:
        """``numpy.dtype`` as a pickle may call it: a fresh dtype built by the public constructor from a simple spec."""
        if type(spec) is not str or type(align) is not bool or type(copy) is not bool:
            raise self._refuse(f"numpy.dtype{_brief((spec, align, copy))}: only a spec string and two bools are "
                               "allowed")
        if not (_SIMPLE_SPEC.fullmatch(spec) or (self.allow_object and _OBJECT_SPEC.fullmatch(spec))):
            kind = "structured/void" if spec.startswith("V") else "object" if spec.startswith("O") else "unsupported"
            raise self._refuse(f"{kind} dtype spec {_brief(spec)} is not allowed (only bool, ints, f2/f4/f8, "
                               "c8/c16, U<n>, S<n>)")
        try:
            return np.dtype(spec, align=False, copy=True)
        except (TypeError, ValueError) as exc:
            what = f"invalid dtype spec {spec!r} ({exc})"
        raise self._refuse(what)

    # -- array and scalar constructors ------------------------------------------------------------------------------

    def _reconstruct(self, subtype: Any, shape: Any, typecode: Any) -> np.ndarray:
        # ndarray.__reduce__ always writes _reconstruct(ndarray, (0,), b"b"); BUILD then sets shape, dtype and data.
        # A non-empty shape would allocate from a number in the file and hand out uninitialised memory.
        if subtype is not np.ndarray or not _is_shape(shape) or math.prod(shape) != 0:
            raise self._refuse(f"_reconstruct{_brief((subtype, shape, typecode))}: only (numpy.ndarray, an empty "
                               "shape, typecode)")
        if isinstance(typecode, np.dtype):
            self._check_dtype(typecode, "_reconstruct", allow_object=False, sized=True)
        elif type(typecode) not in (bytes, str) or typecode not in (b"b", "b"):
            raise self._refuse(f"_reconstruct typecode {_brief(typecode)} is not allowed")
        arr = _np_reconstruct(np.ndarray, shape, typecode)
        self._unbuilt_arrays[id(arr)] = arr
        return arr

    def _scalar(self, dtype: Any, obj: Any = None) -> Any:
        self._check_dtype(dtype, "numpy scalar", allow_object=False)
        if type(obj) not in (bytes, str):
            raise self._refuse(f"numpy scalar of {dtype!r}: expected bytes, got {_brief(obj)}")
        if len(obj) != dtype.itemsize:
            raise self._refuse(f"numpy scalar of {dtype!r}: {len(obj)} bytes for an item of {dtype.itemsize}")
        self._charge(len(obj), "numpy scalar")
        self._check_code_points(obj, dtype, "numpy scalar")
        return _np_scalar(dtype, obj)

    def _frombuffer(self, buf: Any, dtype: Any, shape: Any, order: Any, axis_order: Any = None) -> np.ndarray:
        self._check_dtype(dtype, "_frombuffer", allow_object=False, sized=True)
        if type(buf) not in (bytes, bytearray):
            raise self._refuse(f"_frombuffer: expected bytes or bytearray, got {_brief(buf)}")
        if not _is_shape(shape) or type(order) is not str or order not in ("C", "F", "A", "K") or not (
                axis_order is None or _is_shape(axis_order)):
            raise self._refuse(f"_frombuffer: bad shape/order {_brief((shape, order, axis_order))}")
        if len(buf) != math.prod(shape) * dtype.itemsize:
            raise self._refuse(f"_frombuffer: {len(buf)} bytes for shape {_brief(shape)} of {dtype!r}")
        self._charge(len(buf), "_frombuffer")
        self._check_code_points(buf, dtype, "_frombuffer")
        try:
            return _np_frombuffer(buf, dtype, shape, order, axis_order)
        except (TypeError, ValueError) as exc:
            what = f"_frombuffer: {str(exc)[:200]}"
        raise self._refuse(what)

    def _check_code_points(self, data: Any, dtype: np.dtype, where: str) -> None:
        # numpy keeps ``U`` items as raw UCS4; one above U+10FFFF makes every later read of the item fail with a
        # SystemError, far from the file that caused it.
        if dtype.kind != "U" or not data:
            return
        if type(data) is str:  # Python 2 pickles: bytes as latin-1 text, which numpy encodes back
            try:
                data = data.encode("latin-1")
            except UnicodeEncodeError:
                raise self._refuse(f"{where}: {dtype!r} data that is not latin-1 text") from None
        order = dtype.byteorder if dtype.byteorder in "<>" else "="
        if int(np.frombuffer(data, dtype=np.dtype(np.uint32).newbyteorder(order)).max()) > 0x10FFFF:
            raise self._refuse(f"{where}: {dtype!r} data holds code points beyond U+10FFFF")

    # -- calls: REDUCE, NEWOBJ, NEWOBJ_EX, INST, OBJ ---------------------------------------------------------------

    def _check_callable(self, func: Any, opcode: str) -> None:
        if self._callables.get(id(func)) is not func:
            raise self._refuse(f"{opcode} may not call {_brief(func)}")

    def _check_builtin_args(self, cls: type, args: tuple, opcode: str) -> None:
        """Arguments for the builtin types, as pickles of sets, complex numbers and bytes use them. Anything else
        (``bytes(10**12)``, ``bytearray(text, 'rot13')``, a set of deeply nested tuples) is refused."""
        n = len(args)
        if cls is set or cls is frozenset:
            ok = n == 0 or (n == 1 and type(args[0]) in (list, tuple, set, frozenset))
            if ok and n:
                self._charge(8 * len(args[0]), f"{opcode} {cls.__name__}")
                if type(args[0]) in (list, tuple):
                    for item in args[0]:
                        self._check_key(item)
        elif cls is complex:
            ok = n <= 2 and all(type(a) in (int, float, bool) for a in args)
        elif cls is bytes:
            ok = n == 0 or (n == 1 and type(args[0]) in (bytes, bytearray))
        elif cls is bytearray:
            ok = n == 0 or (n == 1 and type(args[0]) in (bytes, bytearray)) or (
                n == 2 and type(args[0]) is str and _is_latin1_name(args[1]))
        elif cls is slice:
            ok = 1 <= n <= 3 and all(a is None or type(a) is int for a in args)
        else:
            ok = False
        if not ok:
            raise self._refuse(f"{opcode}: {cls.__name__}{_brief(args)} is not allowed")
        if n and type(args[0]) in (bytes, bytearray, str) and cls is not bytes:
            self._charge(len(args[0]), f"{opcode} {cls.__name__}")
        elif n and cls is bytes and type(args[0]) is bytearray:
            self._charge(len(args[0]), f"{opcode} bytes")

    def _call(self, func: Any, args: Any, opcode: str) -> Any:
        self._check_callable(func, opcode)
        if type(args) is not tuple:
            raise self._refuse(f"{opcode}: arguments must be a tuple, got {_brief(args)}")
        if isinstance(func, type):
            self._check_builtin_args(func, args, opcode)
        elif func is _latin1_encode and args and type(args[0]) is str:
            self._charge(len(args[0]), f"{opcode} _codecs.encode")
        return func(*args)

    def _load_reduce(self) -> None:
        args = self.stack.pop()
        self.stack[-1] = self._call(self.stack[-1], args, "REDUCE")

    def _new(self, cls: Any, args: Any, opcode: str) -> Any:
        if not any(cls is t for t in _BUILTIN_TYPES):
            raise self._refuse(f"{opcode} may not call {_brief(cls)}")
        if type(args) is not tuple:
            raise self._refuse(f"{opcode}: arguments must be a tuple, got {_brief(args)}")
        self._check_builtin_args(cls, args, opcode)
        return cls.__new__(cls, *args)

    def _load_newobj(self) -> None:
        args = self.stack.pop()
        cls = self.stack.pop()
        self.append(self._new(cls, args, "NEWOBJ"))

    def _load_newobj_ex(self) -> None:
        kwargs = self.stack.pop()
        args = self.stack.pop()
        cls = self.stack.pop()
        if type(kwargs) is not dict or kwargs:
            raise self._refuse(f"NEWOBJ_EX: keyword arguments {_brief(kwargs)} are not allowed")
        self.append(self._new(cls, args, "NEWOBJ_EX"))

    def _load_inst(self) -> None:
        # INST and OBJ construct like REDUCE does (the pure unpickler's _instantiate calls ``klass(*args)``, which
        # is how numpy.ndarray((), dtype('O'), buffer=...) got built): the same check applies.
        module = self.readline()[:-1].decode("ascii")
        name = self.readline()[:-1].decode("ascii")
        func = self.find_class(module, name)
        args = tuple(self.pop_mark())
        self.append(self._call(func, args, "INST"))

    def _load_obj(self) -> None:
        args = self.pop_mark()
        if not args:
            raise self._refuse("OBJ without a class to call")
        func = args.pop(0)
        self.append(self._call(func, tuple(args), "OBJ"))

    dispatch[pickle.REDUCE[0]] = _load_reduce
    dispatch[pickle.NEWOBJ[0]] = _load_newobj
    dispatch[pickle.NEWOBJ_EX[0]] = _load_newobj_ex
    dispatch[pickle.INST[0]] = _load_inst
    dispatch[pickle.OBJ[0]] = _load_obj

    # -- BUILD -----------------------------------------------------------------------------------------------------

    def _load_build(self) -> None:
        inst = self.stack[-2]
        state = self.stack[-1]
        if isinstance(inst, np.dtype):
            self.stack.pop()
            self._build_dtype(inst, state)
        elif type(inst) is np.ndarray:
            self._check_array_state(inst, state)
            self.stack.pop()
            inst.__setstate__(state)
        else:
            raise self._refuse(f"BUILD on {_brief(inst)} is not allowed (only numpy dtypes and arrays)")

    dispatch[pickle.BUILD[0]] = _load_build

    def _build_dtype(self, dtype: np.dtype, state: Any) -> None:
        # numpy's state: (version 3, byteorder, subdescr, names, fields, elsize, alignment, flags[, metadata]).
        # Only the byte order is used; the rest must agree with the dtype the spec built (flags are ignored: they
        # are derived from the kind, and trusting them is what made objects readable from raw bytes).
        ok = type(state) is tuple and (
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
            raise self._refuse(f"dtype {dtype!r}: unexpected dtype state {_brief(state)}")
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
        if self._unbuilt_arrays.get(id(arr)) is not arr:
            raise self._refuse("BUILD on an array not freshly made by _reconstruct (or built twice) is not allowed")
        if not (type(state) is tuple and len(state) in (4, 5)) or (len(state) == 5 and type(state[0]) is not int):
            raise self._refuse(f"unexpected ndarray state {_brief(state)}")
        shape, dtype, fortran, data = state[-4:]
        if not _is_shape(shape) or type(fortran) not in (bool, int):
            raise self._refuse(f"ndarray state: bad shape/order {_brief((shape, fortran))}")
        self._check_dtype(dtype, "ndarray", allow_object=self.allow_object, sized=True)
        size = math.prod(shape)
        if _dtype_has_object(dtype):
            # numpy copies ``size`` items out of the list without a bounds check, and an object array holding
            # object arrays frees them recursively (a long chain overflows the C stack): one 0-d holder only.
            if shape != () or type(data) is not list or len(data) != 1 or self.object_arrays:
                raise self._refuse(f"ndarray of {dtype!r} with shape {_brief(shape)}: the only object array "
                                   f"allowed is one 0-d holder built from a one-item list, got {_brief(data)}")
            self.object_arrays += 1
            self._charge(8, "object array")
        else:
            if type(data) not in (bytes, bytearray, str) or len(data) != size * dtype.itemsize:
                got = f"{len(data)} bytes" if type(data) in (bytes, bytearray, str) else _brief(data)
                raise self._refuse(f"ndarray of {dtype!r} with shape {_brief(shape)}: expected "
                                   f"{size * dtype.itemsize} bytes, got {got}")
            self._charge(len(data), "ndarray")
            self._check_code_points(data, dtype, "ndarray")
        del self._unbuilt_arrays[id(arr)]

    # -- containers: only real lists, dicts and sets, with checked keys ---------------------------------------------

    def _check_key(self, key: Any) -> None:
        """A dict key or set member (hashed on insertion): see ``_FLAT_KEY_TYPES``."""
        t = type(key)
        if t in _FLAT_KEY_TYPES or (t is int and -_INT_HASH_MODULUS < key < _INT_HASH_MODULUS):
            return
        self._structured_keys += 1
        if self._structured_keys > _MAX_STRUCTURED_KEYS:
            raise self._refuse(f"more than {_MAX_STRUCTURED_KEYS} dict keys or set members that are tuples, "
                               "frozensets, complex numbers or long ints")
        if t is tuple:
            # Counted with repeats: exactly the nodes that hash(key) visits, recursively in C.
            left, todo = _MAX_KEY_TUPLE_NODES, [key]
            while todo:
                node = todo.pop()
                left -= 1
                if left < 0:
                    raise self._refuse(f"a dict key or set member that is a tuple of more than "
                                       f"{_MAX_KEY_TUPLE_NODES} items in all (nested or repeated)")
                if type(node) is tuple:
                    todo.extend(node)

    def _target(self, kind: type, opcode: str) -> Any:
        target = self.stack[-1]
        if type(target) is not kind:
            raise self._refuse(f"{opcode} on {_brief(target)} (only on a {kind.__name__})")
        return target

    def _load_append(self) -> None:
        value = self.stack.pop()
        self._target(list, "APPEND").append(value)

    def _load_appends(self) -> None:
        items = self.pop_mark()
        self._target(list, "APPENDS").extend(items)

    def _set_items(self, target: dict, items: list, opcode: str) -> None:
        if len(items) % 2:
            raise self._refuse(f"{opcode} with an odd number of items ({len(items)})")
        check = self._check_key
        for i in range(0, len(items), 2):
            key = items[i]
            if type(key) is not str:
                check(key)
            target[key] = items[i + 1]

    def _load_setitem(self) -> None:
        value = self.stack.pop()
        key = self.stack.pop()
        self._set_items(self._target(dict, "SETITEM"), [key, value], "SETITEM")

    def _load_setitems(self) -> None:
        items = self.pop_mark()
        self._set_items(self._target(dict, "SETITEMS"), items, "SETITEMS")

    def _load_dict(self) -> None:
        items = self.pop_mark()
        target: dict = {}
        self._set_items(target, items, "DICT")
        self.append(target)

    def _load_additems(self) -> None:
        items = self.pop_mark()
        target = self._target(set, "ADDITEMS")
        for item in items:
            self._check_key(item)
        target.update(items)

    def _load_frozenset(self) -> None:
        items = self.pop_mark()
        for item in items:
            self._check_key(item)
        self.append(frozenset(items))

    dispatch[pickle.APPEND[0]] = _load_append
    dispatch[pickle.APPENDS[0]] = _load_appends
    dispatch[pickle.SETITEM[0]] = _load_setitem
    dispatch[pickle.SETITEMS[0]] = _load_setitems
    dispatch[pickle.DICT[0]] = _load_dict
    dispatch[pickle.ADDITEMS[0]] = _load_additems
    dispatch[pickle.FROZENSET[0]] = _load_frozenset

    # -- numbers written as text ------------------------------------------------------------------------------------

    def _text_int(self, opcode: str) -> bytes:
        data = self.readline()
        if len(data) > _MAX_INT_TEXT:
            raise self._refuse(f"{opcode} with a {len(data)}-character number")
        return data

    def _load_int(self) -> None:
        data = self._text_int("INT")
        self.append(False if data == b"00\n" else True if data == b"01\n" else int(data, 0))

    def _load_long(self) -> None:
        val = self._text_int("LONG")[:-1]
        if val and val[-1] == b"L"[0]:
            val = val[:-1]
        self.append(int(val, 0))

    # -- length-prefixed data: the length is checked against what is left before anything is read --------------

    def _length(self, size: int, signed: bool, opcode: str) -> int:
        raw = self.read(size)
        if len(raw) != size:
            raise _Refused(f"truncated pickle: {opcode}'s length field is cut short")
        return int.from_bytes(raw, "little", signed=signed)

    def _load_binstring(self) -> None:
        data = self._read_exactly(self._length(4, True, "BINSTRING"), "BINSTRING")
        self.append(self._decode_string(data))

    def _load_binbytes(self) -> None:
        self.append(self._read_exactly(self._length(4, False, "BINBYTES"), "BINBYTES"))

    def _load_binbytes8(self) -> None:
        self.append(self._read_exactly(self._length(8, False, "BINBYTES8"), "BINBYTES8"))

    def _load_binunicode(self) -> None:
        data = self._read_exactly(self._length(4, False, "BINUNICODE"), "BINUNICODE")
        self.append(str(data, "utf-8", "surrogatepass"))

    def _load_binunicode8(self) -> None:
        data = self._read_exactly(self._length(8, False, "BINUNICODE8"), "BINUNICODE8")
        self.append(str(data, "utf-8", "surrogatepass"))

    def _load_bytearray8(self) -> None:
        # The pure unpickler allocates (and zeroes) ``bytearray(n)`` before reading.
        self.append(bytearray(self._read_exactly(self._length(8, False, "BYTEARRAY8"), "BYTEARRAY8")))

    def _load_long4(self) -> None:
        n = self._length(4, True, "LONG4")
        if not 0 <= n <= _MAX_LONG_BYTES:
            raise self._refuse(f"LONG4 of {n} bytes (at most {_MAX_LONG_BYTES})")
        self.append(pickle.decode_long(self._read_exactly(n, "LONG4")))

    def _load_frame(self) -> None:
        n = self._length(8, False, "FRAME")
        unframer = self._unframer
        if unframer.current_frame is not None and unframer.current_frame.read():
            raise self._refuse("a new frame begins before the end of the current one")
        unframer.current_frame = None
        unframer.current_frame = io.BytesIO(self._read_exactly(n, "FRAME"))

    dispatch[pickle.BINSTRING[0]] = _load_binstring
    dispatch[pickle.BINBYTES[0]] = _load_binbytes
    dispatch[pickle.BINBYTES8[0]] = _load_binbytes8
    dispatch[pickle.BINUNICODE[0]] = _load_binunicode
    dispatch[pickle.BINUNICODE8[0]] = _load_binunicode8
    dispatch[pickle.BYTEARRAY8[0]] = _load_bytearray8
    dispatch[pickle.LONG4[0]] = _load_long4
    dispatch[pickle.FRAME[0]] = _load_frame

    # -- memo, buffers, extensions, STOP -----------------------------------------------------------------------------

    def _memo_index(self, i: int, opcode: str) -> int:
        # Memo indices are small counters in real pickles; large ones collide in the memo dict's hash table.
        if not 0 <= i < _MAX_MEMO_INDEX:
            raise self._refuse(f"{opcode} index {_brief(i)} out of range")
        return i

    def _load_put(self) -> None:
        i = self._memo_index(int(self._text_int("PUT")[:-1]), "PUT")
        self.memo[i] = self.stack[-1]

    def _load_refused(self) -> None:
        raise self._refuse(f"opcode {_OPCODE_NAMES.get(self._opcode, hex(self._opcode))} is not allowed "
                           "(extension registry / out-of-band buffers)")

    def _load_unknown(self) -> None:
        raise self._refuse(f"unknown opcode 0x{self._opcode:02x}")

    def _load_stop(self) -> None:
        raise _Done(self.stack.pop())

    dispatch[pickle.INT[0]] = _load_int
    dispatch[pickle.LONG[0]] = _load_long
    dispatch[pickle.PUT[0]] = _load_put
    dispatch[pickle.STOP[0]] = _load_stop
    # EXT*: objects registered with copyreg.add_extension come from a process-wide cache, past find_class.
    for _op in (pickle.EXT1, pickle.EXT2, pickle.EXT4, pickle.NEXT_BUFFER, pickle.READONLY_BUFFER):
        dispatch[_op[0]] = _load_refused
    for _code in range(256):
        dispatch.setdefault(_code, _load_unknown)
    del _op, _code


def _reaches(root: Any, target: Any) -> bool:
    """Whether ``target`` is inside ``root``'s containers (walked iteratively, each container once: a pickle can
    nest a million deep or share one list exponentially often)."""
    seen: set[int] = set()
    todo = [root]
    while todo:
        obj = todo.pop()
        if obj is target:
            return True
        if type(obj) in (dict, list, tuple, set, frozenset) and id(obj) not in seen:
            seen.add(id(obj))  # (ids of objects the structure keeps alive: stable during the walk)
            if type(obj) is dict:
                todo.extend(obj.keys())
                todo.extend(obj.values())
            else:
                todo.extend(obj)
    return False


def safe_load_pickle(path_or_file: str | os.PathLike | IO[bytes]) -> Any:
    """Unpickle a file (path or binary file object) allowing only numpy arrays and builtin containers.

    Raises:
        FileNotFoundError: the path does not exist.
        pickle.UnpicklingError: the pickle names a global outside the allow-list (the file and global are named),
            asks for a structured/void or object dtype, or is otherwise malformed (truncated, forged dtype state,
            mismatched array data, a call or BUILD outside what numpy pickles contain). The message starts with the
            file path; no other exception type comes out of the pickle itself.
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
        ValueError: not a ``.npy`` file (bad magic or header, or less data than the header promises), or an object
            array that is not a 0-d array holding a dict. The message starts with the file path.
        pickle.UnpicklingError: the payload names a forbidden global or is malformed (forged dtype state, raw bytes
            for an object array, truncated, ...). The message starts with the file path.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"npy file not found: {path}")
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        try:
            version = np.lib.format.read_magic(f)
            # Header parsing is literal-only (no code): shape, fortran order and dtype descriptor.
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
            else:
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
        except Exception as exc:  # noqa: BLE001 - numpy's parser also raises TokenError, MemoryError, ...
            err: Exception | None = ValueError(f"{path}: not a valid .npy file ({type(exc).__name__}: "
                                               f"{str(exc)[:200]})")
        else:
            err = None
        if err is not None:
            raise err from None
        if not _dtype_has_object(dtype):
            if not _is_shape(shape) or dtype.itemsize == 0:
                raise ValueError(f"{path}: .npy header with shape {_brief(shape)} of {dtype!r} is not a valid array")
            need, have = math.prod(shape) * dtype.itemsize, size - f.tell()
            if need > have:
                # np.load would allocate ``need`` bytes before finding out.
                raise ValueError(f"{path}: truncated .npy file: the header promises {need} bytes of "
                                 f"{dtype!r} data, the file holds {have}")
            f.seek(0)
            try:
                arr = np.load(f, allow_pickle=False)
            except Exception as exc:  # noqa: BLE001
                err = ValueError(f"{path}: unreadable .npy data ({type(exc).__name__}: {str(exc)[:200]})")
            if err is not None:
                raise err from None
            codes = arr.dtype.byteorder.replace("|", "=") + "u4"
            if arr.dtype.kind == "U" and arr.size and int(arr.ravel(order="K").view(codes).max()) > 0x10FFFF:
                raise ValueError(f"{path}: {arr.dtype!r} data holds code points beyond U+10FFFF")
            return arr
        if shape != ():
            raise ValueError(f"{path}: object array of shape {_brief(shape)}; expected a 0-d object array holding "
                             "a dict")
        if dtype != np.dtype("O") or dtype.fields is not None:
            raise ValueError(f"{path}: header dtype {dtype!r}; expected a 0-d plain object array holding a dict")
        # Only here may the payload hold an object array (the 0-d holder itself): see SafeUnpickler.
        unpickler = SafeUnpickler(f, source=str(path), allow_object=True)
        payload = unpickler.load()
    if isinstance(payload, np.ndarray) and payload.shape == () and payload.dtype == np.dtype("O"):
        holder, payload = payload, payload.item()
        # The memo can put the holder inside the dict it holds (a SETITEM after its BUILD).
        if _reaches(payload, holder):
            raise ValueError(f"{path}: the pickled object array holds itself; expected a dict of arrays")
    elif unpickler.object_arrays:
        raise ValueError(f"{path}: an object array inside the pickled payload; only the 0-d holder may be one")
    if not isinstance(payload, dict):
        raise ValueError(f"{path}: the pickled object array holds {_brief(payload)}; expected a dict")
    return payload
