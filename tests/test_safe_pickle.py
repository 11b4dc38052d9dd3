"""Safe unpickling: TAP-Vid-like pickles and Kubric-like .npy round-trip; code-running pickles are refused."""

from __future__ import annotations

import io
import os
import pickle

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
