"""Hostile inputs to the prediction writers and to tracking's queries files: scene names that would overwrite
each other's outputs or leave the predictions folder, and queries files that are huge, not text, not numeric or
outside the frames. Part of the hostile-inputs suite with ``tests/test_hostile_inputs.py``: every user error is
one line naming the file (exit 2, no traceback) and comes before any output is written.

The writer cases run over every prediction writer (:data:`WRITERS`), so a new writer is covered by adding it there.
"""

from __future__ import annotations

import os
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Callable

import cv2
import numpy as np
import pytest
import torch

from test_dynamic_writer import _scene as dynamic_scene
from test_fisheye_writer import _prediction as fisheye_prediction
from test_fisheye_writer import _small_scene as fisheye_scene
from test_hostile_inputs import assert_one_line_error, exit_code
from test_scene_outputs import _scene as geometry_scene
from test_tracking_predict import _frames, _small
from vggt_ft.data import ImageFolders
from vggt_ft.errors import InputError, OutputError
from vggt_ft.scene_outputs import MAX_NAME_LENGTH, safe_name, scene_names
from vggt_ft.tasks.dynamic.writer import DynamicPredictionWriter
from vggt_ft.tasks.fisheye.writer import FisheyePredictionWriter
from vggt_ft.tasks.geometry import GeometryPredictionWriter
from vggt_ft.tasks.nvs.render import NVSPredictImages, NVSVideoWriter
from vggt_ft.tasks.tracking.render import MAX_QUERIES, TrackWriter, VideoQueries, read_queries

T, H, W = 6, 48, 64  # test_tracking_predict's video


# -- one naming rule ---------------------------------------------------------------------------------------------
HOSTILE_NAMES = ["cam0", "day1/cam0", "day2/cam0", "day1_cam0", "day1%2Fcam0", "x/y", "x_y", "x%2Fy", "take.1",
                 "take.2", "take", "take_1", ".", "..", "", "%", "%25", "~", ".hidden", "a b", "a_b", "a\\b", "é", "e",
                 "C:", "/abs", "~" + "a" * 98, "a" * MAX_NAME_LENGTH, "a" * (MAX_NAME_LENGTH + 1),
                 "a" * (MAX_NAME_LENGTH + 2), "a" * 300 + "/x", "a" * 300 + "/y", "é" * 60, "é" * 61,
                 os.fsdecode(b"cam\xff"), "cam\xff"]  # a file name that is not UTF-8, and the one it looks like


def test_safe_name_is_one_to_one_and_stays_in_its_folder():
    files = [safe_name(name) for name in HOSTILE_NAMES]
    assert len(set(files)) == len(files), "two names share a file name"
    for name, file in zip(HOSTILE_NAMES, files):
        assert file and len(file) <= MAX_NAME_LENGTH, (name, file)
        assert not set(file) & set("./\\:"), (name, file)  # no separator, no suffix, never . or .. or hidden
        if name and "~" not in file:  # not empty ("%"), not cut: the escape reads back
            assert urllib.parse.unquote(file, errors="surrogatepass") == name
    assert [safe_name(n) for n in ("cam0", "scene_0001", "a-b")] == ["cam0", "scene_0001", "a-b"]


def test_scene_names_are_relative_to_the_folder_holding_all_inputs(tmp_path, monkeypatch):
    for folder in ("day1/cam0", "day2/cam0", "a/cam0", "a/cam1"):
        (tmp_path / folder).mkdir(parents=True)
        cv2.imwrite(str(tmp_path / folder / "0.png"), _frames()[0])
    (tmp_path / "day1" / "take.1.mp4").write_bytes(b"")
    (tmp_path / "day2" / "take.1.mp4").write_bytes(b"")
    assert ImageFolders([str(tmp_path / "day1/cam0"), str(tmp_path / "day2/cam0")]).names == ["day1/cam0",
                                                                                                "day2/cam0"]
    assert ImageFolders([str(tmp_path / "a/cam0"), str(tmp_path / "a/cam1")]).names == ["cam0", "cam1"]
    assert VideoQueries([tmp_path / "day1/take.1.mp4", tmp_path / "day2/take.1.mp4"]).names == ["day1/take.1",
                                                                                                  "day2/take.1"]
    assert VideoQueries(tmp_path / "a/cam0").names == ["cam0"]
    (tmp_path / "a" / "Cam0").mkdir()
    for dataset in ImageFolders, VideoQueries:  # refused when built, before any scene is written
        with pytest.raises(OutputError, match=r"cam0\.\*: scenes 'cam0' and 'cam0' of this run"):
            dataset([str(tmp_path / "a/cam0")] * 2)
        with pytest.raises(OutputError, match=r"Cam0\.\*: scenes 'cam0' and 'Cam0' of this run"):
            dataset([str(tmp_path / "a/cam0"), str(tmp_path / "a/Cam0")])
    monkeypatch.chdir(tmp_path / "a" / "cam0")
    assert ImageFolders(["."]).names == ["cam0"] == scene_names(["."])
    assert NVSPredictImages(".", image_size=28).name == "cam0"


