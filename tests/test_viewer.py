"""``vggt-ft view``: reading every kind of prediction npz, the viewer's controls on the server, and the page itself
in headless Chromium (a screenshot that shows the confident points and, once the slider is at 0, the others)."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from plyfile import PlyData

from test_scene_outputs import KNOWN, MAGENTA, _known_point, _prediction, _scene
from vggt_ft.io import save_npz_atomic
from vggt_ft.tasks.dynamic import DynamicPredictionWriter
from vggt_ft.tasks.fisheye import FisheyePredictionWriter
from vggt_ft.tasks.geometry import GeometryPredictionWriter
from vggt_ft.viewer import Viewer, find_scenes, load_scene

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def _write(writer, prediction: dict, root: Path) -> None:
    writer.write_on_batch_end(SimpleNamespace(default_root_dir=str(root)), None, prediction, None, None, 0)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def port_is_free(port: int) -> bool:
    """Nothing listens on ``port`` (SO_REUSEADDR: closed connections lingering in TIME_WAIT do not count)."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


# -- reading predictions ---------------------------------------------------------------------------------------
def test_geometry_predictions_load_with_depth_points_and_colours(tmp_path):
    scene = _scene()
    _write(GeometryPredictionWriter(output_dir=str(tmp_path)), _prediction(scene, _scene(1), names=["a", "b"]),
           tmp_path)
    assert find_scenes(tmp_path) == [tmp_path / "a.npz", tmp_path / "b.npz"]
    view = load_scene(tmp_path / "a.npz")
    s, r, c = KNOWN
    np.testing.assert_allclose(view.points[s, r, c], _known_point(scene), atol=1e-5)
    assert tuple(view.colors[s, r, c]) == MAGENTA and view.valid.all() and not view.dynamic
    np.testing.assert_array_equal(view.conf, scene["depth_conf"].numpy())
    point_map = load_scene(tmp_path / "a.npz", points_from="point_map")
    np.testing.assert_array_equal(point_map.points, scene["world_points"].numpy())


def test_infer_fisheye_and_dynamic_predictions_load(tmp_path):
    # `vggt-ft infer`'s npz: float images [S, 3, H, W] for colours.
    scene = _scene()
    arrays = {k: v.numpy() for k, v in scene.items()}
    save_npz_atomic(tmp_path / "infer.npz", arrays)
    view = load_scene(tmp_path / "infer.npz")
    expected = (scene["images"].permute(0, 2, 3, 1).numpy() * 255 + 0.5).astype(np.uint8)
    np.testing.assert_array_equal(view.colors, expected)

    # The fisheye writer's npz: range along the predicted lens's rays, the same points as its own PLY.
    from test_fisheye_writer import _prediction as fisheye_prediction
    from test_fisheye_writer import _small_scene

    lens, images, extrinsics, ray_depth, conf = _small_scene()
    writer = FisheyePredictionWriter(output_dir=str(tmp_path / "fisheye"), rectify=False, conf_percentile=0.0)
    _write(writer, fisheye_prediction(lens, images, extrinsics=extrinsics, ray_depth=ray_depth, conf=conf), tmp_path)
    view = load_scene(tmp_path / "fisheye" / "scene.npz")
    vertex = PlyData.read(str(tmp_path / "fisheye" / "scene.ply"))["vertex"].data
    np.testing.assert_allclose(view.points[view.valid], np.stack([vertex["x"], vertex["y"], vertex["z"]], -1),
                               atol=1e-4)
    np.testing.assert_array_equal(view.colors[view.valid], np.stack([vertex[c] for c in ("red", "green", "blue")], -1))

    # The dynamic writer's npz: a moving scene (one frame at a time).
    from test_dynamic_writer import _prediction as dynamic_prediction
    from test_dynamic_writer import _scene as dynamic_scene

    _write(DynamicPredictionWriter(output_dir=str(tmp_path / "dynamic"), video=False, ply=False),
           dynamic_prediction(dynamic_scene()), tmp_path)
    view = load_scene(tmp_path / "dynamic" / "scene0.npz", points_from="point_map")
    assert view.dynamic and view.points.shape == (3, 12, 16, 3)


