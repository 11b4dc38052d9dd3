"""Child process of tests/test_pickle_fuzz.py: loads fuzz cases with the safe loaders and reports each outcome.

Usage: ``python _pickle_fuzz_child.py MODULE CASES MARKER_DIR WORK_DIR``. ``MODULE`` is the path of the module
under test (loaded by path, so that a child needs numpy but not torch); ``CASES`` holds the cases as written by
``write_cases``. One JSON line per case goes to stdout, flushed before the next case starts, so that the parent
knows how far a child got when it died: ``[index, outcome, detail, seconds]``. Outcomes ``loaded``,
``UnpicklingError`` and ``ValueError`` are fine; anything starting with ``FAIL:`` is a finding.

Runs under an address-space limit: a loader that tries to allocate what a length field asks for gets a
MemoryError (reported as a finding) rather than taking the machine's memory.
"""

from __future__ import annotations

import gc
import importlib.util
import json
import os
import pickle
import resource
import struct
import sys
import time

import numpy as np

MEMORY_LIMIT = 4 << 30
SLOW_CASE_S = 5.0
TOUCH_LIMIT = 64 << 20  # array bytes read back from each loaded array (to hit a bogus data pointer, if any)


def write_cases(path: str, cases: list[tuple[str, bytes]]) -> None:
    """``cases``: (kind, data) with kind "pkl" (safe_load_pickle) or "npy" (safe_load_npy_pickle)."""
    with open(path, "wb") as f:
        for kind, data in cases:
            f.write(kind.encode("ascii")[:3] + struct.pack("<Q", len(data)) + data)


def read_cases(path: str) -> list[tuple[str, bytes]]:
    out = []
    with open(path, "rb") as f:
        blob = f.read()
    pos = 0
    while pos < len(blob):
        kind = blob[pos:pos + 3].decode("ascii")
        (n,) = struct.unpack("<Q", blob[pos + 3:pos + 11])
        out.append((kind, blob[pos + 11:pos + 11 + n]))
        pos += 11 + n
    return out


