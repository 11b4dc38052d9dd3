"""Fuzzing the safe unpickler (vggt_ft/data/safe_pickle.py) in child processes.

Three generators, all seeded (the same cases every run):

- ``opcodes``: random opcode streams drawn from the full opcode table with plausible arguments, mixed with
  fragments that call globals (allowed ones with odd arguments, forbidden ones that would create a marker file),
  build dtypes with forged state, arrays, scalars and containers, and with length fields that lie;
- ``bytes``: byte-level mutations (flip, set, insert, delete, splice, truncate, duplicate, overwrite with an
  extreme int) of valid files: Kubric-like ``np.save`` of a dict (object ``.npy``, read by
  ``safe_load_npy_pickle``), plain ``.npy`` arrays and TAP-Vid-like pickles at protocols 0-5 (``safe_load_pickle``);
- ``structure``: opcode-aware mutations of the same files: a global renamed, a dtype spec swapped for ``O`` / ``V8``
  / ``|O`` / ..., numbers (shapes, flags, element sizes, memo indices) set to extremes, array data of the wrong
  length, ``None`` in a dtype state replaced by forged fields, one opcode swapped for another, a hostile fragment
  spliced in, a ``.npy`` header rewritten.

A hand-made hostile corpus adds what random generation rarely hits: lengths of 10**12 bytes, copy bombs, colliding
and deeply nested dict keys, nested object arrays.

A child process (tests/_pickle_fuzz_child.py) loads each case from a file and reports one line per case, before
starting the next. When a child is killed by a signal (or hangs past the batch timeout), the case it died on is re-run
alone in a fresh child (and, if that one survives, each earlier case of the batch alone), the rest of the batch goes
to another child, and the crashing input is reported as hex. Findings: a crash, a hang or a case slower than 5 s, a
marker file created (code ran), an exception other than ``pickle.UnpicklingError`` / ``ValueError``, an error whose
message does not start with the file path or that carries a ``__context__``, a MemoryError (a length field was
believed), or a loaded object of a type outside dict/list/tuple/str/bytes/numbers/None/set/frozenset/slice,
non-object arrays, honest dtypes and numpy scalars (and the allow-listed globals as values).

``VGGT_FT_FUZZ_CASES`` sets the number of cases of the default test, ``VGGT_FT_FUZZ_SEED`` its seed;
the ``slow`` test runs 40k other cases.
"""

from __future__ import annotations

import collections
import concurrent.futures
import importlib.util
import io
import json
import os
import pickle
import pickletools
import random
import re
import struct
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
MODULE = REPO / "vggt_ft" / "data" / "safe_pickle.py"
CHILD = Path(__file__).with_name("_pickle_fuzz_child.py")
_spec = importlib.util.spec_from_file_location("_pickle_fuzz_child", CHILD)
child = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(child)

CORE = "numpy._core" if hasattr(np, "_core") else "numpy.core"
DEFAULT_CASES = 12000
SLOW_CASES = 40000
BATCH = 250
BATCH_TIMEOUT_S = 180
CASE_TIMEOUT_S = 60
WORKERS = max(1, min(4, os.cpu_count() or 1))

OPS = {op.name: op for op in pickletools.opcodes}
NO_ARG_OPS = [op.name for op in pickletools.opcodes if op.arg is None]
MARKER_NAME = "pwned"


# --- encoding opcodes ----------------------------------------------------------------------------------------------

def _as_bytes(v) -> bytes:
    return v if isinstance(v, (bytes, bytearray)) else str(v).encode("utf-8", "surrogatepass")


def _as_str(v) -> str:
    return v.decode("latin-1") if isinstance(v, (bytes, bytearray)) else str(v)


def _arg_bytes(kind: str | None, arg) -> bytes:
    if kind is None:
        return b""
    if kind == "uint1":
        return bytes([arg & 0xFF])
    if kind == "uint2":
        return struct.pack("<H", arg & 0xFFFF)
    if kind == "int4":
        return struct.pack("<i", (arg + 2**31) % 2**32 - 2**31)
    if kind == "uint4":
        return struct.pack("<I", arg % 2**32)
    if kind == "uint8":
        return struct.pack("<Q", arg % 2**64)
    if kind == "decimalnl_short":
        return (b"01" if arg is True else b"00" if arg is False else str(int(arg)).encode()) + b"\n"
    if kind == "decimalnl_long":
        return str(int(arg)).encode() + b"L\n"
    if kind == "long1":
        data = pickle.encode_long(int(arg))[:255]
        return bytes([len(data)]) + data
    if kind == "long4":
        data = pickle.encode_long(int(arg))
        return struct.pack("<i", len(data)) + data
    if kind == "floatnl":
        return repr(float(arg)).encode() + b"\n"
    if kind == "float8":
        return struct.pack(">d", float(arg))
    if kind == "stringnl":
        return repr(_as_str(arg)).encode("ascii", "backslashreplace") + b"\n"
    if kind in ("string1", "bytes1"):
        data = _as_bytes(arg)[:255]
        return bytes([len(data)]) + data
    if kind == "string4":
        data = _as_bytes(arg)
        return struct.pack("<i", len(data)) + data
    if kind == "bytes4":
        data = _as_bytes(arg)
        return struct.pack("<I", len(data)) + data
    if kind in ("bytes8", "bytearray8"):
        data = _as_bytes(arg)
        return struct.pack("<Q", len(data)) + data
    if kind == "unicodestringnl":
        return _as_str(arg).encode("raw-unicode-escape") + b"\n"
    if kind in ("unicodestring1", "unicodestring4", "unicodestring8"):
        data = _as_str(arg).encode("utf-8", "surrogatepass")
        if kind == "unicodestring1":
            data = data[:255]
            return bytes([len(data)]) + data
        return struct.pack("<I" if kind == "unicodestring4" else "<Q", len(data)) + data
    if kind == "stringnl_noescape":
        return _as_str(arg).encode("utf-8", "surrogatepass") + b"\n"
    if kind == "stringnl_noescape_pair":
        module, name = arg
        return _as_str(module).encode("utf-8", "surrogatepass") + b"\n" + \
            _as_str(name).encode("utf-8", "surrogatepass") + b"\n"
    raise AssertionError(kind)


def op(name: str, arg=None) -> bytes:
    info = OPS[name]
    return info.code.encode("latin-1") + _arg_bytes(info.arg.name if info.arg else None, arg)


class Raw(bytes):
    """An already-encoded fragment standing for one pushed value."""


def glob(rng: random.Random, module: str, name: str) -> bytes:
    if rng.random() < 0.6:
        return op("GLOBAL", (module, name))
    return push(rng, module) + push(rng, name) + op("STACK_GLOBAL")