# -- every writer ------------------------------------------------------------------------------------------------
@dataclass
class Writer:
    """A prediction writer and how to hand it a batch of scenes named ``names``."""

    make: Callable[[], object]
    write: Callable[[object, list, Path], None]
    main: str  # the file every scene gets: <name><main>


def _trainer(root: Path) -> SimpleNamespace:
    return SimpleNamespace(default_root_dir=str(root))


def _stack(scenes: list[dict], names: list) -> dict:
    out = {k: torch.stack([s[k] for s in scenes]) for k in scenes[0]}
    out["names"] = list(names)
    return out


def _scene_writer(writer, names, root, scene):
    writer.write_on_batch_end(_trainer(root), None, _stack([scene(i) for i in range(len(names))], names), None,
                              None, 0)


def _fisheye(i: int) -> dict:
    lens, images, extrinsics, ray_depth, conf = fisheye_scene()
    prediction = fisheye_prediction(lens, images, extrinsics=extrinsics, ray_depth=ray_depth + i, conf=conf)
    return {k: v[0] for k, v in prediction.items() if k != "names"}


def _tracks(writer, names, root):
    B, t, n = len(names), 3, 2
    batch = {"video": torch.rand(B, t, 3, 16, 16), "queries": torch.tensor([[0.0, 4.0, 5.0]]).repeat(B, n, 1),
             "name": list(names)}
    prediction = {"tracks": torch.full((B, t, n, 2), 5.0), "visibility": torch.full((B, t, n), 0.9)}
    writer.write_on_batch_end(_trainer(root), SimpleNamespace(), prediction, None, batch, 0)


def _nvs(writer, names, root):
    prediction = {"images": torch.rand(len(names), 2, 3, 14, 14), "name": list(names)}
    writer.write_on_batch_end(_trainer(root), None, prediction, None, None, 0)


WRITERS = {
    "geometry": Writer(GeometryPredictionWriter, lambda w, n, r: _scene_writer(w, n, r, geometry_scene), ".npz"),
    "fisheye": Writer(FisheyePredictionWriter, lambda w, n, r: _scene_writer(w, n, r, _fisheye), ".npz"),
    "dynamic": Writer(DynamicPredictionWriter,
                      lambda w, n, r: _scene_writer(w, n, r, lambda i: dynamic_scene(seed=i)), ".npz"),
    "tracking": Writer(TrackWriter, _tracks, ".npz"),
    "nvs": Writer(NVSVideoWriter, _nvs, ".mp4"),
}


def _files(root: Path) -> set[str]:
    return {p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()}


@pytest.mark.parametrize("writer", WRITERS.values(), ids=WRITERS.keys())
@pytest.mark.parametrize("names", [["day1/cam0", "day1_cam0"], ["take.1", "take.2", "take.", "take"], ["x/y", "x_y"],
                                   [".", ".."], ["", "%", "scene", "video"], ["a" * 300 + "1", "a" * 300 + "2"]],
                         ids=str)