def _load_module(path: str):
    spec = importlib.util.spec_from_file_location("safe_pickle_under_test", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class _OutputChecker:
    """Walks what a loader returned (iteratively, each object once: a pickle may return an exponential DAG or a
    list nested a million deep) and says what, if anything, is not an allowed type."""

    SCALARS = (str, bytes, bytearray, int, float, bool, type(None), complex, slice)

    def __init__(self, mod) -> None:
        self.mod = mod
        unpickler_cls = getattr(mod, "SafeUnpickler", None)
        self.wrappers = {getattr(unpickler_cls, name, None) for name in ("_dtype", "_reconstruct", "_scalar",
                                                                         "_frombuffer")} - {None}
        self.value_types = {np.ndarray, *getattr(mod, "_BUILTIN_TYPES", ()),
                            *getattr(mod, "_TYPED_DTYPES", {}).values()}
        self.has_object = getattr(mod, "_dtype_has_object", lambda dt: dt.hasobject)

    def problem(self, out) -> str | None:
        seen: set[int] = set()
        todo = [out]
        while todo:
            obj = todo.pop()
            if id(obj) in seen:
                continue
            seen.add(id(obj))
            t = type(obj)
            if t in self.SCALARS:
                continue
            if t in (list, tuple, set, frozenset):
                todo.extend(obj)
            elif t is dict:
                todo.extend(obj.keys())
                todo.extend(obj.values())
            elif t is np.ndarray:
                if self.has_object(obj.dtype) or obj.dtype.hasobject:
                    return f"object array of shape {obj.shape}"
                if obj.nbytes <= TOUCH_LIMIT:
                    obj.tobytes()
                if obj.size <= 4096:
                    obj.tolist()  # every item readable (a U item beyond U+10FFFF is not)
            elif isinstance(obj, np.generic):
                if isinstance(obj, (np.object_, np.void)) or obj.dtype.hasobject:
                    return f"numpy scalar of type {t.__name__}"
                obj.tobytes()
            elif isinstance(obj, np.dtype):
                # A dtype value is harmless unless it lies about holding objects (what made object arrays of raw
                # bytes possible); a plain object dtype can come out of a .npy payload, where "O" is allowed.
                if obj.fields is not None and self.has_object(obj):
                    return f"structured dtype with objects {obj!r}"
                if obj.flags != np.dtype(obj.str).flags:
                    return f"dtype {obj!r} with forged flags {obj.flags}"
            elif isinstance(obj, type):
                if obj not in self.value_types:
                    return f"class {obj!r}"
            elif obj is getattr(self.mod, "_latin1_encode", None):
                continue
            elif getattr(obj, "__func__", None) in self.wrappers:
                continue
            else:
                return f"object of type {t.__module__}.{t.__qualname__}"
        return None


def _describe(exc: BaseException) -> str:
    try:
        return f"{type(exc).__module__}.{type(exc).__qualname__}: {str(exc)[:300]}"
    except Exception:  # noqa: BLE001
        return type(exc).__qualname__


def run(module_path: str, cases_path: str, marker_dir: str, work_dir: str) -> None:
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    limit = MEMORY_LIMIT if hard == resource.RLIM_INFINITY else min(MEMORY_LIMIT, hard)
    resource.setrlimit(resource.RLIMIT_AS, (limit, hard))
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
    mod = _load_module(module_path)
    checker = _OutputChecker(mod)
    cases = read_cases(cases_path)
    for index, (kind, data) in enumerate(cases):
        path = os.path.join(work_dir, f"case{index}.{kind}")
        with open(path, "wb") as f:
            f.write(data)
        loader = mod.safe_load_npy_pickle if kind == "npy" else mod.safe_load_pickle
        detail = ""
        start = time.perf_counter()
        try:
            out = loader(path)
        except BaseException as exc:  # noqa: BLE001 - classifying is the point
            elapsed = time.perf_counter() - start
            msg = str(exc)
            if type(exc) not in (pickle.UnpicklingError, ValueError):
                outcome, detail = "FAIL:escaped", _describe(exc)
            elif not msg.startswith(f"{path}: "):
                outcome, detail = "FAIL:unnamed", _describe(exc)
            elif exc.__context__ is not None or exc.__cause__ is not None:
                outcome, detail = "FAIL:context", f"{_describe(exc)} (context {_describe(exc.__context__)})"
            elif ("MemoryError" in msg or "out of memory" in msg) and "not a valid .npy file" not in msg:
                # (Python's parser raises MemoryError on a deeply nested .npy header: at most 10 kB, no allocation.)
                outcome, detail = "FAIL:memory", _describe(exc)
            else:
                outcome, detail = type(exc).__name__, msg[len(path) + 2:][:160]
            del exc
        else:
            elapsed = time.perf_counter() - start
            try:
                problem = checker.problem(out)
            except BaseException as exc:  # noqa: BLE001
                problem = f"reading the output raised {_describe(exc)}"
            outcome, detail = ("FAIL:output", problem) if problem else ("loaded", type(out).__name__)
            del out
        os.remove(path)
        if os.listdir(marker_dir):
            outcome, detail = "FAIL:code", f"payload created {sorted(os.listdir(marker_dir))} ({outcome}: {detail})"
            for name in os.listdir(marker_dir):
                os.remove(os.path.join(marker_dir, name))
        if elapsed > SLOW_CASE_S and not outcome.startswith("FAIL:"):
            outcome, detail = "FAIL:slow", f"{elapsed:.1f} s ({outcome}: {detail})"
        if index % 64 == 63:
            gc.collect()
        sys.stdout.write(json.dumps([index, outcome, detail, round(elapsed, 4)]) + "\n")
        sys.stdout.flush()


if __name__ == "__main__":
    run(*sys.argv[1:5])