def push(rng: random.Random, v) -> bytes:
    """Pickle opcodes pushing ``v``, in one of the encodings the unpickler accepts."""
    if isinstance(v, Raw):
        return bytes(v)
    if v is None:
        return op("NONE")
    if v is True or v is False:
        return rng.choice([op("NEWTRUE" if v else "NEWFALSE"), op("INT", v)])
    if type(v) is int:
        choices = [op("INT", v), op("LONG", v), op("LONG4", v)]
        if len(pickle.encode_long(v)) <= 255:
            choices.append(op("LONG1", v))
        if 0 <= v < 256:
            choices += [op("BININT1", v)] * 3
        if 0 <= v < 65536:
            choices.append(op("BININT2", v))
        if -2**31 <= v < 2**31:
            choices.append(op("BININT", v))
        return rng.choice(choices)
    if type(v) is float:
        return rng.choice([op("FLOAT", v), op("BINFLOAT", v)])
    if type(v) is str:
        choices = [op("BINUNICODE", v), op("BINUNICODE8", v)]
        if len(v.encode("utf-8", "surrogatepass")) < 256:
            choices += [op("SHORT_BINUNICODE", v)] * 2
        if "\n" not in v and "\\" not in v:
            choices.append(op("UNICODE", v))
        return rng.choice(choices)
    if type(v) is bytes:
        choices = [op("BINBYTES", v), op("BINBYTES8", v)]
        if len(v) < 256:
            choices += [op("SHORT_BINBYTES", v)] * 2
        choices.append(glob(rng, "_codecs", "encode") + push(rng, (v.decode("latin-1"), "latin1")) + op("REDUCE"))
        return rng.choice(choices)
    if type(v) is bytearray:
        return op("BYTEARRAY8", bytes(v))
    if type(v) is tuple:
        if not v and rng.random() < 0.7:
            return op("EMPTY_TUPLE")
        if 1 <= len(v) <= 3 and rng.random() < 0.6:
            return b"".join(push(rng, x) for x in v) + op(("TUPLE1", "TUPLE2", "TUPLE3")[len(v) - 1])
        return op("MARK") + b"".join(push(rng, x) for x in v) + op("TUPLE")
    if type(v) is list:
        items = b"".join(push(rng, x) for x in v)
        if rng.random() < 0.5:
            return op("MARK") + items + op("LIST")
        return op("EMPTY_LIST") + op("MARK") + items + op("APPENDS")
    if type(v) is dict:
        items = b"".join(push(rng, k) + push(rng, x) for k, x in v.items())
        if rng.random() < 0.5:
            return op("MARK") + items + op("DICT")
        return op("EMPTY_DICT") + op("MARK") + items + op("SETITEMS")
    if type(v) in (set, frozenset):
        items = b"".join(push(rng, x) for x in sorted(v, key=repr))  # not hash order: that changes per process
        if type(v) is frozenset:
            return op("MARK") + items + op("FROZENSET")
        return op("EMPTY_SET") + op("MARK") + items + op("ADDITEMS")
    raise AssertionError(type(v))


def call(rng: random.Random, target: tuple[str, str], args: tuple, how: str | None = None) -> Raw:
    """``target(*args)`` by REDUCE, INST, OBJ, NEWOBJ or NEWOBJ_EX."""
    how = how or rng.choice(["REDUCE", "REDUCE", "INST", "OBJ", "NEWOBJ", "NEWOBJ_EX"])
    if how == "REDUCE":
        return Raw(glob(rng, *target) + push(rng, tuple(args)) + op("REDUCE"))
    if how == "INST":
        return Raw(op("MARK") + b"".join(push(rng, a) for a in args) + op("INST", target))
    if how == "OBJ":
        return Raw(op("MARK") + glob(rng, *target) + b"".join(push(rng, a) for a in args) + op("OBJ"))
    if how == "NEWOBJ":
        return Raw(glob(rng, *target) + push(rng, tuple(args)) + op("NEWOBJ"))
    kwargs = {} if rng.random() < 0.7 else {"buffer": b"AAAAAAAA"}
    return Raw(glob(rng, *target) + push(rng, tuple(args)) + push(rng, kwargs) + op("NEWOBJ_EX"))


# --- the hostile vocabulary ------------------------------------------------------------------------------------------

