"""``vggt-ft view PREDICTIONS``: a reconstruction in the browser, served by viser (what VGGT's own demo uses).

``PREDICTIONS`` is an ``.npz`` written by ``vggt-ft infer`` or a folder of those ``vggt-ft predict
geometry|fisheye|dynamic`` write (one scene per ``.npz``; a drop-down picks the scene). The page shows each
frame's points (coloured with the input pixels) and its camera as a frustum with the image in it, a
confidence-percentile slider, a point-size slider and a timeline over the frames (``Show all frames`` off: one
frame at a time, ``Play`` steps through them), which is where moving scenes (``dynamic_prob`` in the npz) start.

Points come from depth and the predicted cameras (``points_from="depth"``: pinhole depth, or a fisheye's range
along its Kannala-Brandt rays) or from the point head (``"point_map"``), in frame 0's camera coordinates; the
view's up direction is OpenCV's -y and it starts behind frame 0's camera, looking at the scene.
"""

from __future__ import annotations


import threading
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vggt_ft.errors import InputError
from vggt_ft.scene_outputs import (camera_centres, depth_points, drop_channel, frustum_colors, images_to_uint8,
                                   subsample)

__all__ = ["ViewScene", "Viewer", "find_scenes", "load_scene"]

POINTS_FROM = ("depth", "point_map")
THUMBNAIL_WIDTH = 96  # frustum images: small, so a long video's cameras load quickly


@dataclass
class ViewScene:
    """One scene as the viewer draws it (``S`` frames of ``H x W``).

    ``points [S, H, W, 3]`` float32 (frame 0's camera coordinates, OpenCV axes), ``conf [S, H, W]``, ``valid [S, H,
    W]`` bool, ``colors [S, H, W, 3]`` uint8, ``extrinsics [S, 3, 4]`` OpenCV camera-from-world and ``intrinsics [S,
    3, 3]`` (or ``None``: no frusta), ``dynamic``: the scene moves (show one frame at a time).
    """

    name: str
    points: np.ndarray
    conf: np.ndarray
    valid: np.ndarray
    colors: np.ndarray
    extrinsics: np.ndarray | None
    intrinsics: np.ndarray | None
    dynamic: bool


def find_scenes(path: str | Path) -> list[Path]:
    """An ``.npz`` file, or the ``.npz`` files of a predictions folder (sorted by name)."""
    path = Path(path)
    if path.is_file():
        if path.suffix != ".npz":
            raise InputError(f"{path}: not an .npz (give an .npz of `vggt-ft infer` or a predictions folder)")
        return [path]
    if path.is_dir():
        scenes = sorted(path.glob("*.npz"))
        if not scenes:
            raise InputError(f"{path}: no .npz files in this folder (`vggt-ft predict` writes them into "
                             "<run folder>/predictions)")
        return scenes
    raise FileNotFoundError(f"{path}: no such file or folder")


def _need(data, path: Path, *keys: str) -> None:
    missing = [k for k in keys if k not in data]
    if missing:
        raise InputError(f"{path}: has no {', '.join(missing)} (it has {', '.join(sorted(data))}); is it a "
                         "`vggt-ft infer` / `vggt-ft predict` output?")


def _array(path: Path, data: dict, key: str, expected: tuple, layout: str, *, kind: str = "number",
           finite: bool = False, squeeze: bool = False) -> np.ndarray:
    """``data[key]`` checked before use: ``expected`` sizes (``None``: any size of at least one), ``kind``
    ``"number"`` (real numbers or bools) or ``"bool"``, every value finite if ``finite``; ``squeeze`` drops a
    trailing channel of one first. An InputError naming the file, the key, the shape found and the one expected."""
    value = data[key]
    if squeeze:
        value = drop_channel(value)
    ok_type = value.dtype == np.bool_ if kind == "bool" else (
        np.issubdtype(value.dtype, np.number) or value.dtype == np.bool_) and not np.iscomplexobj(value)
    if not ok_type:
        wanted = "bool" if kind == "bool" else "real numbers"
        raise InputError(f"{path}: {key} has dtype {value.dtype}, expected {wanted} {layout}")
    if value.ndim != len(expected) or any(e is not None and e != n for e, n in zip(expected, value.shape)):
        known = "" if None in expected else f" = {list(expected)}"
        raise InputError(f"{path}: {key} must be {layout}{known}, got {list(value.shape)}")
    if 0 in value.shape:
        raise InputError(f"{path}: {key} {layout} is empty ({list(value.shape)}), expected sizes of at least 1")
    if finite and not np.isfinite(value).all():
        raise InputError(f"{path}: {key} {layout} has non-finite values (NaN or infinity), expected finite ones")
    return value