def test_every_writer_gives_each_scene_its_own_files_inside_predictions(writer, names, tmp_path):
    w = writer.make()
    writer.write(w, names, tmp_path)
    out = tmp_path / "predictions"
    files = _files(tmp_path)
    assert all(f.startswith("predictions/") for f in files), sorted(files)  # nothing beside or above it
    for name in names:
        assert (out / f"{safe_name(name)}{writer.main}").is_file(), (name, sorted(files))
    written = {p.relative_to(tmp_path).as_posix() for p in w.written}
    assert len(written) == len(w.written) and written <= files  # no file written twice


@pytest.mark.parametrize("writer", WRITERS.values(), ids=WRITERS.keys())
@pytest.mark.parametrize("names", [["cam0", "cam0"], ["Cam0", "cam0"]], ids=str)
def test_every_writer_refuses_two_scenes_with_the_same_files_in_one_run(writer, names, tmp_path):
    w = writer.make()
    with pytest.raises(OutputError, match=rf"scenes '{names[0]}' and '{names[1]}' of this run would write the same"):
        writer.write(w, names, tmp_path)  # one batch: refused before either is written
    assert not _files(tmp_path)
    writer.write(w, names[:1], tmp_path)
    before = {f: (tmp_path / f).read_bytes() for f in _files(tmp_path)}
    with pytest.raises(OutputError, match=rf"{safe_name(names[1])}\.\*: scenes '{names[0]}' and '{names[1]}'"):
        writer.write(w, names[1:], tmp_path)  # a later batch of the same run
    assert {f: (tmp_path / f).read_bytes() for f in _files(tmp_path)} == before
    w.on_predict_start(_trainer(tmp_path), None)  # a new run writes its scenes again
    writer.write(w, names[1:], tmp_path)


def test_a_scene_named_like_another_scenes_frusta_is_refused(tmp_path):
    # "a"'s frusta are a_cameras.ply: the point cloud of a scene "a_cameras".
    writer = WRITERS["geometry"]
    with pytest.raises(OutputError, match=r"scenes 'a' and 'a_cameras'"):
        writer.write(writer.make(), ["a", "a_cameras"], tmp_path)
    assert not _files(tmp_path)


# -- queries files -----------------------------------------------------------------------------------------------
def _video(tmp_path: Path, name: str = "frames") -> Path:
    folder = tmp_path / name
    folder.mkdir(parents=True)
    for i, frame in enumerate(_frames()):
        cv2.imwrite(str(folder / f"{i:04d}.png"), frame[..., ::-1])
    return folder


