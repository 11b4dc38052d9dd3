"""ScanNet++ DSLR scenes, fisheye images read natively (Kannala-Brandt), as fine-tuning scenes with ray depth.

Layout (the release, as ``scannetpp/scannetpp``'s ``common/scene_release.py`` names it)::

    <root>/splits/<split>.txt                 one scene id a line (nvs_sem_train, nvs_sem_val, ...)
    <root>/data/<scene>/dslr/
        resized_images/<name>.JPG             the fisheye photos
        resized_anon_masks/<name>.png         anonymisation masks: 0 = anonymised (painted over), else keep
        colmap/cameras.txt, images.txt        one OPENCV_FISHEYE camera; world-to-camera poses
        nerfstudio/transforms.json            the same cameras for nerfstudio, plus has_mask and per-frame
                                              file_path, mask_path, is_bad
    <render_root>/<scene>/dslr/render_depth/<stem>.png
                                              depth rendered from the mesh by the toolbox's common/render.py

Facts from the toolbox and its renderer, and how they are used here:

- Depth is not released: ``common/render.py`` renders it with renderpy (liu115/renderpy) at the COLMAP camera's
  size and writes ``uint16`` millimetres, 0 = no surface, clipped by near / far planes 0.05 m and 20 m. Its
  intended default output folder is ``<root>/data``, the default ``render_root`` here (the script computes that
  default but builds its paths from the config's ``output_dir``: set it). renderpy's fisheye vertex shader
  (``src/opengl/opengl.h``) distorts x and y only and writes the camera-frame z: the value is z-depth, converted
  here to range along each pixel's Kannala-Brandt ray, ``z / ray_z``. A z-depth cannot describe rays at or past
  90 degrees (z <= 0), which would have no depth; the released lenses stay below 90 degrees inside the image
  (two calibrations checked: corners at 86-87 and 84-85 degrees, monotone up to 104 and 124 degrees).
- renderpy takes COLMAP's principal point as if pixel centres were integers (ETH3D camera classes,
  ``convertIntrinsicToProjection``: pixel ``i`` looks along ``(i - cx) / fx``), half a pixel from COLMAP's
  convention, which the photos follow. The conversion to range uses the renderer's own rays
  (``depth_pixel_offset``); each depth pixel stays on the photo's pixel grid, half a source pixel off.
- ``colmap/images.txt`` holds world-to-camera poses, i.e. OpenCV camera-from-world: used as they are.
  ``transforms.json`` holds camera-to-world in nerfstudio axes and another world frame: the toolbox writes it
  (``common/utils/nerfstudio.py``, ``convert_frames``) as ``P @ inverse(w2c) @ diag(1, -1, -1, 1)``, the columns
  flipping camera y and z (OpenCV to OpenGL axes) and ``P = [[0, 1, 0, 0], [1, 0, 0, 0], [0, 0, -1, 0],
  [0, 0, 0, 1]]`` swapping world x and y and negating z. :func:`check_transforms` requires both files to agree up
  to that transform (and the intrinsics too).
- The masks' convention: the toolbox's resizing and undistortion keep 255 as valid and 0 as invalid, and its NVS
  evaluation (``eval/nvs.py``) uses ``mask > 0`` when ``has_mask`` is true; so do we. Frames marked ``is_bad``
  are skipped (a frame without the field counts as good).

Checked as they are read (an :class:`~vggt_ft.errors.InputError` naming the file and field): the split file and
transforms.json are UTF-8; scene ids are plain folder names and ``mask_path`` a name inside the masks folder
(neither absolute nor with a ``..`` component); colmap/ as :mod:`vggt_ft.data.colmap` checks it (finite, positive
intrinsics, finite non-zero quaternions, image names inside the images folder).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from ..cameras import CAMERA_MODELS
from ..errors import InputError
from ..images import read_image_file, read_rgb
from ..io import read_utf8
from .colmap import (ColmapCamera, ColmapImage, fisheye_camera, image_extrinsics, read_cameras, read_images,
                     relative_name_problem)
from .roots import require_root
from .transforms import camera_views_to_scene, reference_target_hw, sample_frames, scene_item

__all__ = ["NERFSTUDIO_FROM_COLMAP_WORLD", "ScanNetPPDslrScenes", "check_transforms", "nerfstudio_transform",
           "read_split"]

PATCH = 14
# transforms.json's world frame from COLMAP's (common/utils/nerfstudio.py: rows [1, 0, 2] and row 2 negated).
NERFSTUDIO_FROM_COLMAP_WORLD = np.array([[0, 1, 0, 0], [1, 0, 0, 0], [0, 0, -1, 0], [0, 0, 0, 1]], dtype=np.float64)
# OpenCV camera axes (x right, y down, z forward) to nerfstudio's OpenGL ones (y up, z backward).
_OPENGL_FROM_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


def read_split(path: str | os.PathLike) -> list[str]:
    """Scene ids of a ScanNet++ split file (one a line, blank lines ignored)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"ScanNet++ split file not found: {path}")
    text = read_utf8(path, "ScanNet++ writes its split files as UTF-8")
    scenes = []
    for number, line in enumerate(text.splitlines(), 1):
        if line.strip():
            scenes.append(_scene_id(line.strip(), f"{path}:{number}"))
    if not scenes:
        raise InputError(f"{path}: the split file lists no scenes")
    return scenes