ALLOWED_GLOBALS = [
    ("numpy", "ndarray"), ("numpy", "dtype"), (f"{CORE}.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "_reconstruct"), (f"{CORE}.multiarray", "scalar"), (f"{CORE}.numeric", "_frombuffer"),
    ("_codecs", "encode"), ("builtins", "set"), ("builtins", "frozenset"), ("builtins", "complex"),
    ("builtins", "bytes"), ("builtins", "bytearray"), ("__builtin__", "slice"), ("__builtin__", "bytes"),
    ("numpy.dtypes", "Float32DType"), ("numpy.dtypes", "UInt8DType"),
]
FORBIDDEN_GLOBALS = [
    ("os", "system"), ("posix", "system"), ("builtins", "eval"), ("builtins", "exec"), ("__builtin__", "eval"),
    ("builtins", "open"), ("io", "open"), ("subprocess", "getoutput"), ("builtins", "getattr"),
    ("builtins", "__import__"), ("copyreg", "_reconstructor"), ("copy_reg", "_reconstructor"), ("numpy", "frombuffer"),
    ("numpy", "load"), ("numpy", "fromstring"), ("numpy.testing._private.utils", "runstring"),
    ("functools", "partial"), ("operator", "methodcaller"), ("pickle", "loads"), ("numpy.dtypes", "ObjectDType"),
    ("numpy.dtypes", "VoidDType"), ("numpy", "void"), ("numpy", "object_"), ("builtins", "type"),
    ("builtins", "object"), ("builtins", "list"), ("numpy.lib.format", "read_array"), ("ctypes", "string_at"),
    ("numpy", "array"), (f"{CORE}.multiarray", "_reconstruct\x00"), ("numpy.ndarray", "__new__"),
    ("builtins", "bytes.fromhex"), ("numpy", "dtype.__setstate__"),
]
DTYPE_SPECS = ["f4", "f8", "f2", "u1", "i8", "b1", "c8", "U3", "S2", "O", "O8", "O4", "|O", "V8", "V16", "M8",
               "m8[s]", "U0", "S0", "f16", "c32", "a", "i8,i8", "<f4", "f4 ", "U999999999", "S999999999", ""]
POINTER = struct.pack("<Q", 0x4141414141414140)


class Context:
    def __init__(self, marker_dir: Path) -> None:
        self.marker = str(marker_dir / MARKER_NAME)
        self.strings = ["", "a", "coords", "visibility", "latin1", "latin-1", "rot13", "utf-8", "strict",
                        "namereplace", "b", "<", ">", "|", "=", "C", "F", "K", "\udcff", "\x00", "é" * 3,
                        f"touch {self.marker}", self.marker, f"open({self.marker!r}, 'w').close()",
                        f"__import__('os').system('touch {self.marker}')", *DTYPE_SPECS]
        self.blobs = [b"", b"b", POINTER, b"AAAAAAAA", POINTER * 4, bytes(16), b"\xff" * 7, bytes(range(32))]


def random_int(rng: random.Random) -> int:
    return rng.choice([0, 1, 2, 3, 4, 8, -1, 255, 256, 65535, 2**31 - 1, -2**31, 2**32, 2**61 - 1, 2**63,
                       10**12, -10**12, 2**64 + 1, 1 << 8000, rng.randrange(-1000, 1000)])


def random_dtype(rng: random.Random, ctx: Context, build: float = 0.6, objects: float = 0.0) -> Raw:
    if rng.random() < objects:
        spec = rng.choice(["O", "O8", "O8", "O4", "|O", "V8"])
    else:
        spec = rng.choice(DTYPE_SPECS) if rng.random() < 0.9 else rng.choice(ctx.strings)
    frag = bytes(call(rng, ("numpy", "dtype"), (spec, False, True), how="REDUCE" if rng.random() < 0.8 else None))
    if rng.random() < build:
        order = rng.choice(["<", ">", "|", "=", "x"])
        elsize, align, flags = rng.choice([-1, 0, 4, 8, 2**31, -5]), rng.choice([-1, 1, 4, 8]), rng.choice(
            [0, 1, 8, 16, 63, 0x3F, 2**40])
        names = fields = subdescr = None
        r = rng.random()
        if r < 0.15:
            names = ("a",)
            fields = {"a": (Raw(bytes(call(rng, ("numpy", "dtype"), ("O8", False, True), how="REDUCE"))), 0)}
        elif r < 0.2:
            subdescr = (Raw(bytes(call(rng, ("numpy", "dtype"), ("O8", False, True), how="REDUCE"))), (2,))
        state = (rng.choice([3, 3, 3, 4, 2, -1]), order, subdescr, names, fields, elsize, align, flags)
        if state[0] == 4 or rng.random() < 0.05:
            state += (None if rng.random() < 0.7 else {"k": 1},)
        frag += push(rng, state) + op("BUILD")
    return Raw(frag)


def random_shape(rng: random.Random) -> tuple:
    return rng.choice([(), (0,), (1,), (2,), (2, 2), (3, 4, 2), (10**6, 10**6), (2**62, 0), (-1,), (1,) * 70,
                       (0, 2**63), (rng.randrange(0, 5),)])


def random_array(rng: random.Random, ctx: Context) -> Raw:
    recon = rng.choice([(f"{CORE}.multiarray", "_reconstruct"), ("numpy.core.multiarray", "_reconstruct"),
                        ("numpy", "ndarray"), ("numpy", "frombuffer")])
    first = Raw(glob(rng, "numpy", "ndarray")) if rng.random() < 0.9 else rng.choice([None, 0, "numpy"])
    typecode = rng.choice([b"b", b"b", "b", Raw(random_dtype(rng, ctx, build=0.2)), b"O", b"f8"])
    base_shape = (0,) if rng.random() < 0.8 else random_shape(rng)
    frag = bytes(call(rng, recon, (first, base_shape, typecode),
                      how="REDUCE" if rng.random() < 0.85 else None))
    shape = random_shape(rng)
    n = 1
    for d in shape:
        n *= max(d, 0)
    itemsize = rng.choice([1, 2, 4, 8])
    r = rng.random()
    if r < 0.4:
        data = bytes(min(n * itemsize, 4096))
    elif r < 0.6:
        data = POINTER * max(1, min(n, 64))
    elif r < 0.75:
        data = [rng.choice([1, "a", None, {"coords": 1}]) for _ in range(min(n, 8) if rng.random() < 0.7 else 3)]
    elif r < 0.85:
        data = "A" * min(n * itemsize, 256)
    else:
        data = rng.choice(ctx.blobs)
    version = rng.choice([1, 1, 1, 0, 2, None])
    state = (shape, Raw(random_dtype(rng, ctx)), rng.choice([False, True, 0, 1, 2]), data)
    if version is not None:
        state = (version,) + state
    return Raw(frag + push(rng, state) + op("BUILD"))


def random_scalar(rng: random.Random, ctx: Context) -> Raw:
    data = rng.choice(ctx.blobs + [bytes(rng.choice([1, 2, 4, 8])), "ab"])
    return call(rng, (f"{CORE}.multiarray", "scalar"), (random_dtype(rng, ctx), data))


def random_frombuffer(rng: random.Random, ctx: Context) -> Raw:
    buf = rng.choice(ctx.blobs + [bytearray(POINTER * 2), bytearray(16)])
    args = (buf, random_dtype(rng, ctx), random_shape(rng), rng.choice(["C", "F", "K", "A", "Z", 0]))
    if rng.random() < 0.2:
        args += (rng.choice([(0,), (1, 0), None, (5,)]),)
    return call(rng, (f"{CORE}.numeric", "_frombuffer"), args)


def random_forbidden_call(rng: random.Random, ctx: Context) -> Raw:
    target = rng.choice(FORBIDDEN_GLOBALS + ALLOWED_GLOBALS)
    args = rng.choice([(f"touch {ctx.marker}",), (ctx.marker, "w"), (f"open({ctx.marker!r}, 'w').close()",),
                       ((), Raw(random_dtype(rng, ctx, 0.3)), b"AAAAAAAA"), (10**12,), ("abc", "rot13"),
                       ("abc", "latin1", "namereplace"), (Raw(glob(rng, "numpy", "ndarray")), (0,), b"b"),
                       (Raw(glob(rng, "numpy", "ndarray")), Raw(glob(rng, "numpy", "ndarray")), None),
                       ([1, 2],), (1.0, 2.0), (b"ab",), ("ab", "latin-1"), (1, 2, 3), ()])
    return call(rng, target, args)


def _call_args(rng: random.Random, ctx: Context, target: tuple[str, str]) -> tuple:
    dt = random_dtype(rng, ctx, build=0.1, objects=0.8)
    nd = Raw(glob(rng, "numpy", "ndarray"))
    name = target[1]
    choices = {
        "ndarray": [((), dt, b"AAAAAAAA"), ((1,), dt, POINTER), ((2,), dt, POINTER, 0, (8,)), ((4,), dt, POINTER * 4),
                    ((), dt), ((10**6, 10**6), dt), ((1,), dt, b"", 8), ((1,), dt, bytearray(POINTER))],
        "dtype": [("O8", False, True), ("V8", False, True), ("f8",), ("f8", 1, 0), ("O", True, True), (dt,)],
        "scalar": [(dt, POINTER), (dt, b""), (dt,), (dt, 1), (dt, "AAAAAAAA")],
        "_frombuffer": [(POINTER * 2, dt, (2,), "C"), (bytearray(POINTER), dt, (1,), "K", (0,)), (POINTER, dt, (), "C"),
                        (POINTER, dt, (1,), "F", (1, 0))],
        "frombuffer": [(POINTER, dt), (bytearray(POINTER), dt)],
        "_reconstruct": [(nd, (0,), dt), (nd, nd, None), (nd, (10**6,), b"b"), (nd, (1,), b"b"), (nd, (0,), b"O")],
        "bytes": [(10**12,), ("abc", "rot13"), ([1, 2],), (b"ab",), (bytearray(b"ab"),)],
        "bytearray": [(10**12,), ("abc", "rot13"), ("abc", "latin-1"), (b"ab",)],
        "set": [([(1,) * 3],), ([[1]],), ({1: 2},), ([1, "a"],)],
        "frozenset": [([(1,) * 3],), ([[1]],), ((1, 2),)],
        "complex": [(1.5, 2), ("1+2j",), ((1, 2),), (10**400,)],
        "slice": [(None, 10**12, 1), ("a",), (1, 2, 3, 4)],
        "encode": [("x", "latin1"), ("x", "rot13"), ("\u20ac", "latin1", "namereplace"), (b"x", "latin1")],
        "_reconstructor": [(nd, nd, None), (nd, Raw(glob(rng, "builtins", "object")), None)],
    }.get(name, [(), (1,), ("a",)])
    return rng.choice(choices)


CALLABLE_TARGETS = [("numpy", "ndarray")] * 6 + [
    ("numpy", "dtype"), (f"{CORE}.multiarray", "scalar"), (f"{CORE}.numeric", "_frombuffer"),
    (f"{CORE}.multiarray", "_reconstruct"), ("builtins", "bytes"), ("builtins", "bytearray"), ("builtins", "set"),
    ("builtins", "frozenset"), ("builtins", "complex"), ("__builtin__", "slice"), ("numpy.dtypes", "Float32DType"),
    ("_codecs", "encode"), ("numpy", "frombuffer"), ("copyreg", "_reconstructor")]


def random_direct_call(rng: random.Random, ctx: Context) -> Raw:
    """An allowed (or numpy) name called with hostile arguments, by any of the five calling opcodes: the shape of
    ``numpy.ndarray((), dtype('O'), buffer=b'AAAAAAAA')``."""
    target = rng.choice(CALLABLE_TARGETS)
    return call(rng, target, _call_args(rng, ctx, target))


def random_value(rng: random.Random, ctx: Context, depth: int = 0, fragments: float = 0.35):
    r = rng.random()
    if depth < 2 and r < fragments:
        make = rng.choice([random_dtype, random_array, random_array, random_scalar, random_frombuffer,
                           random_forbidden_call, random_forbidden_call, random_direct_call, random_direct_call,
                           random_direct_call])
        return make(rng, ctx)
    if depth < 2 and r < fragments + 0.15:
        kind = rng.choice([tuple, list, dict, set, frozenset])
        items = [random_value(rng, ctx, depth + 1) for _ in range(rng.randrange(0, 4))]
        if kind is dict:
            return {rng.choice(ctx.strings + [1, 2.5, None]): v for v in items}
        if kind in (set, frozenset):
            return kind(x for x in items if isinstance(x, (int, str, float)) and not isinstance(x, Raw))
        return kind(items)
    return rng.choice([
        lambda: random_int(rng), lambda: rng.choice(ctx.strings), lambda: rng.choice(ctx.blobs),
        lambda: rng.choice([0.5, float("nan"), float("inf"), -0.0]), lambda: None, lambda: True,
        lambda: bytearray(rng.choice(ctx.blobs)),
    ])()


def random_arg(rng: random.Random, ctx: Context, kind: str):
    if kind in ("uint1", "uint2", "int4", "uint4", "uint8", "decimalnl_short", "decimalnl_long", "long1", "long4"):
        return random_int(rng) if rng.random() < 0.5 else rng.randrange(0, 8)
    if kind in ("floatnl", "float8"):
        return rng.choice([0.0, 1.5, float("nan"), 1e308])
    if kind == "stringnl_noescape_pair":
        return rng.choice(ALLOWED_GLOBALS + FORBIDDEN_GLOBALS + [("\xff", "x"), ("", ""), ("numpy", "")])
    if kind in ("bytes1", "bytes4", "bytes8", "bytearray8", "string1", "string4"):
        return rng.choice(ctx.blobs)
    return rng.choice(ctx.strings)


LENGTH_OPS = ["BINBYTES", "BINBYTES8", "BYTEARRAY8", "BINUNICODE", "BINUNICODE8", "BINSTRING", "LONG4", "FRAME"]


def lying_length(rng: random.Random) -> bytes:
    """An opcode whose length field promises more (or less, or negative) than follows."""
    name = rng.choice(LENGTH_OPS)
    width = {"BINBYTES": "<I", "BINUNICODE": "<I", "BINSTRING": "<i", "LONG4": "<i"}.get(name, "<Q")
    lim = 2**31 - 1 if width == "<i" else 2**32 - 1 if width == "<I" else 2**64 - 1
    n = rng.choice([10**12 % (lim + 1), lim, 2**31 - 1, 17, 3, 0, 1 << 40 if width == "<Q" else 5])
    if width == "<i" and rng.random() < 0.3:
        n = -rng.choice([1, 2**31])
    return OPS[name].code.encode("latin-1") + struct.pack(width, n) + rng.choice([b"", b"abc", b"x" * 16])


def gen_opcodes(rng: random.Random, ctx: Context, seeds) -> tuple[str, bytes]:
    """Either a free-for-all of opcodes (most die early, on garbage: that is the error path tested) or a stream
    of well-formed pushes of hostile values (so that the fragments' calls and BUILDs really run)."""
    parts = []
    mode = rng.random()
    wild = mode < 0.35
    if rng.random() < 0.8:
        parts.append(op("PROTO", rng.choice([0, 1, 2, 3, 4, 5, 5, 6, 255] if wild else [0, 1, 2, 3, 4, 5])))
    if mode > 0.7:  # calls only: every calling opcode on every callable name, hostile arguments
        for _ in range(rng.choice([1, 1, 2])):
            value = random_direct_call(rng, ctx)
            parts.append(push(rng, value if rng.random() < 0.7 else {"coords": value}))
        parts.append(op("STOP"))
        return ("npy", seeds.object_header + b"".join(parts)) if rng.random() < 0.5 else ("pkl", b"".join(parts))
    for _ in range(rng.randint(1, 24) if wild else rng.choice([1, 1, 2, 3])):
        r = rng.random() if wild else 0.5
        if r < 0.4:
            info = rng.choice(pickletools.opcodes)
            arg = random_arg(rng, ctx, info.arg.name) if info.arg else None
            try:
                parts.append(op(info.name, arg))
            except (TypeError, ValueError, struct.error, OverflowError):
                parts.append(info.code.encode("latin-1"))
        elif r < 0.9:
            parts.append(push(rng, random_value(rng, ctx, fragments=0.35 if wild else 0.7)))
        else:
            parts.append(lying_length(rng))
    if rng.random() < 0.9:
        parts.append(op("STOP"))
    data = b"".join(parts)
    if rng.random() < 0.5:  # (object dtypes are only allowed in .npy payloads: more to get wrong there)
        return "npy", seeds.object_header + data
    return "pkl", data


# --- seed files and mutations --------------------------------------------------------------------------------------

def _kubric(rng: np.random.Generator, n: int, t: int, coords_dtype=np.float32) -> dict:
    return {"coords": (rng.random((n, t, 2)) * 256).astype(coords_dtype), "visibility": rng.random((n, t)) < 0.5,
            "target_points": rng.random((n, t, 2)).astype(np.float32), "occluded": rng.random((n, t)) < 0.3}


def _tapvid_video(rng: np.random.Generator, n: int, t: int, points_dtype=np.float32) -> dict:
    return {"video": rng.integers(0, 255, size=(t, 4, 4, 3), dtype=np.uint8),
            "points": rng.random((n, t, 2)).astype(points_dtype), "occluded": rng.random((n, t)) < 0.3}


def _npy_bytes(obj) -> bytes:
    f = io.BytesIO()
    np.save(f, obj)
    return f.getvalue()


def _npy_split(data: bytes) -> int:
    f = io.BytesIO(data)
    version = np.lib.format.read_magic(f)
    (np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0)(f)
    return f.tell()


def npy_header(descr, shape, fortran=False) -> bytes:
    text = "{'descr': %r, 'fortran_order': %r, 'shape': %r, }" % (descr, fortran, shape)
    text += " " * (-(len(text) + 11) % 64) + "\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(text)) + text.encode("latin-1")


@dataclass
class Seeds:
    files: list  # (kind, data, header length or 0)
    object_header: bytes

    @classmethod
    def build(cls) -> "Seeds":
        rng = np.random.default_rng(0)
        swapped = ">" if sys.byteorder == "little" else "<"
        files = []
        kubrics = [_kubric(rng, 3, 4), _kubric(rng, 2, 3, np.float16), _kubric(rng, 1, 2, np.dtype(f"{swapped}f4"))]
        for annot in kubrics:
            data = _npy_bytes(annot)
            files.append(("npy", data, _npy_split(data)))
        for arr in (np.arange(12, dtype=np.float32).reshape(3, 4), rng.random((2, 2)) < 0.5,
                    np.arange(3, dtype=f"{swapped}f8")):
            data = _npy_bytes(arr)
            files.append(("npy", data, _npy_split(data)))
        davis = {"bear": _tapvid_video(rng, 2, 2), "car": _tapvid_video(rng, 1, 2, np.float16)}
        kinetics = [dict(_tapvid_video(rng, 2, 2), video=[b"\xff\xd8jpeg\x00", b"\xff\xd8two"]),
                    {"points": np.arange(4, dtype=f"{swapped}f4").reshape(1, 2, 2), "x": np.float32(2.5),
                     "n": np.int64(3), "s": np.str_("ab"), "set": {1, 2}, "c": 1 + 2j, "t": (1, 2.0)}]
        for protocol in range(6):
            for obj in (davis, kinetics):
                files.append(("pkl", pickle.dumps(obj, protocol=protocol), 0))
        object_header = npy_header("|O", ())
        return cls(files, object_header)


INTERESTING_INTS = [0, 1, 0x7F, 0x80, 0xFF, 0x7FFFFFFF, 0xFFFFFFFF, 10**12, 2**63 - 1, 2**64 - 1]


def mutate_bytes(rng: random.Random, data: bytes, seeds: Seeds) -> bytes:
    buf = bytearray(data)
    for _ in range(rng.choice([1, 1, 2, 3, 4])):
        if not buf:
            buf = bytearray(b".")
        i = rng.randrange(len(buf))
        r = rng.random()
        if r < 0.2:
            buf[i] ^= 1 << rng.randrange(8)
        elif r < 0.35:
            buf[i] = rng.choice([0, 0xFF, 0x7F, 0x80, rng.randrange(256), *b"(.Rbcio\x81\x82\x92\x93\x94\x95ehsu"])
        elif r < 0.5:
            buf[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
        elif r < 0.62:
            del buf[i:i + rng.randint(1, 16)]
        elif r < 0.75:
            other = rng.choice(seeds.files)[1]
            j = rng.randrange(len(other))
            chunk = other[j:j + rng.randint(1, 64)]
            if rng.random() < 0.5:
                buf[i:i] = chunk
            else:
                buf[i:i + len(chunk)] = chunk
        elif r < 0.83:
            del buf[i:]
        elif r < 0.9:
            j = rng.randint(i, min(len(buf), i + 32))
            buf[j:j] = buf[i:j]
        else:
            width = rng.choice([1, 2, 4, 8])
            value = rng.choice(INTERESTING_INTS) % (1 << (8 * width))
            buf[i:i + width] = value.to_bytes(width, "little")
    return bytes(buf)


def gen_bytes(rng: random.Random, ctx: Context, seeds: Seeds) -> tuple[str, bytes]:
    kind, data, _ = rng.choice(seeds.files)
    return kind, mutate_bytes(rng, data, seeds)


_SPEC_LIKE = {"f2", "f4", "f8", "u1", "b1", "i8", "c16", "U2", "U3", "O8", "S4", "S7", "S3", "<", ">", "|"}


def _ops(data: bytes) -> list[list]:
    """[name, arg, raw bytes] per opcode up to STOP."""
    out, last = [], None
    ops = list(pickletools.genops(data))
    for k, (info, arg, pos) in enumerate(ops):
        end = ops[k + 1][2] if k + 1 < len(ops) else pos + 1
        out.append([info.name, arg, data[pos:end]])
        last = info.name
    assert last == "STOP"
    return out


def _string_op(name: str) -> bool:
    return name in ("SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8", "UNICODE", "STRING", "BINSTRING",
                    "SHORT_BINSTRING")


def mutate_structure(rng: random.Random, ctx: Context, payload: bytes, npy: bool) -> bytes:
    ops = _ops(payload)
    if rng.random() < 0.9:
        ops = [o for o in ops if o[0] != "FRAME"]
    for _ in range(rng.choice([1, 1, 2, 3])):
        r = rng.random()
        idx = lambda pred: [k for k, o in enumerate(ops) if pred(o)]  # noqa: E731
        if r < 0.14:  # a global renamed
            cands = idx(lambda o: o[0] in ("GLOBAL", "INST", "STACK_GLOBAL"))
            if not cands:
                continue
            k = rng.choice(cands)
            new = rng.choice(FORBIDDEN_GLOBALS + ALLOWED_GLOBALS)
            if ops[k][0] == "STACK_GLOBAL":
                strings = [j for j in range(k - 1, max(-1, k - 6), -1) if _string_op(ops[j][0])][:2]
                for j, text in zip(strings, (new[1], new[0])):
                    ops[j][2] = push(rng, text)
            else:
                module, _, name = ops[k][1].partition(" ")
                ops[k][2] = op(ops[k][0], new if rng.random() < 0.8 else (module, rng.choice(ctx.strings)))
        elif r < 0.3:  # a dtype spec (or byte order) swapped
            cands = idx(lambda o: _string_op(o[0]) and isinstance(o[1], str) and o[1] in _SPEC_LIKE)
            if not cands:
                continue
            k = rng.choice(cands)
            ops[k][2] = push(rng, rng.choice(DTYPE_SPECS + ["<", ">", "|", "=", "x"]))
        elif r < 0.45:  # a number set to an extreme: shape, version, elsize, alignment, flags
            cands = idx(lambda o: o[0] in ("BININT1", "BININT2", "BININT", "LONG1", "INT", "LONG"))
            if not cands:
                continue
            k = rng.choice(cands)
            ops[k][2] = push(rng, rng.choice([random_int(rng), 0, 1, 63, -1, 2**31 - 1, 10**12]))
        elif r < 0.57:  # data of the wrong length or content
            cands = idx(lambda o: o[0] in ("SHORT_BINBYTES", "BINBYTES", "BINBYTES8", "BYTEARRAY8")
                        or (_string_op(o[0]) and isinstance(o[1], str) and len(o[1]) > 4))
            if not cands:
                continue
            k = rng.choice(cands)
            arg = ops[k][1]
            arg = arg if isinstance(arg, (bytes, bytearray)) else _as_bytes(arg)
            new = rng.choice([arg[:rng.randrange(len(arg) + 1)], arg + bytes(rng.randint(1, 9)), POINTER * 4,
                              arg[:-8] + POINTER, b""])
            ops[k][2] = op(ops[k][0], new if ops[k][0] in ("SHORT_BINBYTES", "BINBYTES", "BINBYTES8",
                                                          "BYTEARRAY8") else new.decode("latin-1"))
        elif r < 0.65:  # a None (subdescr / names / fields of a dtype state) forged
            cands = idx(lambda o: o[0] == "NONE")
            if not cands:
                continue
            k = rng.choice(cands)
            forged = rng.choice([("a",), {"a": (random_dtype(rng, ctx, 0.0), 0)},
                                 (random_dtype(rng, ctx, 0.0), (2,)), random_value(rng, ctx)])
            ops[k][2] = push(rng, forged)
        elif r < 0.75:  # one argument-less opcode swapped for another
            cands = idx(lambda o: o[0] in NO_ARG_OPS)
            if not cands:
                continue
            ops[rng.choice(cands)][2] = op(rng.choice(NO_ARG_OPS))
        elif r < 0.87:  # a hostile fragment spliced in, replacing a value or kept on the stack
            k = rng.randrange(len(ops))
            frag = push(rng, random_value(rng, ctx))
            if rng.random() < 0.5:
                ops[k][2] = frag
            else:
                ops.insert(k, ["FRAGMENT", None, frag])
        elif r < 0.93:  # the array constructors swapped for direct calls
            cands = idx(lambda o: o[0] == "GLOBAL" or (_string_op(o[0]) and o[1] in ("_reconstruct", "_frombuffer",
                                                                                    "scalar")))
            if not cands:
                continue
            k = rng.choice(cands)
            ops[k][2] = op("GLOBAL", ("numpy", rng.choice(["ndarray", "frombuffer", "dtype"]))) \
                if ops[k][0] == "GLOBAL" else push(rng, rng.choice(["ndarray", "frombuffer"]))
        elif r < 0.97:  # an opcode deleted or duplicated
            k = rng.randrange(len(ops))
            if rng.random() < 0.5:
                del ops[k]
            else:
                ops.insert(k, list(ops[k]))
        else:  # memo indices scrambled
            cands = idx(lambda o: o[0] in ("BINPUT", "BINGET", "LONG_BINGET", "LONG_BINPUT", "GET", "PUT"))
            if not cands:
                continue
            k = rng.choice(cands)
            ops[k][2] = op(ops[k][0], rng.choice([0, 1, 5, 255, 2**32 - 1, 2**40 + 3]))
    return b"".join(o[2] for o in ops)


NPY_DESCRS = ["|O", "<f4", "<f8", "|b1", "|V8", [("a", "|O")], [("a", "<f8"), ("b", "|O")], "|S0", "<U0",
              "<M8[s]", "O", ("<f8", (10**9,)), [("a", "<f4", (2,))], "|u1", "<U2", ">U1", "|S3"]
NPY_SHAPES = [(), (1,), (0,), (3, 4), (10**12,), (-1,), (2**40, 2**40), (3, 4, 2), (2**63,)]


def gen_structure(rng: random.Random, ctx: Context, seeds: Seeds) -> tuple[str, bytes]:
    kind, data, header_len = rng.choice(seeds.files)
    if kind == "npy":
        header, payload = data[:header_len], data[header_len:]
        if rng.random() < 0.25 or not payload.startswith(b"\x80"):
            header = npy_header(rng.choice(NPY_DESCRS), rng.choice(NPY_SHAPES), rng.random() < 0.2)
            if payload.startswith(b"\x80") and rng.random() < 0.5:
                payload = mutate_structure(rng, ctx, payload, True)
            return kind, header + payload
        return kind, header + mutate_structure(rng, ctx, payload, True)
    return kind, mutate_structure(rng, ctx, data, False)


GENERATORS = {"opcodes": gen_opcodes, "bytes": gen_bytes, "structure": gen_structure}


@dataclass
class Case:
    generator: str
    kind: str
    data: bytes


def make_cases(n: int, seed: int, marker_dir: Path) -> list[Case]:
    """``n`` cases, split evenly between the generators; case k of a generator depends only on ``seed`` and k."""
    ctx, seeds = Context(marker_dir), Seeds.build()
    per = {name: n // len(GENERATORS) + (k < n % len(GENERATORS)) for k, name in enumerate(GENERATORS)}
    cases = []
    for name, gen in GENERATORS.items():
        rng = random.Random(f"{seed}:{name}")
        for _ in range(per[name]):
            kind, data = gen(rng, ctx, seeds)
            cases.append(Case(name, kind, data))
    return cases


# --- the crash-safe harness ----------------------------------------------------------------------------------------

_CAUSES = [  # (regular expression on the message, cause): how refusals came about, for the summary
    (r"^(APPENDS?|SETITEMS?|ADDITEMS) on|^BUILD on|\w+ with an odd number|OBJ without", "container / BUILD target"),
    (r"the pickled object array|an object array inside|object array of shape", "object holder check"),
    (r".*code points beyond U\+10FFFF", "U data beyond U+10FFFF"),
    (r"not a valid \.npy|\.npy header|truncated \.npy|unreadable \.npy", ".npy header / data size"),
    (r"truncated pickle", "truncated, or a length beyond the file"),
    (r"forbidden global", "forbidden global"),
    (r"\w+ may not call", "call of a non-allowed callable"),
    (r"(REDUCE|NEWOBJ|NEWOBJ_EX|INST|OBJ): |arguments must be a tuple|keyword arguments", "builtin call arguments"),
    (r"(structured/void|object|unsupported) dtype spec|numpy\.dtype\(|invalid dtype spec", "numpy.dtype arguments"),
    (r"dtype dtype\(.*unexpected dtype state", "forged dtype state"),
    (r"_reconstruct", "_reconstruct arguments"),
    (r"ndarray|BUILD on an array", "array state (dtype, shape, data length)"),
    (r"numpy scalar", "numpy scalar arguments"),
    (r"_frombuffer", "_frombuffer arguments"),
    (r"_codecs\.encode", "_codecs.encode arguments"),
    (r"malformed pickle: stack or mark", "wrapped IndexError (stack/mark underflow)"),
    (r"malformed pickle: nested", "wrapped RecursionError"),
    (r"ran out of memory", "wrapped MemoryError"),
    (r"malformed pickle: ", "the pure unpickler's own checks (memo, frames, STACK_GLOBAL)"),
    (r"(truncated or )?malformed pickle \((\w+)", None),  # wrapped <exception type>
    (r"opcode \w+ is not allowed|unknown opcode|persistent ids", "refused / unknown opcode"),
    (r"a new frame begins", "the pure unpickler's own checks (memo, frames, STACK_GLOBAL)"),
    (r"dict key or set member|more than \d+ dict keys", "dict key / set member bound"),
    (r"builds far more data", "work budget"),
    (r"with a \d+-character number|LONG4 of|index .* out of range|negative length", "number / memo index bound"),
]


def _cause(detail: str) -> str:
    for pattern, cause in _CAUSES:
        m = re.match(pattern, detail) or (re.search(pattern, detail) if cause is not None else None)
        if m:
            return cause or f"wrapped {'struct.error' if m.group(2) == 'error' else m.group(2)}"
    return "other: " + " ".join(detail.split()[:4])


@dataclass
class Report:
    outcomes: dict = field(default_factory=lambda: collections.defaultdict(collections.Counter))
    causes: collections.Counter = field(default_factory=collections.Counter)
    failures: list = field(default_factory=list)
    seconds: float = 0.0

    def add(self, case: Case, outcome: str, detail: str) -> None:
        self.outcomes[case.generator][outcome] += 1
        if outcome.startswith("FAIL:"):
            self.failures.append(f"{outcome} [{case.generator} {case.kind}] {detail}\n  input hex: {case.data.hex()}")
        elif outcome != "loaded":
            self.causes[f"{outcome}: {_cause(detail)}"] += 1

    def summary(self) -> str:
        lines = [f"{sum(sum(c.values()) for c in self.outcomes.values())} cases in {self.seconds:.1f} s, "
                 f"{len(self.failures)} findings"]
        for gen, counts in sorted(self.outcomes.items()):
            lines.append(f"  {gen}: {sum(counts.values())} cases, " + ", ".join(
                f"{k} {v}" for k, v in sorted(counts.items())))
        lines.append("  refusals by cause:")
        lines += [f"    {v:6d}  {k}" for k, v in self.causes.most_common()]
        return "\n".join(lines)

    def failure_text(self, limit: int = 20) -> str:
        more = f"\n... and {len(self.failures) - limit} more" if len(self.failures) > limit else ""
        return "\n".join(self.failures[:limit]) + more


def _run_child(module: Path, cases: list[Case], root: Path, marker_dir: Path, timeout: float):
    """Results {index: (outcome, detail)} and why the child stopped early (None: it finished)."""
    root.mkdir(parents=True, exist_ok=True)
    cases_file = root / "cases.bin"
    child.write_cases(str(cases_file), [(c.kind, c.data) for c in cases])
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    try:
        proc = subprocess.run([sys.executable, str(CHILD), str(module), str(cases_file), str(marker_dir), str(root)],
                              capture_output=True, timeout=timeout, env=env, cwd=root)
        stdout, status = proc.stdout, (None if proc.returncode == 0 else
                                       f"killed by signal {-proc.returncode}" if proc.returncode < 0 else
                                       f"exit status {proc.returncode}: {proc.stderr.decode(errors='replace')[-400:]}")
    except subprocess.TimeoutExpired as exc:
        stdout, status = exc.stdout or b"", f"hung past {timeout:.0f} s"
    results = {}
    for line in stdout.decode(errors="replace").splitlines():
        try:
            index, outcome, detail, _ = json.loads(line)
        except ValueError:
            continue
        results[index] = (outcome, detail)
    if status is None and len(results) != len(cases):
        status = f"reported {len(results)} of {len(cases)} cases"
    return results, status


def fuzz(cases: list[Case], work: Path, module: Path = MODULE, batch: int = BATCH,
         batch_timeout: float = BATCH_TIMEOUT_S, case_timeout: float = CASE_TIMEOUT_S) -> Report:
    """Run ``cases`` in child processes, ``WORKERS`` at a time; a child that dies (signal, hang) has the case it
    died on re-run alone, and the rest of its batch in a fresh child."""
    report, start = Report(), time.monotonic()
    marker_dir = work / "marker"
    marker_dir.mkdir(parents=True, exist_ok=True)
    batches = [cases[i:i + batch] for i in range(0, len(cases), batch)]

    def run_batch(k: int):
        # The child reports each case before starting the next, so the first case without a report is the one it
        # died on: that case alone, in a fresh child, says whether it crashes by itself; then the rest of the batch.
        pending, out = list(batches[k]), []
        while pending:
            results, status = _run_child(module, pending, work / f"b{k}_{len(out)}", marker_dir, batch_timeout)
            out += [(case, *results[i]) for i, case in enumerate(pending) if i in results]
            if status is None:
                break
            first = min(set(range(len(pending))) - set(results))
            suspect = pending[first]
            alone, why = _run_child(module, [suspect], work / f"b{k}_{len(out)}_alone", marker_dir, case_timeout)
            if why is not None:
                out.append((suspect, "FAIL:crash", f"the child {why}"))
            else:  # delayed damage: the cases before it, one by one
                culprits = [case for case in pending[:first]
                            if _run_child(module, [case], work / f"b{k}_{len(out)}_one", marker_dir, case_timeout)[1]]
                out.append((suspect, "FAIL:crash", f"the batch's child {status} on this case, which alone gives "
                            f"{alone[0][0]}; earlier cases that crash alone: {[c.data.hex() for c in culprits]}"))
            pending = pending[first + 1:]
        return out

    with concurrent.futures.ThreadPoolExecutor(WORKERS) as pool:
        for outs in pool.map(run_batch, range(len(batches))):
            for case, outcome, detail in outs:
                report.add(case, outcome, detail)
    leftovers = sorted(os.listdir(marker_dir))
    if leftovers:
        report.failures.append(f"FAIL:code marker files left behind: {leftovers}")
    report.seconds = time.monotonic() - start
    return report


# --- tests ---------------------------------------------------------------------------------------------------------

def _check(report: Report) -> None:
    text = report.summary()
    print(text)
    assert not report.failures, f"{len(report.failures)} findings:\n{report.failure_text()}\n{text}"


def _reference_load(kind: str, data: bytes):
    # The seeds are ours: numpy's own (unsafe) loaders say what they hold.
    return np.load(io.BytesIO(data), allow_pickle=True) if kind == "npy" else pickle.loads(data)


def _assert_same(out, ref) -> None:
    if isinstance(ref, np.ndarray) and ref.dtype.hasobject:
        ref = ref.item()
    assert type(out) is type(ref)
    if isinstance(ref, np.ndarray) or isinstance(ref, np.generic):
        np.testing.assert_array_equal(out, ref)
        assert out.dtype.str == ref.dtype.str
    elif isinstance(ref, dict):
        assert list(out) == list(ref)
        for key in ref:
            _assert_same(out[key], ref[key])
    elif isinstance(ref, (list, tuple)):
        assert len(out) == len(ref)
        for a, b in zip(out, ref):
            _assert_same(a, b)
    else:
        assert out == ref


def test_seed_files_load_as_numpy_loads_them(tmp_path):
    """The mutations start from files the loaders read as numpy's own loaders do (else the fuzzing would test
    nothing): Kubric-like .npy dicts, plain .npy arrays, TAP-Vid-like pickles at protocols 0-5, with float16 and
    non-native byte orders."""
    from vggt_ft.data.safe_pickle import safe_load_npy_pickle, safe_load_pickle

    for k, (kind, data, _) in enumerate(Seeds.build().files):
        path = tmp_path / f"seed{k}.{kind}"
        path.write_bytes(data)
        out = (safe_load_npy_pickle if kind == "npy" else safe_load_pickle)(path)
        _assert_same(out, _reference_load(kind, data))


def _digest(cases: list[Case]) -> str:
    import hashlib

    return hashlib.sha256(b"".join(c.generator.encode() + c.kind.encode() + c.data for c in cases)).hexdigest()


def test_generators_are_deterministic(tmp_path):
    """Case k of a generator depends only on the seed and k: not on the number of cases, nor on the process (string
    hashes, and so set order, change with PYTHONHASHSEED)."""
    a = make_cases(60, 1, tmp_path)
    b = make_cases(90, 1, tmp_path)
    by_gen = lambda cases: {g: [c.data for c in cases if c.generator == g][:20] for g in GENERATORS}  # noqa: E731
    assert by_gen(a) == by_gen(b)
    assert len({c.data for c in a}) > 50  # and varied
    code = (f"import importlib.util, sys; from pathlib import Path; spec = importlib.util.spec_from_file_location("
            f"'fuzz', {str(Path(__file__))!r}); m = importlib.util.module_from_spec(spec); sys.modules['fuzz'] = m; "
            f"spec.loader.exec_module(m); print(m._digest(m.make_cases(300, 1, Path({str(tmp_path)!r}))))")
    for hash_seed in ("1", "2"):
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                             env=dict(os.environ, PYTHONHASHSEED=hash_seed))
        assert out.returncode == 0, out.stderr
        assert out.stdout.strip() == _digest(make_cases(300, 1, tmp_path))


def test_fuzz(tmp_path):
    """Thousands of seeded cases (``VGGT_FT_FUZZ_CASES`` for more): no crash, no code, only clear errors."""
    n = int(os.environ.get("VGGT_FT_FUZZ_CASES", DEFAULT_CASES))
    seed = int(os.environ.get("VGGT_FT_FUZZ_SEED", 0))
    _check(fuzz(make_cases(n, seed, tmp_path / "marker"), tmp_path))


@pytest.mark.slow
def test_fuzz_many(tmp_path):
    _check(fuzz(make_cases(SLOW_CASES, 7919, tmp_path / "marker"), tmp_path))


def _hostile_corpus(marker_dir: Path) -> dict[str, tuple[str, bytes]]:
    """Hand-made inputs for what random generation rarely hits: allocation bombs, hash flooding, deep nesting."""
    rng = random.Random(0)
    rec = (f"{CORE}.multiarray", "_reconstruct")
    nd = Raw(op("GLOBAL", ("numpy", "ndarray")))
    dt = lambda spec: Raw(bytes(call(rng, ("numpy", "dtype"), (spec, False, True), how="REDUCE")))  # noqa: E731
    big = 10**12
    memo_mb = op("PROTO", 4) + op("BINBYTES", b"x" * (1 << 20)) + op("BINPUT", 0)
    copy_bomb = memo_mb + op("EMPTY_LIST") + op("MARK") + (
        op("GLOBAL", ("builtins", "bytearray")) + op("BINGET", 0) + op("TUPLE1") + op("REDUCE")) * 4000 + \
        op("APPENDS") + op("STOP")
    p = (1 << 61) - 1
    collide = op("PROTO", 2) + op("EMPTY_DICT") + op("MARK") + b"".join(
        op("LONG1", 1 + k * p) + op("NONE") for k in range(40000)) + op("SETITEMS") + op("STOP")
    key = op("BININT1", 1) + (op("DUP") + op("TUPLE2")) * 80  # hash(key) would visit 2**80 nodes
    tuple_dag = op("PROTO", 2) + op("EMPTY_DICT") + key + op("NONE") + op("SETITEM") + op("STOP")
    holder = bytes(call(rng, rec, (nd, (0,), b"b"), how="REDUCE"))
    inner = Raw(holder + push(rng, (1, (), dt("O8"), False, [1])) + op("BUILD"))
    self_holder = np.empty((), dtype=object)  # {"coords": <the holder itself>}
    self_holder[()] = {"coords": self_holder}
    return {
        "binbytes8_1e12": ("pkl", op("PROTO", 4) + b"\x8e" + struct.pack("<Q", big) + b"abc"),
        "binunicode8_1e12": ("pkl", op("PROTO", 4) + b"\x8d" + struct.pack("<Q", big) + b"abc"),
        "bytearray8_1e12": ("pkl", op("PROTO", 5) + b"\x96" + struct.pack("<Q", big) + b"abc"),
        "frame_1e12": ("pkl", op("PROTO", 4) + b"\x95" + struct.pack("<Q", big) + b"N."),
        "binbytes_4g": ("npy", npy_header("|O", ()) + op("PROTO", 3) + b"B" + struct.pack("<I", 2**32 - 1) + b"x"),
        "long4_2g": ("pkl", op("PROTO", 2) + b"\x8b" + struct.pack("<i", 2**31 - 1) + b"x"),
        "bytes_of_1e12": ("pkl", bytes(call(rng, ("builtins", "bytes"), (big,), how="REDUCE")) + op("STOP")),
        "bytearray_of_1e12": ("pkl", bytes(call(rng, ("builtins", "bytearray"), (big,), how="NEWOBJ")) + op("STOP")),
        "reconstruct_1e12": ("pkl", bytes(call(rng, rec, (nd, (big,), b"b"), how="REDUCE")) + op("STOP")),
        "reconstruct_1e6x1e6_f8": ("pkl", bytes(call(rng, rec, (nd, (10**6, 10**6), dt("f8")))) + op("STOP")),
        "array_1e12_elements": ("pkl", holder + push(rng, (1, (big,), dt("f8"), False, b"x" * 8)) + op("BUILD")
                                + op("STOP")),
        "unicode_dtype_1e9": ("pkl", holder + push(rng, (1, (10,), dt("U999999999"), False, b"")) + op("BUILD")
                              + op("STOP")),
        "scalar_of_1e9": ("pkl", bytes(call(rng, (f"{CORE}.multiarray", "scalar"), (dt("S999999999"), b"x")))
                          + op("STOP")),
        "copy_bomb_4gb": ("pkl", copy_bomb),
        "colliding_int_keys": ("pkl", collide),
        "exponential_tuple_key": ("pkl", tuple_dag),
        "deep_tuple_key": ("pkl", op("PROTO", 2) + op("EMPTY_DICT") + op("NONE") + op("TUPLE1") * 500000
                           + op("NONE") + op("SETITEM") + op("STOP")),
        "deep_frozenset_member": ("pkl", op("PROTO", 4) + op("MARK") + op("NONE") + op("TUPLE1") * 500000
                                  + op("FROZENSET") + op("STOP")),
        # loads (a list nested 300k deep is no error), and must not crash when freed
        "deep_list": ("pkl", op("PROTO", 2) + op("EMPTY_LIST") * 300000 + op("APPEND") * 299999 + op("STOP")),
        "deep_dict": ("pkl", op("PROTO", 2) + (op("EMPTY_DICT") + op("NONE")) * 300000 + op("POP")
                      + op("SETITEM") * 299999 + op("STOP")),
        "nested_object_holders": ("npy", npy_header("|O", ()) + op("PROTO", 3) + holder + push(
            rng, (1, (), dt("O8"), False, [inner])) + op("BUILD") + op("STOP")),
        "holder_inside_its_own_dict": ("npy", npy_header("|O", ()) + pickle.dumps(self_holder, protocol=3)),
        "int_text_1e6_digits": ("pkl", b"I" + b"7" * 10**6 + b"\n."),
        "put_colliding_indices": ("pkl", op("NONE") + b"".join(b"p%d\n" % (1 + k * p) for k in range(20000))
                                  + op("STOP")),
        "codecs_other_error_handler": ("pkl", bytes(call(rng, ("_codecs", "encode"), ("\u20ac", "latin1",
                                                                                     "namereplace"))) + op("STOP")),
        "os_system_by_inst": ("pkl", op("MARK") + push(rng, f"touch {marker_dir / MARKER_NAME}")
                              + op("INST", ("os", "system")) + op("STOP")),
        "ext1_registered": ("pkl", op("PROTO", 2) + op("EXT1", 1) + op("STOP")),
    }


def test_hostile_corpus(tmp_path):
    """Allocation bombs (lengths of 10**12 bytes must fail before allocating: the child runs under a 4 GiB
    address-space limit and a MemoryError is a finding), hash flooding, deep nesting: each refused, quickly."""
    corpus = _hostile_corpus(tmp_path / "marker")
    cases = [Case(name, kind, data) for name, (kind, data) in corpus.items()]
    report = fuzz(cases, tmp_path, batch=len(cases))
    for name in corpus:
        counts = report.outcomes[name]
        assert counts.get("loaded", 0) == 0 or name in ("deep_list", "deep_dict"), (name, counts)
    _check(report)


def test_harness_finds_a_crash_and_a_hang(tmp_path):
    """The harness itself: a loader that segfaults on one input and hangs on another is reported, input in hex."""
    fake = tmp_path / "fake_safe_pickle.py"
    fake.write_text(
        "import ctypes, pickle, time\n"
        "def safe_load_pickle(path):\n"
        "    data = open(path, 'rb').read()\n"
        "    if b'CRASH' in data:\n"
        "        ctypes.string_at(0)\n"
        "    if b'HANG' in data:\n"
        "        time.sleep(60)\n"
        "    raise pickle.UnpicklingError(f'{path}: refused')\n"
        "safe_load_npy_pickle = safe_load_pickle\n")
    cases = [Case("t", "pkl", data) for data in (b"fine", b"xxCRASHxx", b"ok", b"HANG", b"also fine")]
    report = fuzz(cases, tmp_path, module=fake, batch=5, batch_timeout=6, case_timeout=3)
    text = "\n".join(report.failures)
    assert report.outcomes["t"]["UnpicklingError"] == 3, report.outcomes
    assert "FAIL:crash" in text and b"xxCRASHxx".hex() in text and "signal 11" in text, text
    assert "hung past" in text and b"HANG".hex() in text, text