def load_scene(path: str | Path, points_from: str = "depth") -> ViewScene:
    """Read one prediction ``.npz`` (``vggt-ft infer``, or the geometry / fisheye / dynamic writers) into a
    :class:`ViewScene`; ``points_from`` ``"depth"`` falls back to the point map where the file has no depth.

    Every array is checked before use (shape against the others, real numbers, cameras finite): an
    :class:`~vggt_ft.errors.InputError` naming the file, the key, the shape found and the layout expected."""
    if points_from not in POINTS_FROM:
        raise InputError(f"points_from must be one of {POINTS_FROM}, got {points_from!r}")
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as npz:
            data = {k: npz[k] for k in npz.files}
    except (OSError, ValueError, EOFError) as err:
        raise InputError(f"{path}: cannot be read as an .npz: {err}") from None
    has_cameras = "extrinsics" in data and "intrinsics" in data
    if "world_points" in data:
        S, H, W = _array(path, data, "world_points", (None, None, None, 3), "[S, H, W, 3]").shape[:3]
    elif "depth" in data:
        S, H, W = _array(path, data, "depth", (None, None, None), "[S, H, W] (or [S, H, W, 1])", squeeze=True).shape
    elif "ray_depth" in data:
        S, H, W = _array(path, data, "ray_depth", (None, None, None), "[S, H, W]").shape
    else:
        raise InputError(f"{path}: has no world_points, depth or ray_depth (it has {', '.join(sorted(data))})")
    frames = (S, H, W)
    if has_cameras:
        extrinsics = _array(path, data, "extrinsics", (S, 3, 4), "[S, 3, 4]")
        intrinsics = _array(path, data, "intrinsics", (S, 3, 3), "[S, 3, 3]")
        bad = [k for k, v in (("extrinsics", extrinsics), ("intrinsics", intrinsics)) if not np.isfinite(v).all()]
        if bad and "world_points" in data:
            # A model that is not trained yet (random init) predicts infinite focal lengths: its point map is
            # still worth a look, its cameras are not.
            warnings.warn(f"{path}: {' and '.join(bad)} have non-finite values: showing the point map, no cameras")
            has_cameras = False
        elif bad:
            raise InputError(f"{path}: {' and '.join(bad)} have non-finite values (NaN or infinity), expected "
                             "finite cameras (and there is no world_points to show instead)")
    extrinsics = data["extrinsics"].astype(np.float64) if has_cameras else None

    use_depth = points_from == "depth" and has_cameras and ("depth" in data or "ray_depth" in data)
    if use_depth and "ray_depth" in data:  # a fisheye: range along the predicted lens's rays
        import torch

        from vggt_ft.cameras import KannalaBrandt

        _need(data, path, "distortion", "ray_depth_conf")
        rng = _array(path, data, "ray_depth", frames, "[S, H, W]").astype(np.float64)
        distortion = _array(path, data, "distortion", (S, 4), "[S, 4]", finite=True)
        lens = KannalaBrandt.from_matrix(torch.from_numpy(data["intrinsics"]).double(),
                                         torch.from_numpy(distortion).double())
        rays, has_ray = (x.numpy() for x in lens.rays(H, W))
        R, t = extrinsics[:, :, :3], extrinsics[:, :, 3]
        points = np.einsum("sji,shwj->shwi", R, rng[..., None] * rays - t[:, None, None, :])  # R^T (p - t)
        conf = _array(path, data, "ray_depth_conf", frames, "[S, H, W] (or [S, H, W, 1])", squeeze=True)
        ray_valid = (_array(path, data, "ray_valid", frames, "[S, H, W]", kind="bool") if "ray_valid" in data
                     else np.ones(frames, bool))
        valid = has_ray & (rng > 0) & ray_valid
    elif use_depth:
        _need(data, path, "depth_conf")
        depth = _array(path, data, "depth", frames, "[S, H, W] (or [S, H, W, 1])", squeeze=True)
        points = depth_points(depth, data["extrinsics"], data["intrinsics"])
        conf = _array(path, data, "depth_conf", frames, "[S, H, W] (or [S, H, W, 1])", squeeze=True)
        valid = depth > 0
    else:
        _need(data, path, "world_points", "world_points_conf")
        points = _array(path, data, "world_points", (*frames, 3), "[S, H, W, 3]")
        conf = _array(path, data, "world_points_conf", frames, "[S, H, W] (or [S, H, W, 1])", squeeze=True)
        valid = np.ones(frames, bool)
    conf = np.asarray(conf, np.float32)

    if "colors" in data:
        colors = _array(path, data, "colors", (*frames, 3), "[S, H, W, 3] uint8")
        if colors.dtype != np.uint8:
            raise InputError(f"{path}: colors has dtype {colors.dtype}, expected uint8 [S, H, W, 3]")
    elif "images" in data:
        images = data["images"]
        if images.dtype == np.uint8:
            colors = _array(path, data, "images", (*frames, 3), "[S, H, W, 3] uint8 (or [S, 3, H, W] in [0, 1])")
        else:
            colors = images_to_uint8(_array(path, data, "images", (S, 3, H, W),
                                            "[S, 3, H, W] in [0, 1] (or [S, H, W, 3] uint8)"))
    else:
        colors = np.full((S, H, W, 3), 200, np.uint8)
    valid = valid & np.isfinite(points).all(-1) & np.isfinite(conf)
    return ViewScene(name=path.stem, points=np.asarray(points, np.float32), conf=conf, valid=valid, colors=colors,
                     extrinsics=extrinsics, intrinsics=data["intrinsics"].astype(np.float64) if has_cameras else None,
                     dynamic="dynamic_prob" in data)