def _scene_id(scene: str, where: str) -> str:
    """A scene id names one folder of ``<root>/data``: a path there would read another folder's files."""
    problem = relative_name_problem(scene) or ("has a '/'" if "/" in scene or "\\" in scene else None)
    if problem or scene == ".":
        raise InputError(f"{where}: scene id {scene!r} {problem or 'is the data folder itself'}; expected a scene "
                         "folder name of <root>/data (such as 0a5c013435)")
    return scene


def nerfstudio_transform(extrinsics: np.ndarray) -> np.ndarray:
    """The ``transform_matrix [4, 4]`` the toolbox writes to transforms.json for an OpenCV camera-from-world
    ``[3, 4]`` pose."""
    world_from_camera = np.linalg.inv(np.concatenate([extrinsics, [[0.0, 0.0, 0.0, 1.0]]]))
    return NERFSTUDIO_FROM_COLMAP_WORLD @ world_from_camera @ _OPENGL_FROM_OPENCV


def check_transforms(scene: str, transforms: dict, images: dict[str, ColmapImage], camera: ColmapCamera,
                     tolerance: float = 1e-3, source: str | os.PathLike = "transforms.json") -> None:
    """Require transforms.json to describe the cameras of colmap/ (``images`` by file name): every frame's
    ``transform_matrix`` equal to :func:`nerfstudio_transform` of its COLMAP pose (largest entry difference at most
    ``tolerance``, metres for the translation), and ``fl_x fl_y cx cy k1..k4 w h`` equal to ``camera``'s.
    InputError naming the scene, the frame and the difference otherwise."""
    if camera.model != "OPENCV_FISHEYE":
        raise InputError(f"ScanNet++ scene {scene}: colmap/cameras.txt camera {camera.id} is {camera.model}, expected "
                         "OPENCV_FISHEYE (the DSLR's model)")
    params = dict(zip(("fl_x", "fl_y", "cx", "cy", "k1", "k2", "k3", "k4"), camera.params))
    params.update(w=camera.width, h=camera.height)
    for key, expected in params.items():
        value = transforms.get(key)
        if not isinstance(value, (int, float)) or not math.isclose(value, expected, rel_tol=1e-6, abs_tol=1e-9):
            raise InputError(f"ScanNet++ scene {scene}: {source}: {key} is {value!r}, but colmap/cameras.txt "
                             f"camera {camera.id} ({camera.model}) has {expected!r}")
    for frame in _frames(transforms, source, test_frames=True):
        name = frame["file_path"]
        if name not in images:
            raise InputError(f"ScanNet++ scene {scene}: {source}: frame {name} is not in colmap/images.txt")
        matrix = np.asarray(frame.get("transform_matrix"), dtype=np.float64)
        if matrix.shape != (4, 4) or not np.isfinite(matrix).all():
            raise InputError(f"ScanNet++ scene {scene}: {source}: frame {name}: transform_matrix must be a finite "
                             f"4x4 matrix, got shape {list(matrix.shape)}")
        error = np.abs(matrix - nerfstudio_transform(image_extrinsics(images[name]))).max()
        if error > tolerance:
            raise InputError(
                f"ScanNet++ scene {scene}: frame {name}: {source} transform_matrix disagrees with colmap/images.txt "
                f"by {error:.3g} (tolerance {tolerance:g}) after the toolbox's conversion (world x/y swapped and z "
                "negated, camera y/z flipped); set check_transforms=False to use images.txt regardless"
            )


