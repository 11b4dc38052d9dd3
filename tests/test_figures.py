"""``docs/make_figures.py``, the script behind the README's pictures: its point-cloud drawing, and one recipe end
to end for a step (so the script does not rot while the recipes change)."""

from __future__ import annotations

import importlib.util

import cv2
import numpy as np

from conftest import REPO


def _script():
    spec = importlib.util.spec_from_file_location("make_figures", REPO / "docs" / "make_figures.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_render_points_keeps_left_and_right_and_fits_the_canvas():
    figures = _script()
    rng = np.random.default_rng(0)
    points = np.concatenate([rng.uniform([-1, -0.5, 2], [-0.1, 0.5, 3], (500, 3)),
                             rng.uniform([0.1, -0.5, 2], [1, 0.5, 3], (500, 3))])
    colors = np.repeat(np.array([[255, 0, 0], [0, 255, 0]], np.uint8), 500, axis=0)
    image = figures.render_points(points, colors, 128)
    assert image.shape == (128, 128, 3)
    red = np.argwhere((image == [255, 0, 0]).all(-1))
    green = np.argwhere((image == [0, 255, 0]).all(-1))
    assert len(red) > 200 and len(green) > 200
    assert red[:, 1].mean() < green[:, 1].mean()  # left of frame 0's camera stays on the left
    # Fitted: the bulk of the cloud (1st-99th percentile) spans most of the canvas, inside its 5 % margin.
    drawn = np.argwhere((image != 255).any(-1))
    lo, hi = np.percentile(drawn, 1, axis=0), np.percentile(drawn, 99, axis=0)
    assert (lo >= 3).all() and (hi <= 124).all() and (hi - lo).max() > 90, (lo, hi)


def test_the_geometry_figure_end_to_end(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert _script().main(["geometry", "--steps", "1", "--out", str(tmp_path / "docs")]) == 0
    path = tmp_path / "docs" / "geometry.png"
    image = cv2.imread(str(path))
    assert image.shape[0] > 200 and image.shape[1] > 450  # 2 frames of 112 px and the cloud, under a caption
    assert path.stat().st_size < 150_000
    cloud = image[30:, -image.shape[0] + 30:]
    assert (cloud != 255).any(-1).mean() > 0.02, "the point-cloud panel is empty"