def _thumbnail(image: np.ndarray) -> np.ndarray:
    import cv2

    h, w = image.shape[:2]
    if w <= THUMBNAIL_WIDTH:
        return image
    return cv2.resize(image, (THUMBNAIL_WIDTH, max(1, round(h * THUMBNAIL_WIDTH / w))), interpolation=cv2.INTER_AREA)


class Viewer:
    """A viser server showing the scenes of ``paths`` (see the module's docstring); ``stop()`` ends it.

    Args:
        paths: prediction ``.npz`` files (:func:`find_scenes`).
        host, port: where the server listens (``127.0.0.1``: this machine only; ``0.0.0.0``: the network).
        conf_percentile: the slider's start, in [0, 100): points at or below this percentile of the scene's
            confidence are hidden.
        max_points: points sent to the browser per scene, drawn uniformly per frame (the slider filters these).
        points_from: ``"depth"`` or ``"point_map"`` (:func:`load_scene`).
    """

    def __init__(self, paths: list[Path], host: str = "127.0.0.1", port: int = 8080, conf_percentile: float = 50.0,
                 max_points: int = 1_000_000, points_from: str = "depth") -> None:
        import viser

        if not paths:
            raise InputError("no scenes to show")
        if not 0 <= conf_percentile < 100:
            raise InputError(f"--conf-percentile must be in [0, 100), got {conf_percentile}")
        if max_points < 1:
            raise InputError(f"--max-points must be >= 1, got {max_points}")
        if points_from not in POINTS_FROM:
            raise InputError(f"points_from must be one of {POINTS_FROM}, got {points_from!r}")
        self.paths, self.max_points, self.points_from = list(paths), int(max_points), points_from
        first = load_scene(self.paths[0], points_from)  # a bad file fails before the server opens
        self.scene: ViewScene | None = None
        self.lock = threading.RLock()
        self.point_nodes: list = []  # per frame: its point cloud node
        self.camera_nodes: list = []  # per frame: its frustum node
        self.shown: list[int] = []
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        if self.server.get_port() != port:  # viser moves to the next free port; the user asked for this one
            taken = self.server.get_port()
            self.server.stop()
            raise OSError(f"port {port} is in use (another vggt-ft view?); choose another with --port (port {taken} "
                          "is free)")
        self.url = f"http://{'localhost' if host in ('0.0.0.0', '::') else host}:{port}"
        self.server.scene.set_up_direction("-y")  # OpenCV cameras: y points down
        gui = self.server.gui
        self.scene_choice = gui.add_dropdown("Scene", [p.stem for p in self.paths], initial_value=self.paths[0].stem,
                                             visible=len(self.paths) > 1)
        self.conf_slider = gui.add_slider("Confidence %", 0, 99, 1, float(conf_percentile),
                                          hint="hide points at or below this percentile of the scene's confidence")
        self.size_slider = gui.add_slider("Point size", 0.1, 5.0, 0.1, 1.0, hint="1: a pixel's footprint")
        self.show_cameras = gui.add_checkbox("Show cameras", True)
        self.all_frames = gui.add_checkbox("Show all frames", True)
        self.frame_slider = gui.add_slider("Frame", 0, 1, 1, 0)
        self.playing = gui.add_checkbox("Play", False)
        self.fps_slider = gui.add_slider("FPS", 1, 30, 1, 8)
        self.scene_choice.on_update(lambda _: self.show(self.scene_choice.value))
        self.conf_slider.on_update(lambda _: self.draw_points())
        self.size_slider.on_update(lambda _: self.draw_points())
        self.show_cameras.on_update(lambda _: self.update_visibility())
        self.all_frames.on_update(lambda _: self.update_visibility())
        self.frame_slider.on_update(lambda _: self.update_visibility())
        self.show(self.paths[0].stem, first)

    # ------------------------------------------------------------------------------------------------
    def show(self, name: str, scene: ViewScene | None = None) -> None:
        """Load scene ``name`` (a file stem of ``paths``; or take ``scene``, already loaded) and draw it."""
        if scene is None:
            scene = load_scene(next(p for p in self.paths if p.stem == name), self.points_from)
        with self.lock:
            self.scene = scene
            S = len(scene.points)
            # Which pixels go to the browser: valid ones, at most max_points per scene, drawn per frame.
            per_frame = max(1, self.max_points // S)
            self.index = [subsample(np.flatnonzero(scene.valid[t]), per_frame, seed=t) for t in range(S)]
            sample = np.concatenate([scene.points[t].reshape(-1, 3)[i] for t, i in enumerate(self.index)])
            centres = camera_centres(scene.extrinsics) if scene.extrinsics is not None else np.zeros((1, 3))
            distance = np.median(np.linalg.norm(sample - centres.mean(0), axis=-1)) if len(sample) else 1.0
            self.extent = float(distance) if np.isfinite(distance) and distance > 0 else 1.0
            # A point as wide as a pixel's footprint at the scene's distance (widened where points were dropped
            # for the browser), so the cloud looks solid at any resolution.
            focal = float(np.median(scene.intrinsics[:, 0, 0])) if scene.intrinsics is not None else 0.0
            spread = np.sqrt(max(scene.valid.sum(), 1) / max(len(sample), 1))
            self.point_size = self.extent / focal * spread if focal > 0 else 0.003 * self.extent
            self.server.scene.reset()
            self.camera_nodes = []
            self.point_nodes = [None] * S
            self.shown = [0] * S  # points drawn per frame
            self.frame_slider.max = max(S - 1, 1)
            self.frame_slider.value = 0
            self.frame_slider.visible = self.playing.visible = self.fps_slider.visible = S > 1
            self.all_frames.visible = S > 1
            self.all_frames.value = not scene.dynamic
            self._draw_cameras()
            self.draw_points()
            self._set_initial_camera(sample)

    def threshold(self) -> float:
        """The confidence a point must exceed: the slider's percentile of the scene's valid confidences."""
        scene = self.scene
        conf = np.concatenate([scene.conf[t].reshape(-1)[i] for t, i in enumerate(self.index)])
        percentile = float(self.conf_slider.value)
        if percentile <= 0 or not len(conf):
            return -np.inf
        return float(np.percentile(conf, percentile))

    def draw_points(self) -> None:
        """(Re)draw every frame's points above the confidence threshold, at the slider's size."""
        with self.lock:
            scene, threshold = self.scene, self.threshold()
            size = self.point_size * float(self.size_slider.value)
            for t, index in enumerate(self.index):
                keep = index[scene.conf[t].reshape(-1)[index] > threshold]
                node = self.server.scene.add_point_cloud(
                    f"/frame_{t:04d}/points", points=scene.points[t].reshape(-1, 3)[keep],
                    colors=scene.colors[t].reshape(-1, 3)[keep], point_size=size, point_shape="rounded",
                    visible=self._frame_visible(t))
                self.point_nodes[t] = node
                self.shown[t] = len(keep)

    def _draw_cameras(self) -> None:
        import viser.transforms as tf

        scene = self.scene
        if scene.extrinsics is None:
            self.camera_nodes = []
            return
        H, W = scene.points.shape[1:3]
        colors = frustum_colors(len(scene.extrinsics))
        self.camera_nodes = []
        for t, (E, K) in enumerate(zip(scene.extrinsics, scene.intrinsics)):
            R_wc = E[:, :3].T  # world-from-camera rotation; the frustum looks along its +z, y down (OpenCV)
            fov = min(2 * np.arctan2(H / 2, K[1, 1]), np.radians(160))  # a fisheye's > 180 degrees cannot be drawn
            node = self.server.scene.add_camera_frustum(
                f"/frame_{t:04d}/camera", fov=float(fov), aspect=W / H, scale=0.1 * self.extent, thickness=1.5,
                thickness_units="screen",
                color=tuple(int(c) for c in colors[t]), image=_thumbnail(scene.colors[t]),
                wxyz=tf.SO3.from_matrix(R_wc).wxyz, position=-R_wc @ E[:, 3], visible=self._camera_visible(t))
            self.camera_nodes.append(node)

    def _set_initial_camera(self, sample: np.ndarray) -> None:
        """Start behind frame 0's camera, looking at the points' median, OpenCV's -y up."""
        scene = self.scene
        look_at = np.median(sample, axis=0) if len(sample) else np.zeros(3)
        if scene.extrinsics is not None:
            R_wc = scene.extrinsics[0, :, :3].T
            centre = -R_wc @ scene.extrinsics[0, :, 3]
            position, up = centre - 0.5 * self.extent * R_wc[:, 2], -R_wc[:, 1]
        else:
            position, up = look_at - np.array([0.0, 0.0, 2.0 * self.extent]), np.array([0.0, -1.0, 0.0])
        camera = self.server.initial_camera
        camera.position, camera.look_at, camera.up = tuple(position), tuple(look_at), tuple(up)
        for client in self.server.get_clients().values():
            client.camera.position, client.camera.look_at = tuple(position), tuple(look_at)

    # ------------------------------------------------------------------------------------------------
    def _frame_visible(self, t: int) -> bool:
        return bool(self.all_frames.value) or t == int(self.frame_slider.value)

    def _camera_visible(self, t: int) -> bool:
        return bool(self.show_cameras.value) and self._frame_visible(t)

    def update_visibility(self) -> None:
        """Show all frames, or only the timeline's frame; cameras as the checkbox says."""
        with self.lock:
            for t, node in enumerate(self.point_nodes):
                if node is not None:  # None: the scene is being drawn
                    node.visible = self._frame_visible(t)
            for t, node in enumerate(self.camera_nodes):
                node.visible = self._camera_visible(t)

    def step(self) -> None:
        """The timeline's next frame (wrapping), as ``Play`` advances it."""
        with self.lock:
            S = len(self.point_nodes)
            self.frame_slider.value = (int(self.frame_slider.value) + 1) % max(S, 1)
            self.update_visibility()

    def serve_forever(self) -> None:
        """Until Ctrl-C: advance the timeline while ``Play`` is on."""
        try:
            while True:
                if self.playing.value and len(self.point_nodes) > 1:
                    if self.all_frames.value:
                        self.all_frames.value = False  # playing shows one frame at a time
                        self.update_visibility()
                    self.step()
                time.sleep(1.0 / max(float(self.fps_slider.value), 1.0))
        except KeyboardInterrupt:
            pass
        finally:
            self.stop()

    def stop(self) -> None:
        self.server.stop()