def _frames(transforms: dict, source, test_frames: bool) -> list[dict]:
    keys = ("frames", "test_frames") if test_frames else ("frames",)
    frames = []
    for key in keys:
        listed = transforms.get(key, [])
        if not isinstance(listed, list):
            raise InputError(f"{source}: {key} must be a list of frames, got {type(listed).__name__}")
        for frame in listed:
            if not isinstance(frame, dict) or not isinstance(frame.get("file_path"), str):
                raise InputError(f"{source}: every entry of {key} needs a file_path, got {frame!r:.200}")
            frames.append(frame)
    return frames


@dataclass
class _Frame:
    name: str  # file name in resized_images (and in colmap/images.txt)
    extrinsics: np.ndarray  # [3, 4] OpenCV camera-from-world
    camera: ColmapCamera
    mask: str | None  # file name in resized_anon_masks, None when the scene has no masks


@dataclass
class _Scene:
    id: str
    dslr: Path
    frames: list[_Frame]  # usable frames (is_bad skipped), sorted by name


class ScanNetPPDslrScenes(Dataset):
    """ScanNet++ DSLR scenes as multi-frame fisheye scenes (see the module docstring for the layout and facts).

    Args:
        root: the dataset folder holding ``data/`` and ``splits/``; from a recipe, ``--data.root``.
        split: scenes of ``<root>/splits/<split>.txt`` (e.g. ``nvs_sem_train``, ``nvs_sem_val``).
        scenes: scene ids to use instead of a split file.
        render_root: folder of the rendered depth, ``<render_root>/<scene>/dslr/render_depth/<stem>.png``
            (default ``<root>/data``, where ``common/render.py`` writes by default); from a recipe,
            ``--data.depth_root``.
        num_frames: frames per item when the item is a plain index.
        out_hw: fixed output ``(H, W)``, multiples of 14; by default :func:`reference_target_hw` of the photos'
            size with ``long_side``.
        long_side: long output side when ``out_hw`` is not given (a multiple of 14).
        seed: base seed of the frame sampling; an item's frames depend on ``(seed, epoch, index, num_frames)``.
        centre_principal_point: crop around the principal point first (the reference trainer's processing);
            otherwise scale-and-centre-crop.
        test_frames: also use the NVS ``test_frames`` (not released for NVS test scenes: leave them out there).
        skip_bad: leave out frames marked ``is_bad``.
        load_depth: read the rendered depth (else ``ray_depth`` is 0 and ``valid`` false everywhere).
        check_transforms: require transforms.json to agree with colmap/ (:func:`check_transforms`), once per
            scene when it is first loaded.
        pose_tolerance: largest allowed difference of a transform_matrix entry (metres for the translation).
        depth_pixel_offset: how far right and down of the photos' principal point the depth renderer's lies, in
            pixels: 0.5 for renderpy (``common/render.py``), 0 for depth rendered in COLMAP's convention.

    Scenes are read when first used (ScanNet++'s images.txt files are large), then kept. Items: ``index`` or
    ``(index, num_frames)``. Returns float32 ``images [S, 3, H, W]``, ``ray_depth [S, H, W]`` (range),
    ``depth [S, H, W]`` (z), ``world_points`` / ``cam_points [S, H, W, 3]`` (0 where invalid), ``valid [S, H, W]``
    bool (a ray, a rendered depth, not anonymised), ``extrinsics [S, 3, 4]`` (the COLMAP world frame),
    ``intrinsics [S, 3, 3]``, ``distortion [S, 4]``, ``camera_model [S]`` int64 (kannala_brandt), ``frame_indices
    [S]`` int64 (positions among the scene's usable frames sorted by name; drawn in random order, repeated when
    there are fewer than ``S``), ``frame_names`` (list of ``S`` str: the photos' file names as released, e.g.
    ``DSC00001.JPG``; batched by :class:`~vggt_ft.data.SceneDataModule`, one such list per scene, ``[b][s]``) and
    ``name`` (the scene id).
    """

    takes_frame_count = True  # items may be (index, num_frames): see SceneDataModule
    data_roots = {"root": "root", "render_root": "depth_root"}  # filled by vggt-ft (vggt_ft.data.roots)

    def __init__(
        self,
        root: str | os.PathLike | None = None,
        split: str | None = "nvs_sem_train",
        scenes: Sequence[str] | None = None,
        render_root: str | os.PathLike | None = None,
        num_frames: int = 8,
        out_hw: Sequence[int] | None = None,
        long_side: int = 518,
        seed: int = 0,
        centre_principal_point: bool = True,
        test_frames: bool = True,
        skip_bad: bool = True,
        load_depth: bool = True,
        check_transforms: bool = True,
        pose_tolerance: float = 1e-3,
        depth_pixel_offset: float = 0.5,
    ) -> None:
        self.root = require_root(root, "ScanNetPPDslrScenes", "root")
        if scenes is None:
            if split is None:
                raise InputError("ScanNetPPDslrScenes needs a split or a list of scenes")
            scenes = read_split(self.root / "splits" / f"{split}.txt")
        else:
            scenes = [_scene_id(str(scene), "ScanNetPPDslrScenes scenes")
                      for scene in ([scenes] if isinstance(scenes, str) else scenes)]
        self.scene_ids = [str(scene) for scene in scenes]
        if not self.scene_ids:
            raise InputError("ScanNetPPDslrScenes needs at least one scene")
        for scene in self.scene_ids:
            if not (self.root / "data" / scene / "dslr").is_dir():
                raise FileNotFoundError(f"ScanNet++ scene {scene}: no DSLR folder {self.root / 'data' / scene}/dslr")
        if out_hw is not None and (len(out_hw) != 2 or any(int(v) <= 0 or int(v) % PATCH for v in out_hw)):
            raise InputError(f"out_hw must be two positive multiples of {PATCH}, got {list(out_hw)}")
        if long_side <= 0 or long_side % PATCH:
            raise InputError(f"long_side must be a positive multiple of {PATCH}, got {long_side}")
        self.render_root = Path(render_root) if render_root is not None else self.root / "data"
        self.num_frames, self.out_hw, self.long_side = int(num_frames), out_hw, int(long_side)
        self.seed, self.epoch = int(seed), 0
        self.centre_principal_point, self.test_frames, self.skip_bad = centre_principal_point, test_frames, skip_bad
        self.load_depth, self.check_transforms = load_depth, check_transforms
        self.pose_tolerance, self.depth_pixel_offset = float(pose_tolerance), float(depth_pixel_offset)
        self._scenes: dict[int, _Scene] = {}

    def __len__(self) -> int:
        return len(self.scene_ids)

    def set_epoch(self, epoch: int) -> None:
        """Draw different frames for the same item in a new epoch."""
        self.epoch = int(epoch)

    def load_scene(self, index: int) -> _Scene:
        """Scene ``index``'s cameras and usable frames (read once, then kept)."""
        if index in self._scenes:
            return self._scenes[index]
        scene_id = self.scene_ids[index]
        dslr = self.root / "data" / scene_id / "dslr"
        cameras_file, images_file = dslr / "colmap" / "cameras.txt", dslr / "colmap" / "images.txt"
        for path in (cameras_file, images_file):
            if not path.is_file():
                raise FileNotFoundError(f"ScanNet++ scene {scene_id}: missing {path}")
        cameras = read_cameras(cameras_file)
        images = {}
        for image in read_images(images_file, with_points=False).values():
            if image.camera_id not in cameras:
                raise InputError(f"{images_file}: image {image.name!r} uses camera {image.camera_id}, not in "
                                 f"{cameras_file}")
            fisheye_camera(cameras[image.camera_id], cameras_file)  # only Kannala-Brandt models: else an error
            # transforms.json names frames by file name (the toolbox drops any folder of the COLMAP name).
            images[image.name.split("/")[-1]] = image
        transforms_file = dslr / "nerfstudio" / "transforms.json"
        try:
            transforms = json.loads(read_utf8(transforms_file, "JSON files are UTF-8"))
        except FileNotFoundError:
            raise FileNotFoundError(f"ScanNet++ scene {scene_id}: missing {transforms_file}") from None
        except json.JSONDecodeError as error:
            raise InputError(f"{transforms_file}: not valid JSON ({error})") from None
        if not isinstance(transforms, dict):
            raise InputError(f"{transforms_file}: expected a JSON object, got {type(transforms).__name__}")
        if self.check_transforms:
            camera_ids = {image.camera_id for image in images.values()}
            if len(camera_ids) != 1:
                raise InputError(f"ScanNet++ scene {scene_id}: {images_file} uses {len(camera_ids)} cameras, "
                                 "transforms.json describes one")
            check_transforms(scene_id, transforms, images, cameras[camera_ids.pop()], self.pose_tolerance,
                             transforms_file)
        has_mask = bool(transforms.get("has_mask", False))
        frames = []
        for frame in _frames(transforms, transforms_file, self.test_frames):
            name = frame["file_path"]
            if self.skip_bad and frame.get("is_bad", False):
                continue
            if name not in images:
                raise InputError(f"ScanNet++ scene {scene_id}: {transforms_file}: frame {name} is not in {images_file}")
            image = images[name]
            # The toolbox names masks after the photo when mask_path is absent (common/utils/nerfstudio.py).
            mask = frame.get("mask_path", name.replace(".JPG", ".png")) if has_mask else None
            problem = "is not a string" if mask is not None and not isinstance(mask, str) else (
                mask is not None and relative_name_problem(mask))
            if problem:
                raise InputError(f"{transforms_file}: frame {name}: mask_path {mask!r:.200} {problem}; expected a "
                                 "file name in dslr/resized_anon_masks")
            frames.append(_Frame(name, image_extrinsics(image), cameras[image.camera_id], mask))
        if not frames:
            raise InputError(f"ScanNet++ scene {scene_id}: {transforms_file} lists no usable frames "
                             f"(is_bad frames {'skipped' if self.skip_bad else 'kept'})")
        frames.sort(key=lambda f: f.name)
        self._scenes[index] = _Scene(scene_id, dslr, frames)
        return self._scenes[index]

    def depth_path(self, scene: str, name: str) -> Path:
        """Where common/render.py writes the depth of photo ``name``: its name up to the first dot, ``.png``."""
        return self.render_root / scene / "dslr" / "render_depth" / (name.split(".")[0] + ".png")

    def load_view(self, scene: _Scene, frame: _Frame) -> dict:
        """One frame at its own resolution, as :func:`camera_views_to_scene` takes it."""
        K, distortion = fisheye_camera(frame.camera, scene.dslr / "colmap" / "cameras.txt")
        image_path = scene.dslr / "resized_images" / frame.name
        image = read_rgb(image_path)
        size = (frame.camera.height, frame.camera.width)
        if image.shape[:2] != size:
            raise InputError(f"{image_path}: image is {image.shape[1]}x{image.shape[0]}, but camera "
                             f"{frame.camera.id} in colmap/cameras.txt is {size[1]}x{size[0]}")
        view = {
            "image": torch.from_numpy(image).permute(2, 0, 1),
            "intrinsics": torch.from_numpy(K),
            "distortion": torch.from_numpy(distortion),
            "camera_model": CAMERA_MODELS.index("kannala_brandt"),
            "extrinsics": torch.from_numpy(frame.extrinsics),
        }
        if frame.mask is not None:
            mask_path = scene.dslr / "resized_anon_masks" / frame.mask
            mask = read_image_file(mask_path, cv2.IMREAD_GRAYSCALE)
            if mask.shape != size:
                raise InputError(f"{mask_path}: mask is {mask.shape[1]}x{mask.shape[0]}, image {image_path} is "
                                 f"{size[1]}x{size[0]}")
            view["mask"] = torch.from_numpy(mask > 0)
        if self.load_depth:
            depth_path = self.depth_path(scene.id, frame.name)
            if not depth_path.is_file():
                raise FileNotFoundError(f"ScanNet++ rendered depth missing: {depth_path} (render it with the "
                                        "toolbox's common/render.py, render_dslr: true, or set load_depth=False)")
            raw = read_image_file(depth_path, cv2.IMREAD_UNCHANGED)
            if raw.dtype != np.uint16 or raw.ndim != 2:
                raise InputError(f"{depth_path}: expected a single-channel 16-bit PNG of millimetres, got "
                                 f"{raw.dtype} {list(raw.shape)}")
            if raw.shape != size:
                raise InputError(f"{depth_path}: depth is {raw.shape[1]}x{raw.shape[0]}, image {image_path} is "
                                 f"{size[1]}x{size[0]}")
            view["depth"] = torch.from_numpy(raw.astype(np.float64) / 1000.0)
            depth_k = K.copy()
            depth_k[:2, 2] += self.depth_pixel_offset
            view["depth_intrinsics"] = torch.from_numpy(depth_k)
        return view

    def __getitem__(self, item) -> dict:
        index, num_frames = scene_item(item, self.num_frames)
        if not 0 <= index < len(self):
            raise IndexError(f"scene index {index} out of range for {len(self)} ScanNet++ scenes")
        scene = self.load_scene(index)
        rng = np.random.default_rng([self.seed, self.epoch, index, num_frames])
        positions = sample_frames(len(scene.frames), num_frames, rng)
        views = [self.load_view(scene, scene.frames[i]) for i in positions]
        out_hw = self.out_hw
        if out_hw is None:
            out_hw = reference_target_hw(*views[0]["image"].shape[1:], long_side=self.long_side)
        out = camera_views_to_scene(views, out_hw, self.centre_principal_point)
        out["frame_indices"] = torch.tensor(positions, dtype=torch.int64)
        out["frame_names"] = [scene.frames[i].name for i in positions]
        out["name"] = scene.id
        return out
