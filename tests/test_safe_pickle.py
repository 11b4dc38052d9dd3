"""Safe unpickling: TAP-Vid-like pickles and Kubric-like .npy round-trip; code-running pickles are refused."""

from __future__ import annotations

import importlib
import io
import os
import pickle
import pickletools
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vggt_ft.data.safe_pickle import safe_load_npy_pickle, safe_load_pickle


def _video(rng, n=3, t=4):
    return {
        "video": rng.integers(0, 255, size=(t, 8, 10, 3), dtype=np.uint8),
        "points": rng.random((n, t, 2)).astype(np.float32),
        "occluded": rng.random((n, t)) < 0.3,
    }


class _WritesFile:
    """Unpickling this would create ``self.path`` (the side effect the safe loaders must prevent)."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


class _RunsShell:
    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (os.system, (f"touch {self.path}",))


def _assert_videos_equal(a, b):
    assert sorted(a) == sorted(b)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
        assert a[key].dtype == b[key].dtype


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_dict_of_videos_round_trips(tmp_path, protocol):
    rng = np.random.default_rng(0)
    data = {"bear": _video(rng), "car": _video(rng, n=2)}
    path = tmp_path / "davis.pkl"
    path.write_bytes(pickle.dumps(data, protocol=protocol))
    out = safe_load_pickle(path)
    assert list(out) == ["bear", "car"]
    for name in data:
        _assert_videos_equal(data[name], out[name])


def test_list_with_jpeg_bytes_and_scalars_round_trips(tmp_path):
    rng = np.random.default_rng(1)
    video = _video(rng)
    video["video"] = [b"\xff\xd8fake-jpeg\x00\x01", b"\xff\xd8second"]
    data = [video, {"x": np.float32(2.5), "n": 3, "s": "text", "t": (1, 2.0), "set": {1, 2}, "c": 1 + 2j}]
    for protocol in (2, 4):
        out = safe_load_pickle(io.BytesIO(pickle.dumps(data, protocol=protocol)))
        assert out[0]["video"] == video["video"]
        np.testing.assert_array_equal(out[0]["points"], video["points"])
        assert out[1] == data[1]
        assert isinstance(out[1]["x"], np.float32)


def test_numpy1_module_names_resolve():
    # Pickles written by numpy 1.x name numpy.core.multiarray, not numpy._core.
    arr = np.arange(6, dtype=np.int16).reshape(2, 3)
    blob = pickle.dumps(arr, protocol=2).replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
    np.testing.assert_array_equal(safe_load_pickle(io.BytesIO(blob)), arr)


@pytest.mark.parametrize("payload_cls", [_WritesFile, _RunsShell])
def test_malicious_pickle_is_refused_without_side_effect(tmp_path, payload_cls):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"video": payload_cls(marker)}))
    with pytest.raises(pickle.UnpicklingError) as err:
        safe_load_pickle(path)
    msg = str(err.value)
    assert str(path) in msg
    assert ("builtins.open" in msg or "io.open" in msg) if payload_cls is _WritesFile else ("system" in msg)
    assert not marker.exists()


def test_codecs_encode_only_latin1(tmp_path):
    # A protocol-2 style call of _codecs.encode with another codec is refused (it would import codec modules).
    blob = b"c_codecs\nencode\n(X\x03\x00\x00\x00abcX\x05\x00\x00\x00rot13tR."
    with pytest.raises(pickle.UnpicklingError, match="latin1"):
        safe_load_pickle(io.BytesIO(blob))


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.pkl"):
        safe_load_pickle(tmp_path / "nope.pkl")
    with pytest.raises(FileNotFoundError, match="nope.npy"):
        safe_load_npy_pickle(tmp_path / "nope.npy")


def test_npy_dict_round_trips(tmp_path):
    rng = np.random.default_rng(2)
    annot = {"coords": rng.random((5, 6, 2)).astype(np.float32) * 512, "visibility": rng.random((5, 6)) < 0.5}
    path = tmp_path / "seq.npy"
    np.save(path, annot)  # what Kubric's export does: a 0-d object array holding the dict
    out = safe_load_npy_pickle(path)
    assert isinstance(out, dict)
    np.testing.assert_array_equal(out["coords"], annot["coords"])
    np.testing.assert_array_equal(out["visibility"], annot["visibility"])


def test_npy_plain_array_round_trips(tmp_path):
    arr = np.arange(12, dtype=np.float64).reshape(3, 4)
    np.save(tmp_path / "a.npy", arr)
    np.testing.assert_array_equal(safe_load_npy_pickle(tmp_path / "a.npy"), arr)


def test_npy_rejects_object_arrays_that_are_not_a_dict(tmp_path):
    np.save(tmp_path / "l.npy", np.array([1, "a", None], dtype=object))
    with pytest.raises(ValueError, match="0-d object array"):
        safe_load_npy_pickle(tmp_path / "l.npy")
    np.save(tmp_path / "s.npy", np.array("just a string", dtype=object))
    with pytest.raises(ValueError, match="expected a dict"):
        safe_load_npy_pickle(tmp_path / "s.npy")
    (tmp_path / "bad.npy").write_bytes(b"not an npy file at all")
    with pytest.raises(ValueError, match="bad.npy"):
        safe_load_npy_pickle(tmp_path / "bad.npy")


@pytest.mark.parametrize("payload_cls", [_WritesFile, _RunsShell])
def test_malicious_npy_is_refused_without_side_effect(tmp_path, payload_cls):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.npy"
    holder = np.empty((), dtype=object)
    holder[()] = {"coords": payload_cls(marker)}
    np.save(path, holder, allow_pickle=True)
    assert not marker.exists()
    with pytest.raises(pickle.UnpicklingError, match="forbidden global") as err:
        safe_load_npy_pickle(path)
    assert str(path) in str(err.value)
    assert not marker.exists()
    # The unsafe loader really would run it: the fixture is a genuine attack.
    np.load(path, allow_pickle=True)
    assert marker.exists()


# --- Crafted pickles that forge numpy dtype state (security review) -------------------------------------------------
#
# pickle's BUILD used to call ``numpy.dtype.__setstate__``, whose ``flags`` field is taken as given: an object dtype
# (or a structured dtype with an object field) with ``flags=0`` makes numpy accept raw bytes as item contents that
# are later read as ``PyObject*``. Each payload is loaded in a child process, so that a segfault shows up as a failing
# return code rather than killing pytest; the child exits 0 only when the loader refused the file.

_REPO = Path(__file__).resolve().parents[1]
_POINTER = struct.pack("<Q", 0x4141414141414140)  # a pointer the attacker chose
_CORE = "numpy._core" if hasattr(np, "_core") else "numpy.core"
# The child loads safe_pickle.py by path (it needs only numpy): importing the vggt_ft.data package would pull in
# torch for every child.
_CHILD = """
import importlib.util, pickle, sys
spec = importlib.util.spec_from_file_location("safe_pickle_under_test", sys.argv[3])
mod = importlib.util.module_from_spec(spec)
spec.loader.exec_module(mod)
loader = mod.safe_load_npy_pickle if sys.argv[1] == "npy" else mod.safe_load_pickle
try:
    out = loader(sys.argv[2])