def _text(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


def _npy(path: Path, array: np.ndarray) -> Path:
    np.save(path, array, allow_pickle=True)
    return path


HOSTILE_QUERIES = {
    "not-utf8": (lambda d: _text(d / "q.txt", b"0 1 1\n0 2 \xff\xfe\n"), r"q.txt:2: not UTF-8 text"),
    "object-npy": (lambda d: _npy(d / "q.npy", np.array([[0, 1, None]], dtype=object)),
                   r"q.npy: not a numeric .npy array of queries"),
    "string-npy": (lambda d: _npy(d / "q.npy", np.array([["0", "1", "x"]])), r"q.npy: expected a numeric .npy array"),
    "too-many-lines": (lambda d: _text(d / "q.txt", b"0 1 1\n" * (MAX_QUERIES + 1)),
                       rf"q.txt:{MAX_QUERIES + 1}: more than max_queries = {MAX_QUERIES}"),
    "too-many-rows": (lambda d: _npy(d / "q.npy", np.zeros((MAX_QUERIES + 1, 3))),
                      rf"q.npy: {MAX_QUERIES + 1} queries, more than max_queries = {MAX_QUERIES}"),
}


@pytest.mark.parametrize("case", HOSTILE_QUERIES.values(), ids=HOSTILE_QUERIES.keys())
def test_hostile_queries_files_are_input_errors_naming_the_file(case, tmp_path):
    make, message = case
    path = make(tmp_path)
    with pytest.raises(InputError, match=message):
        read_queries(path)
    with pytest.raises(InputError, match=message):
        VideoQueries(_video(tmp_path), queries=str(path))


def test_a_million_queries_stop_at_the_limit_which_max_queries_raises(tmp_path):
    path = _text(tmp_path / "q.txt", b"0 1 1\n" * 10**6)
    with pytest.raises(InputError, match=rf"q.txt:{MAX_QUERIES + 1}: more than max_queries = {MAX_QUERIES}"):
        VideoQueries(_video(tmp_path), queries=str(path))
    few = _text(tmp_path / "few.txt", b"0 1 1\n" * 3)
    with pytest.raises(InputError, match=r"few.txt:3: more than max_queries = 2"):
        VideoQueries(tmp_path / "frames", queries=str(few), max_queries=2)
    assert len(VideoQueries(tmp_path / "frames", queries=str(few), max_queries=3)[0]["queries"]) == 3
    with pytest.raises(InputError, match=r"grid_size 101 makes 10201 queries per video, more than max_queries"):
        VideoQueries(tmp_path / "frames", grid_size=101)
    assert VideoQueries(tmp_path / "frames", grid_size=101, max_queries=101 ** 2).max_queries == 10201


@pytest.mark.parametrize("row, where", [((0, -500, 3), "x=-500"), ((0, W - 0.5 + 1e-3, 3), "x=63.501"),
                                        ((2, 3, H - 0.5 + 1e-3), "y=47.501"), ((5, 3, -0.51), "y=-0.51")])
@pytest.mark.parametrize("suffix", [".txt", ".npy"])
def test_queries_outside_the_frames_name_the_file_row_and_range(row, where, suffix, tmp_path):
    rows = [(0, -0.5, -0.5), (1, W - 0.5, H - 0.5), row]  # the edges of the frame are inside
    if suffix == ".txt":
        path = _text(tmp_path / "q.txt", ("# t x y\n" + "".join(f"{t} {x} {y}\n" for t, x, y in rows)).encode())
        at = r"q.txt:4: query"  # the line of the file
    else:
        path = _npy(tmp_path / "q.npy", np.array(rows, dtype=np.float64))
        at = r"q.npy: query row 2"
    dataset = VideoQueries(_video(tmp_path), queries=str(path))
    message = rf"{at} \(t={row[0]}, [^)]*{where}[^)]*\) is outside .*frames's 64 x 48 frames: "
    with pytest.raises(InputError, match=message + r"x must be in \[-0.5, 63.5\] and y in \[-0.5, 47.5\]"):
        dataset[0]


# -- through `vggt-ft predict` -----------------------------------------------------------------------------------
def _predict(tmp_path: Path, paths: list[Path], *extra: str) -> list[str]:
    return ["predict", "tracking", _small(tmp_path),
            "--data.init_args.predict.class_path=vggt_ft.tasks.tracking.VideoQueries",
            f"--data.init_args.predict.init_args.paths=[{', '.join(str(p) for p in paths)}]", *extra]


def test_predict_tracking_writes_same_named_videos_of_different_folders_apart(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    videos = [_video(tmp_path, "day1/take.1"), _video(tmp_path, "day2/take.1")]
    assert exit_code(_predict(tmp_path, videos, "--data.init_args.predict.init_args.grid_size=2")) == 0
    out = tmp_path / "run" / "predictions"
    assert {p.name for p in out.iterdir()} == {f"day{d}%2Ftake%2E1{s}" for d in (1, 2) for s in (".npz", ".mp4")}


@pytest.mark.parametrize("case", ["same-video-twice", "outside", *HOSTILE_QUERIES])
def test_predict_tracking_refuses_in_one_line_before_writing(case, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    video = _video(tmp_path)
    if case == "same-video-twice":
        extra, needles = ["--data.init_args.predict.init_args.grid_size=2"], ["scenes 'frames' and 'frames'"]
        paths = [video, video]
    else:
        if case == "outside":
            queries, message = _text(tmp_path / "q.txt", b"0 10 10\n0 -500 3\n"), r"q.txt:2: query"
        else:
            make, message = HOSTILE_QUERIES[case]
            queries = make(tmp_path)
        extra, needles, paths = [f"--data.init_args.predict.init_args.queries={queries}"], [str(queries)], [video]
        needles.append(message.replace("\\", "").split(": ", 1)[1])
    assert exit_code(_predict(tmp_path, paths, *extra)) == 2
    assert_one_line_error(capsys.readouterr().err, "vggt-ft predict: error:", *needles)
    out = tmp_path / "run" / "predictions"
    assert not out.exists() or not any(out.iterdir())