def test_bad_predictions_name_the_file_and_the_field(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing.npz"):
        find_scenes(tmp_path / "nothing.npz")
    with pytest.raises(ValueError, match="no .npz files"):
        find_scenes(tmp_path)
    save_npz_atomic(tmp_path / "odd.npz", {"depth": np.ones((2, 4, 5), np.float32)})
    with pytest.raises(ValueError, match=r"odd.npz: has no world_points, world_points_conf"):
        load_scene(tmp_path / "odd.npz")
    arrays = {k: v.numpy() for k, v in _scene().items()}
    arrays["extrinsics"] = arrays["extrinsics"][:1]
    save_npz_atomic(tmp_path / "short.npz", arrays)
    with pytest.raises(ValueError, match=r"short.npz: extrinsics must be \[S, 3, 4\] = \[2, 3, 4\], got \[1, 3, 4\]"):
        load_scene(tmp_path / "short.npz")
    (tmp_path / "text.npz").write_text("not an npz")
    with pytest.raises(ValueError, match="text.npz: cannot be read"):
        load_scene(tmp_path / "text.npz")


# -- the server ------------------------------------------------------------------------------------------------
def test_viewer_controls_timeline_and_shutdown(tmp_path):
    from test_dynamic_writer import _prediction as dynamic_prediction
    from test_dynamic_writer import _scene as dynamic_scene

    _write(DynamicPredictionWriter(output_dir=str(tmp_path), video=False, ply=False),
           dynamic_prediction(dynamic_scene(), dynamic_scene(seed=1), names=["walk", "run"]), tmp_path)
    port = free_port()
    viewer = Viewer(find_scenes(tmp_path), port=port, conf_percentile=50.0)
    try:
        assert viewer.scene.name == "run" and viewer.scene.dynamic  # sorted: run, walk
        # A moving scene starts on the timeline: frame 0 alone.
        assert [n.visible for n in viewer.point_nodes] == [True, False, False]
        assert [n.visible for n in viewer.camera_nodes] == [True, False, False]
        viewer.step()
        assert [n.visible for n in viewer.point_nodes] == [False, True, False]
        viewer.all_frames.value = True
        assert all(n.visible for n in viewer.point_nodes)
        viewer.show_cameras.value = False
        assert not any(n.visible for n in viewer.camera_nodes)
        # The confidence slider: half the valid points at 50, all of them at 0.
        valid = int(viewer.scene.valid.sum())
        assert sum(viewer.shown) == pytest.approx(valid / 2, abs=1)
        viewer.conf_slider.value = 0
        assert sum(viewer.shown) == valid
        viewer.scene_choice.value = "walk"
        assert viewer.scene.name == "walk"
        with pytest.raises(OSError, match=f"port {port} is in use"):  # not silently another port
            Viewer(find_scenes(tmp_path), port=port)
    finally:
        viewer.stop()
    deadline = time.time() + 10
    while not port_is_free(port) and time.time() < deadline:
        time.sleep(0.2)
    assert port_is_free(port), "the server still holds its port after stop()"


# -- the page, in a browser ------------------------------------------------------------------------------------
def _browser() -> str:
    for name in BROWSERS:
        path = shutil.which(name)
        if path:
            return path
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail("CI=true but no Chromium: .ci/run installs Debian's chromium package")
    pytest.skip("no headless Chromium on this machine (apt-get install chromium); .ci/run installs it")


def _screenshot(browser: str, url: str, path: Path, budget_ms: int = 10_000) -> np.ndarray:
    """The page after ``budget_ms`` of the browser's virtual time (connect, receive the scene, render), [H, W, 3]
    uint8."""
    from PIL import Image

    profile = path.parent / f"profile-{path.stem}"
    # --no-sandbox: CI runs as root; swiftshader: software WebGL, no GPU needed.
    result = subprocess.run([browser, "--headless", "--no-sandbox", "--disable-dev-shm-usage",
                             "--enable-unsafe-swiftshader", "--use-angle=swiftshader", f"--user-data-dir={profile}",
                             "--window-size=1280,720", f"--virtual-time-budget={budget_ms}", f"--screenshot={path}",
                             url], capture_output=True, text=True, timeout=120)
    assert path.is_file(), f"no screenshot (exit {result.returncode}):\n{result.stderr[-2000:]}"
    return np.asarray(Image.open(path).convert("RGB"))


def _screenshot_showing(browser: str, url: str, path: Path, measure, shows) -> tuple[np.ndarray, list]:
    """The first of up to three screenshots (10, 20, 40 s of virtual time) for which ``shows(measure(shot))``, else
    the last; and each one's ``measure``, in order (the last is the returned shot's).

    Why more than one: ``--virtual-time-budget`` holds the shot while the page *loads*, not while it waits for the
    scene on viser's websocket, and idle virtual time runs ahead of the clock; on a loaded machine (the end of the
    full suite, both cores busy) the scene or the initial camera can land after the shot. A page that never shows
    the scene still fails, after three tries."""
    history = []
    for attempt, budget in enumerate((10_000, 20_000, 40_000)):
        shot = _screenshot(browser, url, path.with_name(f"{path.stem}-{attempt}.png"), budget)
        history.append(measure(shot))
        if shows(history[-1]):
            break
    return shot, history


def _plane(tmp_path: Path) -> Path:
    """A plane 2 in front of frame 0's camera: its left half red and confident, its right half green and not."""
    S, H, W = 2, 24, 32
    images = torch.zeros(S, 3, H, W)
    images[:, 0, :, : W // 2] = 1.0
    images[:, 1, :, W // 2:] = 1.0
    conf = torch.ones(S, H, W)
    conf[:, :, : W // 2] = 10.0
    extrinsics = torch.eye(3, 4).repeat(S, 1, 1)
    extrinsics[1, 0, 3] = -0.1
    K = torch.tensor([[20.0, 0, (W - 1) / 2], [0, 20.0, (H - 1) / 2], [0, 0, 1]]).repeat(S, 1, 1)
    scene = {"images": images, "extrinsics": extrinsics, "intrinsics": K, "depth": torch.full((S, H, W, 1), 2.0),
             "depth_conf": conf, "world_points": torch.zeros(S, H, W, 3), "world_points_conf": conf}
    writer = GeometryPredictionWriter(output_dir=str(tmp_path / "plane"), ply=False, cameras=False, glb=False,
                                      maps=False)
    _write(writer, _prediction(scene, names=["plane"]), tmp_path)
    return tmp_path / "plane" / "plane.npz"


def _colour_fraction(image: np.ndarray, channel: int) -> float:
    """Pixels strongly of one primary colour (the viewer shades points a little), as a fraction of the image."""
    image = image.astype(int)
    others = [c for c in range(3) if c != channel]
    strong = (image[..., channel] > 150) & (image[..., others] < 0.6 * image[..., channel:channel + 1]).all(-1)
    return float(strong.mean())


def test_the_page_shows_the_points_and_the_slider_reaches_the_browser(tmp_path):
    browser = _browser()
    port = free_port()
    viewer = Viewer([_plane(tmp_path)], port=port, conf_percentile=50.0)
    viewer.show_cameras.value = False  # the frusta show the input image, green half included

    def red_and_green(shot: np.ndarray) -> tuple[float, float]:
        return _colour_fraction(shot, 0), _colour_fraction(shot, 1)

    try:
        # Measured: red 0.11, green 0 at 1280x720, the plane seen from behind frame 0's camera (wide enough that the
        # control panel, top right, covers none of it: its height changes while the page settles).
        shot, tries = _screenshot_showing(browser, f"http://127.0.0.1:{port}/", tmp_path / "default.png",
                                          red_and_green, lambda rg: rg[0] > 0.05)
        assert shot.std() > 5, "a blank page"
        red, green = tries[-1]
        assert red > 0.05 and green < 0.005, f"(red, green) of each try: {tries}"
        viewer.conf_slider.value = 0  # as a user drags it: every point, the unconfident green half too
        _, tries = _screenshot_showing(browser, f"http://127.0.0.1:{port}/", tmp_path / "all.png",
                                       red_and_green, lambda rg: min(rg) > 0.05)
        red, green = tries[-1]
        assert red > 0.05 and green > 0.05, f"(red, green) of each try: {tries}"  # measured: 0.10 and 0.10
    finally:
        viewer.stop()


@pytest.mark.parametrize("sigint", ["default", "ignored"])
def test_vggt_ft_view_serves_on_the_given_port_until_ctrl_c(tmp_path, sigint):
    """``ignored``: as a background job of a non-interactive shell starts it (a CI script's ``cmd &``), SIGINT
    ignored from birth; ``kill -INT`` must stop it all the same."""
    import signal
    import sys
    import urllib.request

    from vggt_ft.cli import main

    npz = _plane(tmp_path)
    assert main(["view", str(tmp_path / "missing"), "--port", str(free_port())]) == 2
    assert main(["view", str(npz), "--port", "0"]) == 2
    port = free_port()
    # The child's SIGINT disposition set here, not inherited from whatever launched this pytest process.
    disposition = signal.SIG_IGN if sigint == "ignored" else signal.SIG_DFL
    process = subprocess.Popen([sys.executable, "-m", "vggt_ft.cli", "view", str(npz), "--port", str(port)],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               preexec_fn=lambda: signal.signal(signal.SIGINT, disposition))
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(process.stdout), daemon=True)
    reader.start()
    try:
        deadline = time.time() + 60
        while not any("vggt-ft view:" in line for line in lines) and time.time() < deadline:
            assert process.poll() is None, "".join(lines)
            time.sleep(0.2)
        assert any(f"at http://127.0.0.1:{port}" in line for line in lines), "".join(lines)
        page = urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10).read().decode()
        assert "<html" in page.lower()
        process.send_signal(signal.SIGINT)  # Ctrl-C
        try:
            process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            pytest.fail(f"still running 30 s after SIGINT (SIGINT {sigint} at its start); its output:\n"
                        + "".join(lines))
        reader.join(timeout=10)
        output = "".join(lines)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 0, output
    assert port_is_free(port)
