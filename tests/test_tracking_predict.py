"""``vggt-ft predict tracking`` on a user's video (MP4 or frames folder) with query points from a file: the npz
shapes and pixel frame, the MP4 overlay, and the queries file formats."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml

from vggt_ft.cli import main
from vggt_ft.tasks.tracking.render import VideoQueries, read_queries

T, H, W = 6, 48, 64
QUERY_ROWS = [(0, 10.0, 12.0), (2, 40.5, 30.0), (5, 63.0, 47.0)]


def _small(tmp_path) -> str:
    """The tracking recipe with a small tracker (random init), no logger, outputs under ``tmp_path/run``."""
    config = {"model": {"init_args": {"tracker": dict(window_len=4, model_resolution=[56, 56], num_virtual_tracks=8,
                                                      hidden_size=64, num_heads=4, space_depth=1, time_depth=1,
                                                      latent_dim=32)}},
              "trainer": {"default_root_dir": str(tmp_path / "run"), "enable_progress_bar": False, "logger": False}}
    path = tmp_path / "small.yaml"
    path.write_text(yaml.safe_dump(config))
    return str(path)


def _frames() -> np.ndarray:
    return (np.random.default_rng(0).random((T, H, W, 3)) * 255).astype(np.uint8)


def _predict(tmp_path, video, queries, *extra) -> dict:
    argv = ["predict", "tracking", _small(tmp_path),
            "--data.init_args.predict.class_path=vggt_ft.tasks.tracking.VideoQueries",
            f"--data.init_args.predict.init_args.paths={video}",
            f"--data.init_args.predict.init_args.queries={queries}", *extra]
    assert main(argv) == 0
    return tmp_path / "run" / "predictions"


def _check_npz(path, num_frames=T):
    arrays = np.load(path)
    N = len(QUERY_ROWS)
    assert arrays["tracks"].shape == (num_frames, N, 2) and arrays["visibility"].shape == (num_frames, N)
    assert arrays["queries"].shape == (N, 3) and arrays["video_size"].tolist() == [H, W]
    # Queries come back in the file's pixels, whatever resize the frames went through.
    assert np.allclose(arrays["queries"], np.array(QUERY_ROWS), atol=1e-3)
    # An untrained tracker starts with zero updates (points do not move): from its frame on, each track is its
    # query, which checks the whole pixel chain (file -> resized frames -> model resolution -> file's pixels).
    for n, (t, x, y) in enumerate(QUERY_ROWS):
        assert np.allclose(arrays["tracks"][int(t):, n], [x, y], atol=1e-3), n
    assert ((arrays["visibility"] >= 0) & (arrays["visibility"] <= 1)).all()


def _frame_count(path) -> tuple[int, float]:
    cap = cv2.VideoCapture(str(path))
    count = 0
    while cap.read()[0]:
        count += 1
    return count, cap.get(cv2.CAP_PROP_FRAME_WIDTH)


def test_predict_tracking_on_an_mp4_with_a_queries_file(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    writer = cv2.VideoWriter(str(tmp_path / "clip.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 5, (W, H))
    for frame in _frames():
        writer.write(frame[..., ::-1].copy())
    writer.release()
    (tmp_path / "queries.txt").write_text("# t x y (pixels of clip.mp4)\n" +
                                          "\n".join(f"{t} {x} {y}" for t, x, y in QUERY_ROWS) + "\n")
    out = _predict(tmp_path, tmp_path / "clip.mp4", tmp_path / "queries.txt",
                   "--data.init_args.predict.init_args.resize=[40, 56]")
    _check_npz(out / "clip.npz")
    count, width = _frame_count(out / "clip.mp4")
    assert count == T and width >= 56  # the overlay: every frame, at least the tracked frames' width


def test_predict_tracking_on_a_frames_folder_with_npy_queries(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, frame in enumerate(_frames()):
        cv2.imwrite(str(folder / f"{i:04d}.png"), frame[..., ::-1])
    np.save(tmp_path / "queries.npy", np.array(QUERY_ROWS))
    out = _predict(tmp_path, folder, tmp_path / "queries.npy")
    _check_npz(out / "frames.npz")
    assert _frame_count(out / "frames.mp4")[0] == T


def test_queries_files(tmp_path):
    csv = tmp_path / "q.csv"
    csv.write_text("t,x,y\n0,1.5,2\n\n3, 4, 5\n")
    assert read_queries(csv).tolist() == [[0, 1.5, 2], [3, 4, 5]]
    bad = tmp_path / "bad.txt"
    bad.write_text("0 1 2\n1 2\n")
    with pytest.raises(ValueError, match=r"bad.txt:2: expected a row 't x y'"):
        read_queries(bad)
    frac = tmp_path / "frac.txt"
    frac.write_text("0.5 1 2\n")
    with pytest.raises(ValueError, match="whole frame index"):
        read_queries(frac)
    np.save(tmp_path / "wide.npy", np.zeros((2, 4)))
    with pytest.raises(ValueError, match=r"expected queries \[N >= 1, 3\]"):
        read_queries(tmp_path / "wide.npy")
    with pytest.raises(FileNotFoundError, match="queries file not found"):
        read_queries(tmp_path / "missing.txt")
    # A query past the video's end names the file and the video.
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, frame in enumerate(_frames()[:3]):
        cv2.imwrite(str(folder / f"{i}.png"), frame)
    late = tmp_path / "late.txt"
    late.write_text("3 1 1\n")
    with pytest.raises(ValueError, match=r"late.txt: query 0 is on frame 3, outside .*frames's 3 frames"):
        VideoQueries(folder, queries=late)[0]
    # Resized frames: queries scale with pixel centres at integers ((x + 0.5) s - 0.5).
    ok = tmp_path / "ok.txt"
    ok.write_text("1 63.5 -0.5\n")
    sample = VideoQueries(folder, queries=ok, resize=(24, 32))[0]
    assert sample["queries"].tolist() == [[1.0, 31.5, -0.5]] and sample["video_size"].tolist() == [H, W]


def test_overlays_draw_visible_where_the_probability_passes_the_task_threshold(tmp_path, monkeypatch):
    """A dot (visible) or a ring (occluded) by the task's ``visibility_threshold``, as its metrics count it: the
    recipe's 0.25 shows a point of probability 0.3 as visible, 0.5 as occluded. The caller's frames stay as given."""
    from types import SimpleNamespace

    import torch

    import vggt_ft.tasks.tracking.render as render

    frames = np.zeros((2, 24, 24, 3), np.uint8)
    tracks = np.full((2, 1, 2), 12.0)
    centre = lambda image: int(image[..., 12, 12, :].sum())  # noqa: E731  a dot fills it, a ring leaves it black
    probability = np.full((2, 1), 0.3)
    assert centre(render.draw_tracks(frames, tracks, probability, visibility_threshold=0.25)[1]) > 0
    assert not frames.any(), "drawn into the caller's frames"
    assert centre(render.draw_tracks(frames, tracks, probability, visibility_threshold=0.5)[1]) == 0
    assert centre(render.draw_tracks(frames, tracks, probability > 0.25)[1]) > 0  # booleans taken as they are
    gt, gt_visible = np.full((2, 1, 2), 3.0), np.ones((2, 1), bool)  # the ground-truth dot away from the centre
    for threshold, dot in ((0.25, True), (0.5, False)):
        image = render.compare_tracks(frames, tracks, gt, gt_visible, probability, num_frames=1,
                                      visibility_threshold=threshold)
        # The prediction's colour fills its centre, or the grey line to the ground truth ends in a ring there.
        assert (tuple(image[12, 12]) == render._PRED) == dot, threshold
    assert not frames.any()

    # TrackWriter's MP4: the task's threshold unless the writer is given one; 0.5 for a module without one.
    batch = {"video": torch.zeros(1, 2, 3, 24, 24), "queries": torch.tensor([[[0.0, 12.0, 12.0]]]), "name": ["v"]}
    prediction = {"tracks": torch.full((1, 2, 1, 2), 12.0), "visibility": torch.full((1, 2, 1), 0.3)}
    used = []
    draw = render.draw_tracks
    monkeypatch.setattr(render, "draw_tracks",
                        lambda *a, **k: (used.append(k["visibility_threshold"]), draw(*a, **k))[1])
    trainer, task = SimpleNamespace(default_root_dir=str(tmp_path)), SimpleNamespace(visibility_threshold=0.25)
    for writer, module in ((render.TrackWriter(str(tmp_path)), task),
                           (render.TrackWriter(str(tmp_path), visibility_threshold=0.7), task),
                           (render.TrackWriter(str(tmp_path)), SimpleNamespace())):
        writer.write_on_batch_end(trainer, module, prediction, None, batch, 0)
    assert used == [0.25, 0.7, 0.5]
    assert (tmp_path / "v.mp4").is_file()
    np.testing.assert_allclose(np.load(tmp_path / "v.npz")["visibility"], 0.3)  # probabilities, not thresholded