except (pickle.UnpicklingError, ValueError) as exc:
    print("REFUSED:", exc)
    sys.exit(0)
print("LOADED:", repr(out)[:200])  # touch what came back (the crash would be here or at exit)
sys.exit(3)
"""


def _run_child(kind: str, path) -> subprocess.CompletedProcess:
    module = _REPO / "vggt_ft" / "data" / "safe_pickle.py"
    return subprocess.run([sys.executable, "-c", _CHILD, kind, str(path), str(module)], capture_output=True,
                          text=True, timeout=120, cwd=_REPO)


def _global(module: str, name: str):
    mod = importlib.import_module(module)
    return getattr(mod, name)


class _ForgedDtype:
    """Pickles as ``numpy.dtype(spec)`` + BUILD with a version-3 state claiming ``flags``."""

    def __init__(self, spec, fields=None, elsize=-1, flags=0):
        self.spec, self.fields, self.elsize, self.flags = spec, fields, elsize, flags

    def __reduce__(self):
        names = tuple(self.fields) if self.fields else None
        order = "|" if self.spec[0] in "OV" else "<"
        return (np.dtype, (self.spec, False, True),
                (3, order, None, names, self.fields, self.elsize, 1 if self.fields else -1, self.flags))


class _RawArray:
    """Pickles as ``_reconstruct`` + BUILD with (shape, dtype, raw data), like ndarray.__reduce__."""

    def __init__(self, dtype, shape, data):
        self.dtype, self.shape, self.data = dtype, shape, data

    def __reduce__(self):
        return (_global(f"{_CORE}.multiarray", "_reconstruct"), (np.ndarray, (0,), b"b"),
                (1, self.shape, self.dtype, False, self.data))


class _Scalar:
    def __init__(self, dtype, data):
        self.dtype, self.data = dtype, data

    def __reduce__(self):
        return (_global(f"{_CORE}.multiarray", "scalar"), (self.dtype, self.data))


class _FromBuffer:
    def __init__(self, dtype, data, shape):
        self.dtype, self.data, self.shape = dtype, data, shape

    def __reduce__(self):
        return (_global(f"{_CORE}.numeric", "_frombuffer"), (self.data, self.dtype, self.shape, "C"))


def _stripped_object():
    return _ForgedDtype("O8", flags=0)


def _struct_with_object(fields=("a",)):
    layout = {"a": (np.dtype("O"), 0), "b": (np.dtype("<f8"), 8)}
    fields = {name: layout[name] for name in fields}
    return _ForgedDtype(f"V{8 * len(fields)}", fields=fields, elsize=8 * len(fields))


def _tapvid(points):
    t = 2
    return {"v": {"video": np.zeros((t, 8, 8, 3), np.uint8), "points": points, "occluded": np.zeros((1, t), bool)}}


_PKL_PAYLOADS = {
    # craft3: TAP-Vid "points" built from raw bytes with an object dtype whose flags say it holds no objects.
    "reconstruct_object_flags0": (lambda: _tapvid(_RawArray(_stripped_object(), (1, 2, 2), _POINTER * 4)), "O8"),
    # craft5: a numpy scalar of that dtype, read as a PyObject* inside the loader itself.
    "scalar_object_flags0": (lambda: {"x": _Scalar(_stripped_object(), _POINTER)}, "O8"),
    # craft / craft2: a structured dtype with an object field, flags 0.
    "structured_object_field": (lambda: {"points": _RawArray(_struct_with_object(), (1,), _POINTER)}, "V8"),
    "structured_object_and_float": (
        lambda: _tapvid(_RawArray(_struct_with_object(("a", "b")), (1, 2, 2), (_POINTER + bytes(8)) * 4)), "V16"),
    # protocol-5 style array from a buffer, with the flag-stripped object dtype.
    "frombuffer_object_flags0": (lambda: {"points": _FromBuffer(_stripped_object(), _POINTER * 4, (4,))}, "O8"),
}


@pytest.mark.parametrize("name", sorted(_PKL_PAYLOADS))
@pytest.mark.parametrize("protocol", [2, 4])
def test_forged_dtype_pickle_is_refused_in_subprocess(tmp_path, name, protocol):
    build, spec = _PKL_PAYLOADS[name]
    path = tmp_path / f"{name}.pkl"
    path.write_bytes(pickle.dumps(build(), protocol=protocol))
    proc = _run_child("pkl", path)
    assert proc.returncode == 0, f"child exited {proc.returncode}\nstdout: {proc.stdout}\nstderr: {proc.stderr}"
    assert proc.stdout.startswith("REFUSED:")
    assert str(path) in proc.stdout and repr(spec) in proc.stdout  # the file and the refused spec are named


def _write_npy_object_holder(path, payload_blob: bytes) -> None:
    """A ``.npy`` whose header says 0-d object array, followed by an arbitrary pickle."""
    with open(path, "wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "|O", "fortran_order": False, "shape": ()})
        f.write(payload_blob)


_NPY_PAYLOADS = {
    # the 0-d holder itself, made of raw bytes with a flag-stripped object dtype (O is allowed in .npy payloads)
    "holder_raw_bytes": lambda: _RawArray(_stripped_object(), (), _POINTER),
    # a genuine-looking holder dict whose "coords" is such an array
    "dict_with_raw_object_array": lambda: _RawArray(
        np.dtype("O"), (), [{"coords": _RawArray(_stripped_object(), (2, 2), _POINTER * 4)}]),
    "dict_with_object_scalar": lambda: {"coords": _Scalar(_stripped_object(), _POINTER)},
    "dict_with_frombuffer_object": lambda: {"coords": _FromBuffer(_stripped_object(), _POINTER * 2, (2,))},
    "dict_with_structured_object_field": lambda: {"coords": _RawArray(_struct_with_object(), (1,), _POINTER)},
    # a correctly flagged object array whose list is shorter than its shape: numpy copies without a bounds check
    "object_list_shorter_than_shape": lambda: _RawArray(np.dtype("O"), (100_000,), [{"coords": 1}]),
    # object dtype with raw bytes but honest flags (numpy itself refuses; so must we)
    "object_honest_flags_raw_bytes": lambda: _RawArray(np.dtype("O"), (), _POINTER),
}


@pytest.mark.parametrize("name", sorted(_NPY_PAYLOADS))
def test_forged_npy_payload_is_refused_in_subprocess(tmp_path, name):
    path = tmp_path / f"{name}.npy"
    _write_npy_object_holder(path, pickle.dumps(_NPY_PAYLOADS[name](), protocol=3))  # np.save uses protocol 3
    proc = _run_child("npy", path)
    assert proc.returncode == 0, f"child exited {proc.returncode}\nstdout: {proc.stdout}\nstderr: {proc.stderr}"
    assert proc.stdout.startswith("REFUSED:") and str(path) in proc.stdout


def test_forged_flags_on_plain_dtype_are_ignored_in_subprocess(tmp_path):
    # craft4: f8 whose state claims ITEM_REFCOUNT; numpy would DECREF the raw doubles when the array is freed.
    # The flags field is never applied, so the array is an ordinary float64 array.
    path = tmp_path / "drop.pkl"
    path.write_bytes(pickle.dumps([_RawArray(_ForgedDtype("f8", flags=1), (4,), _POINTER * 4), 1], protocol=2))
    proc = _run_child("pkl", path)
    assert proc.returncode == 3 and "LOADED" in proc.stdout, proc.stderr  # loaded, and the child exited cleanly
    arr, _ = safe_load_pickle(path)
    assert arr.dtype == np.float64 and arr.dtype.flags == np.dtype("f8").flags and not arr.dtype.hasobject


def _array_pickle_with_second_build(arr) -> bytes:
    # BUILD applied twice to the same array would free its data under any view taken in between.
    blob = pickle.dumps(arr, protocol=2)
    ops = list(pickletools.genops(blob))
    state_put = [arg for op, arg, _ in ops if op.name == "BINPUT"][-1]  # the state tuple, memoized before BUILD
    assert blob.endswith(b"b.")
    return blob[:-1] + b"h" + bytes([state_put]) + b"b."


def test_second_build_on_array_is_refused_in_subprocess(tmp_path):
    path = tmp_path / "twice.pkl"
    path.write_bytes(_array_pickle_with_second_build(np.arange(4.0)))
    proc = _run_child("pkl", path)
    assert proc.returncode == 0, proc.stderr
    assert "built twice" in proc.stdout


def test_array_data_must_match_its_shape():
    blob = pickle.dumps({"points": _RawArray(np.dtype("<f4"), (10,), bytes(8))}, protocol=2)
    with pytest.raises(pickle.UnpicklingError, match="expected 40 bytes"):
        safe_load_pickle(io.BytesIO(blob))


class _CallsNdarray:
    def __reduce__(self):
        return (np.ndarray, ((1,), np.dtype("f8"), b"\x00" * 8))


def test_reduce_may_only_call_allowed_constructors():
    # numpy.ndarray is allowed as _reconstruct's argument, not as something REDUCE may call.
    with pytest.raises(pickle.UnpicklingError, match="REDUCE may not call"):
        safe_load_pickle(io.BytesIO(pickle.dumps([_CallsNdarray()], protocol=2)))


def test_object_spec_refused_outside_npy_holder():
    blob = pickle.dumps({"points": np.array([1, "a"], dtype=object)}, protocol=4)
    with pytest.raises(pickle.UnpicklingError, match="object dtype spec 'O8'"):
        safe_load_pickle(io.BytesIO(blob))


def test_non_native_dtypes_shared_through_memo_match_the_c_unpickler():
    # BUILD replaces a non-native dtype by its byte-swapped copy (it does not mutate it in place as
    # dtype.__setstate__ would): memo references to it must see the copy. The arrays and dtypes must come back as
    # the C unpickler (plain pickle.loads) gives them: same values, same dtype strings.
    swapped = ">" if sys.byteorder == "little" else "<"
    dt = np.dtype(f"{swapped}f8")
    data = {"a": np.arange(3, dtype=dt), "b": np.arange(4, dtype=dt), "dts": [dt, dt],
            "u": np.array(["ab"], f"{swapped}U3"), "i": np.array([1, 2], f"{swapped}i4")[0]}
    for protocol in (2, 3, 4, 5):
        blob = pickle.dumps(data, protocol=protocol)
        assert blob.count(b"f8") == 1  # the dtype is pickled once, then referenced through the memo
        out, ref = safe_load_pickle(io.BytesIO(blob)), pickle.loads(blob)
        for key in ("a", "b", "u", "i"):
            np.testing.assert_array_equal(out[key], data[key])
            assert out[key].dtype.str == ref[key].dtype.str
        assert [d.str for d in out["dts"]] == [d.str for d in ref["dts"]] == [dt.str, dt.str]


def test_empty_and_zero_d_arrays_round_trip():
    data = {"empty": np.zeros((0, 3), np.float32), "zero_d": np.array(2.5), "s": np.array([b"ab", b""]),
            "empty_bytes": b""}
    for protocol in (2, 3, 4, 5):
        out = safe_load_pickle(io.BytesIO(pickle.dumps(data, protocol=protocol)))
        for key in ("empty", "zero_d", "s"):
            np.testing.assert_array_equal(out[key], data[key])
            assert out[key].shape == data[key].shape and out[key].dtype == data[key].dtype
        assert out["empty_bytes"] == b""


# --- Every opcode that calls or builds goes through the same check (security issue: INST / OBJ) -------------------
#
# INST and OBJ used to reach the pure unpickler's ``_instantiate``, which calls ``klass(*args)`` for any class
# find_class returned, past the check guarding REDUCE and NEWOBJ: numpy.ndarray((), dtype('O'), buffer=b'AAAAAAAA')
# then built a 0-d object array whose item pointer came from the file (rc 139 in ``fit tracking``).

_DTYPE_O = b"cnumpy\ndtype\n(VO8\nI00\nI01\ntR"  # numpy.dtype('O8', False, True): allowed in .npy payloads


def _bytes_arg(protocol: int, data: bytes) -> bytes:
    if protocol == 0:  # how protocols <= 2 write bytes: _codecs.encode(str, 'latin1')
        return b"c_codecs\nencode\n(V" + data + b"\nVlatin1\ntR"
    return b"C" + bytes([len(data)]) + data


def _ndarray_call(opcode: str, protocol: int, dtype: bytes = _DTYPE_O) -> bytes:
    head = b"" if protocol == 0 else b"\x80" + bytes([protocol])
    args = b")" + dtype + _bytes_arg(protocol, b"AAAAAAAA")  # ((), dtype, b'AAAAAAAA')
    if opcode == "INST":
        return head + b"(" + args + b"inumpy\nndarray\n."
    return head + b"(cnumpy\nndarray\n" + args + b"o."  # OBJ: MARK class args... OBJ


@pytest.mark.parametrize("protocol", [0, 2])
@pytest.mark.parametrize("opcode", ["INST", "OBJ"])
def test_ndarray_from_a_buffer_by_inst_or_obj_is_refused_in_subprocess(tmp_path, opcode, protocol):
    payload = _ndarray_call(opcode, protocol)
    npy = tmp_path / "seq.npy"
    _write_npy_object_holder(npy, payload)
    proc = _run_child("npy", npy)
    assert proc.returncode == 0, f"child exited {proc.returncode}\nstdout: {proc.stdout}\nstderr: {proc.stderr}"
    assert proc.stdout.startswith(f"REFUSED: {npy}: ")
    assert f"{opcode} may not call numpy.ndarray" in proc.stdout
    # The same pickle alone (no object dtypes outside .npy payloads), and with a plain dtype: numpy.ndarray is a
    # value for _reconstruct, never something a pickle may call.
    for name, blob in (("plain.pkl", payload), ("f8.pkl", _ndarray_call(opcode, protocol, b"cnumpy\ndtype\n(Vf8\ntR"))):
        pkl = tmp_path / name
        pkl.write_bytes(blob)
        proc = _run_child("pkl", pkl)
        assert proc.returncode == 0, f"child exited {proc.returncode}\nstdout: {proc.stdout}\nstderr: {proc.stderr}"
        assert proc.stdout.startswith(f"REFUSED: {pkl}: ")
    assert f"{opcode} may not call numpy.ndarray" in proc.stdout


def _assert_clean_refusal(err: pytest.ExceptionInfo, path, *fragments: str) -> str:
    exc = err.value
    assert type(exc) is pickle.UnpicklingError  # one type: not a subclass, not a KeyError / EOFError / ...
    msg = str(exc)
    assert msg.startswith(f"{path}: "), msg
    assert exc.__context__ is None and exc.__cause__ is None and exc.__suppress_context__, msg
    for fragment in fragments:
        assert fragment in msg, msg
    return msg


def test_forbidden_global_names_global_and_file_without_a_key_error_behind(tmp_path):
    # The CLI printed ``error: ('posix', 'system')``: it dug the KeyError out of __context__.
    path = tmp_path / "evil.pkl"
    path.write_bytes(b"cposix\nsystem\n(Vtouch pwned\ntR.")
    with pytest.raises(pickle.UnpicklingError) as err:
        safe_load_pickle(path)
    _assert_clean_refusal(err, path, "forbidden global 'posix.system'")
    npy = tmp_path / "evil.npy"
    _write_npy_object_holder(npy, b"cposix\nsystem\n(Vtouch pwned\ntR.")
    with pytest.raises(pickle.UnpicklingError) as err:
        safe_load_npy_pickle(npy)
    _assert_clean_refusal(err, npy, "forbidden global 'posix.system'")


_BIG = struct.pack("<Q", 10**12)

# Malformed or hostile pickles, each refused as one clean UnpicklingError saying what is wrong.
_MALFORMED = {
    "empty": (b"", "ends before its STOP"),
    "no_stop": (b"\x80\x02K\x01", "ends before its STOP"),
    "truncated_binbytes": (b"\x80\x03B\x10\x00\x00\x00abc", "BINBYTES wants 16 bytes, 3 left"),
    "truncated_binint": (b"\x80\x02J\x01\x00", "truncated"),
    "stack_underflow": (b"\x80\x02R.", "stack or mark underflow"),
    "mark_underflow": (b"\x80\x02t.", "stack or mark underflow"),
    "memo_miss": (b"\x80\x02h\x07.", "Memo value not found"),
    "unknown_opcode": (b"\x80\x02\xff.", "unknown opcode 0xff"),
    "bad_protocol": (b"\x80\x09N.", "unsupported pickle protocol"),
    "stack_global_not_str": (b"\x80\x04K\x01K\x02\x93.", "STACK_GLOBAL requires str"),
    "global_not_utf8": (b"c\xff\xfe\nx\n.", "UnicodeDecodeError"),
    "binbytes8_1e12": (b"\x80\x04\x8e" + _BIG + b"abc", "BINBYTES8 wants 1000000000000 bytes"),
    "bytearray8_1e12": (b"\x80\x05\x96" + _BIG + b"abc", "BYTEARRAY8 wants 1000000000000 bytes"),
    "binunicode8_1e12": (b"\x80\x04\x8d" + _BIG + b"abc", "BINUNICODE8 wants 1000000000000 bytes"),
    "frame_1e12": (b"\x80\x04\x95" + _BIG + b"N.", "FRAME wants 1000000000000 bytes"),
    "long4_2g": (b"\x80\x02\x8b\xff\xff\xff\x7fx", "LONG4 of 2147483647 bytes"),
    "int_text_1e5_digits": (b"I" + b"7" * 100_000 + b"\n.", "INT with a 100001-character number"),
    "bytes_of_1e12": (b"c__builtin__\nbytes\n(L1000000000000L\ntR.", "bytes(1000000000000,) is not allowed"),
    "bytearray_rot13": (b"c__builtin__\nbytearray\n(Vabc\nVrot13\ntR.", "bytearray('abc', 'rot13') is not allowed"),
    "codecs_error_handler": (b"c_codecs\nencode\n(Vabc\nVlatin1\nVnamereplace\ntR.", "only allowed on str with latin1"),
    "set_of_lists_by_newobj": (b"\x80\x02c__builtin__\nfrozenset\n]]a\x85\x81.", "malformed pickle (TypeError"),
    "newobj_ex_kwargs": (b"\x80\x04c__builtin__\nset\n)}\x8c\x01kK\x01s\x92.", "keyword arguments"),
    "dict_odd_items": (b"\x80\x02(K\x01d.", "odd number of items"),
    "append_to_dict": (b"\x80\x02}K\x01a.", "APPEND on <dict of 0> (only on a list)"),
    "setitem_on_list": (b"\x80\x02]K\x01K\x02s.", "SETITEM on [] (only on a dict)"),
    "setitem_on_bytearray": (b"\x80\x05\x96\x02" + bytes(7) + b"abK\x00K\x01s.", "SETITEM on bytearray"),
    "additems_to_frozenset": (b"\x80\x04(\x91(K\x01\x90.", "ADDITEMS on <frozenset of 0> (only on a set)"),
    "build_on_list": (b"\x80\x02]}b.", "BUILD on [] is not allowed"),
    "ext1": (b"\x80\x02\x82\x01.", "opcode EXT1 is not allowed"),
    "ext4": (b"\x80\x02\x84\x01\x00\x00\x00.", "opcode EXT4 is not allowed"),
    "next_buffer": (b"\x80\x05\x97.", "opcode NEXT_BUFFER is not allowed"),
    "readonly_buffer": (b"\x80\x05C\x01a\x98.", "opcode READONLY_BUFFER is not allowed"),
    "persid": (b"Pfoo\n.", "persistent ids are not allowed"),
    "binpersid": (b"\x80\x02K\x01Q.", "persistent ids are not allowed"),
    "inst_typed_dtype_class": (b"(inumpy.dtypes\nFloat32DType\n.", "INST may not call numpy.dtypes.Float32DType"),
    "obj_frombuffer": (b"(cnumpy\nfrombuffer\nC\x08AAAAAAAAo.", "forbidden global 'numpy.frombuffer'"),
    "reduce_args_not_tuple": (b"\x80\x02c__builtin__\nset\n]R.", "arguments must be a tuple"),
    "reconstruct_non_empty": (
        b"\x80\x02cnumpy.core.multiarray\n_reconstruct\ncnumpy\nndarray\nJ\x00\xca\x9a\x3b\x85C\x01b\x87R.",
        "only (numpy.ndarray, an empty shape, typecode)"),
    "put_huge_index": (b"Np99999999999999\n.", "PUT index 99999999999999 out of range"),
    "tuple_key_too_big": (b"\x80\x02}K\x01" + b"2\x86" * 20 + b"Ns.", "a tuple of more than 256 items"),
}


@pytest.mark.parametrize("name", sorted(_MALFORMED))
def test_malformed_pickle_is_one_clean_error(tmp_path, name):
    blob, fragment = _MALFORMED[name]
    path = tmp_path / f"{name}.pkl"
    path.write_bytes(blob)
    with pytest.raises(pickle.UnpicklingError) as err:
        safe_load_pickle(path)
    _assert_clean_refusal(err, path, fragment, "near pickle byte")


def test_registered_copyreg_extension_is_refused():
    # EXT1 hands out copyreg's cached object without asking find_class: one cached by an earlier (unsafe) load of
    # os.system would have come straight out.
    import copyreg

    code = 0x7FF3
    copyreg.add_extension("os", "system", code)
    try:
        assert pickle.loads(b"\x80\x02\x83" + struct.pack("<H", code) + b".") is os.system  # now cached
        with pytest.raises(pickle.UnpicklingError) as err:
            safe_load_pickle(io.BytesIO(b"\x80\x02\x83" + struct.pack("<H", code) + b"."))
        _assert_clean_refusal(err, "<stream>", "opcode EXT2 is not allowed")
    finally:
        copyreg.remove_extension("os", "system", code)
        copyreg.clear_extension_cache()


class _Stream:
    """A file without seek/tell that records the largest read asked of it."""

    def __init__(self, data: bytes) -> None:
        self._f = io.BytesIO(data)
        self.largest = 0

    def read(self, n: int = -1) -> bytes:
        self.largest = max(self.largest, n)
        return self._f.read(n)

    def readline(self) -> bytes:
        return self._f.readline()


def test_length_fields_never_size_a_read():
    # A seekable file is checked against its size; a stream that cannot tell is read in chunks.
    big = np.arange(3 << 18, dtype=np.float32)  # 3 MiB of data in one BINBYTES
    for protocol in (2, 4, 5):
        stream = _Stream(pickle.dumps({"points": big}, protocol=protocol))
        np.testing.assert_array_equal(safe_load_pickle(stream)["points"], big)
    for blob in (b"\x80\x04\x8e" + _BIG + b"abc", b"\x80\x05\x96" + _BIG + b"abc", b"\x80\x04\x95" + _BIG + b"N."):
        stream = _Stream(blob)
        with pytest.raises(pickle.UnpicklingError, match="wants 1000000000000 bytes"):
            safe_load_pickle(stream)
        assert stream.largest <= 1 << 20


def test_copying_one_memoised_buffer_many_times_is_refused():
    # 1 MiB in the file, copied 4000 times by bytearray(...): 4 GB from a 1 MB pickle.
    blob = b"\x80\x04B" + struct.pack("<I", 1 << 20) + b"x" * (1 << 20) + b"q\x00](" + (
        b"c__builtin__\nbytearray\nh\x00\x85R" * 4000) + b"e."
    with pytest.raises(pickle.UnpicklingError, match="builds far more data than it holds"):
        safe_load_pickle(io.BytesIO(blob))


def test_deep_or_exponential_tuple_keys_are_refused_in_subprocess(tmp_path):
    # hash() of a tuple recurses in C without a depth check: a key nested 200k deep overflowed the C stack
    # (the C unpickler crashes the same way), and a key of 2**60 shared nodes would hash forever.
    for name, key in (("deep", b"N" + b"\x85" * 200_000), ("dag", b"K\x01" + b"2\x86" * 60)):
        path = tmp_path / f"{name}.pkl"
        path.write_bytes(b"\x80\x02}" + key + b"Ns.")
        proc = _run_child("pkl", path)
        assert proc.returncode == 0, f"child exited {proc.returncode}\nstderr: {proc.stderr}"
        assert proc.stdout.startswith(f"REFUSED: {path}: ") and "a tuple of more than 256 items" in proc.stdout


@pytest.mark.parametrize("protocol", [0, 1])
def test_old_protocols_round_trip(tmp_path, protocol):
    rng = np.random.default_rng(3)
    swapped = ">" if sys.byteorder == "little" else "<"
    data = {"bear": _video(rng), "half": np.arange(4, dtype=np.float16), "be": np.arange(3, dtype=f"{swapped}i4"),
            "scalars": [np.float32(1.5), np.int64(-3), np.bool_(True), np.str_(""), np.bytes_(b"")],
            "set": {1, 2}, "fs": frozenset({"a"}), "b": b"\x00\xff", "ba": bytearray(b"ab")}
    path = tmp_path / "old.pkl"
    path.write_bytes(pickle.dumps(data, protocol=protocol))
    out, ref = safe_load_pickle(path), pickle.loads(path.read_bytes())
    _assert_videos_equal(out["bear"], ref["bear"])
    for key in ("half", "be"):
        np.testing.assert_array_equal(out[key], ref[key])
        assert out[key].dtype.str == ref[key].dtype.str
    assert out["scalars"] == ref["scalars"] and [type(x) for x in out["scalars"]] == [type(x) for x in ref["scalars"]]
    assert (out["set"], out["fs"], out["b"], out["ba"]) == (ref["set"], ref["fs"], ref["b"], ref["ba"])


def test_npy_header_errors_are_value_errors_naming_the_file(tmp_path):
    cases = {
        "token.npy": b"\x93NUMPY\x01\x00\x20\x00{'descr': '<f8', 'shape': (" + b" " * 17 + b"\n",
        "deep.npy": b"\x93NUMPY\x01\x00\x00\x04{'descr': '<f8', 'fortran_order': False, 'shape': ("
                    + b"-" * 950 + b"1,), }\n",
    }
    for name, blob in cases.items():
        (tmp_path / name).write_bytes(blob)
    # header promises 10**12 floats, file holds none: refused before np.load allocates 8 TB
    np.lib.format.write_array_header_1_0(open(tmp_path / "huge.npy", "wb"),
                                         {"descr": "<f8", "fortran_order": False, "shape": (10**12,)})
    for name in (*cases, "huge.npy"):
        with pytest.raises(ValueError) as err:
            safe_load_npy_pickle(tmp_path / name)
        assert type(err.value) is ValueError and str(err.value).startswith(f"{tmp_path / name}: ")
        assert err.value.__context__ is None


def test_npy_holder_inside_its_own_dict_is_refused(tmp_path):
    # The only object array a payload may build is the 0-d holder; the memo could still put it inside its dict.
    holder = np.empty((), dtype=object)
    holder[()] = {"coords": np.zeros((1, 2, 2), np.float32), "visibility": holder}
    path = tmp_path / "loop.npy"
    np.save(path, holder, allow_pickle=True)
    with pytest.raises(ValueError, match="holds itself") as err:
        safe_load_npy_pickle(path)
    assert str(err.value).startswith(f"{path}: ") and err.value.__context__ is None


def test_unicode_data_beyond_u10ffff_is_refused(tmp_path):
    # numpy stores U items as raw UCS4 and would fail (SystemError) on every later read of such an item.
    bad = np.frombuffer(b"\xff\xff\xff\xff" * 2, dtype="<U2")
    for protocol in (2, 4, 5):
        with pytest.raises(pickle.UnpicklingError, match="code points beyond U"):
            safe_load_pickle(io.BytesIO(pickle.dumps({"names": bad}, protocol=protocol)))
    good = np.array(["ab", "\u00e9\u20ac\U0001f600"], dtype="U3")
    for protocol in (0, 2, 4, 5):
        assert safe_load_pickle(io.BytesIO(pickle.dumps(good, protocol=protocol))).tolist() == good.tolist()
    path = tmp_path / "names.npy"
    np.save(path, np.asfortranarray(np.array([["ab", "c"], ["d", "e"]], ">U2")))
    assert safe_load_npy_pickle(path).tolist() == [["ab", "c"], ["d", "e"]]
    blob = bytearray(path.read_bytes())
    blob[-4:] = b"\xff\xff\xff\xff"
    path.write_bytes(bytes(blob))
    with pytest.raises(ValueError, match="code points beyond U"):
        safe_load_npy_pickle(path)
