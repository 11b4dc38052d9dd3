"""Datasets of the novel-view-synthesis task: context views with images, target views with cameras and images.

Sample format (every dataset here returns it):

- ``context_images [Sc, 3, H, W]`` float32 RGB in [0, 1]; ``target_images [St, 3, H, W]`` likewise;
- ``context_extrinsics [Sc, 3, 4]``, ``target_extrinsics [St, 3, 4]`` float32 OpenCV camera-from-world, already
  normalised by :func:`~vggt_ft.tasks.nvs.rays.normalize_cameras` into the first context view's camera frame (its
  extrinsics are ``[I | 0]``), with the scale set by the context cameras only;
- ``context_intrinsics [Sc, 3, 3]``, ``target_intrinsics [St, 3, 3]`` float32 pixels of the ``H x W`` images, in
  vggt-ft's convention (integer pixel coordinates at pixel centres);
- ``scale`` float32 scalar: original world units per normalised unit;
- ``context_indices [Sc]``, ``target_indices [St]`` int64: frame indices in the source's frame list;
- ``name`` str: the camera JSON's ``scene_name`` where it has one, else the object folder's / scene JSON's name.

``H = W = 224`` by default (a multiple of VGGT's patch size 14); images are resized to cover that size and
centre-cropped by :func:`vggt_ft.data.transforms.resize_crop`, which updates the intrinsics.

On-disk layouts:

- objects (:class:`ObjectViewsDataset`, as GS-LRM / LaCT publish rendered objects, e.g. GSO): ``root/<object>/
  opencv_cameras.json`` = ``{"frames": [{"file_path", "w", "h", "fx", "fy", "cx", "cy", "w2c"}, ...]}`` with
  ``file_path`` relative to the object folder (or absolute), ``w2c`` a 4x4 (or 3x4) OpenCV world-to-camera matrix,
  ``fx .. cy`` in pixels of a ``w x h`` image; images RGB(A), composited on white where they have alpha.
- scenes (:class:`SceneViewsDataset`, LVSM's RealEstate10K preprocessing ``process_data.py``): one JSON per scene,
  ``{"scene_name", "frames": [{"image_path", "fxfycxcy": [fx, fy, cx, cy], "w2c": 4x4}, ...]}`` in pixels of the
  stored image, listed one path a line in ``full_list.txt`` (LVSM: ``<out>/<split>/full_list.txt`` listing
  ``<out>/<split>/metadata/<scene>.json``).
- evaluation index (both): ``{"<name>": {"context": [i, ...], "target": [j, ...]}, ...}``; ``null`` entries are
  skipped (pixelSplat / LVSM ``evaluation_index_re10k.json``).

Principal points in these JSONs are measured from the image corner (``cx = w / 2`` is the image centre; LVSM adds
0.5 to pixel indices when casting rays), so by default they are converted to vggt-ft's convention by subtracting
half a pixel: ``principal_point_origin="centre"`` takes them as they are.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from vggt_ft.errors import InputError
from vggt_ft.images import read_rgb
from vggt_ft.data.roots import require_root
from vggt_ft.data.synthetic import SceneConfig, render_scene
from vggt_ft.data.transforms import resize_crop
from vggt_ft.tasks.nvs.rays import SCALE_MODES, normalize_cameras

__all__ = [
    "NVSDataError",
    "ObjectViewsDataset",
    "SceneViewsDataset",
    "SyntheticObjectViews",
    "load_rgb",
    "load_view_index",
    "make_sample",
]

OBJECT_CAMERAS_FILE = "opencv_cameras.json"
SCENE_LIST_FILE = "full_list.txt"
_OBJECT_FRAME_KEYS = ("file_path", "w", "h", "fx", "fy", "cx", "cy", "w2c")
_SCENE_FRAME_KEYS = ("image_path", "fxfycxcy", "w2c")
_ORIGINS = ("corner", "centre")
_SPLITS = ("train", "val", "test")


class NVSDataError(InputError):
    """A malformed NVS data file; the message names the file and the field."""


# --------------------------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------------------------


def _read_json(path: Path):
    if not path.is_file():
        raise FileNotFoundError(f"NVS data: {path} does not exist")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise NVSDataError(f"{path}: not valid JSON ({err})") from None


def _camera_json(path: Path, keys: Sequence[str]) -> dict:
    """A camera JSON ``{"frames": [...], ...}``, each frame checked for ``keys``."""
    data = _read_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("frames"), list):
        raise NVSDataError(f"{path}: expected an object with a 'frames' list")
    for i, frame in enumerate(data["frames"]):
        missing = [k for k in keys if not isinstance(frame, dict) or k not in frame]
        if missing:
            raise NVSDataError(f"{path}: frames[{i}] has no key {missing[0]!r} (expected keys {list(keys)})")
    return data


def load_rgb(path: str | Path, background: float = 1.0) -> torch.Tensor:
    """An image file as ``[3, H, W]`` float32 RGB in [0, 1], alpha composited onto ``background`` (white by default):
    :func:`vggt_ft.images.read_rgb` as a tensor."""
    try:
        rgb = read_rgb(path, background)
    except ValueError as err:
        raise FileNotFoundError(f"NVS data: cannot read image {path}: {err}") from err
    return torch.from_numpy(rgb).permute(2, 0, 1).contiguous()


def load_view_index(path: str | Path) -> dict[str, dict[str, list[int]]]:
    """Read an evaluation index ``{name: {"context": [...], "target": [...]}}``, dropping ``null`` entries."""
    path = Path(path)
    data = _read_json(path)
    if not isinstance(data, dict):
        raise NVSDataError(f"{path}: expected an object mapping names to {{'context': [...], 'target': [...]}}")
    index = {}
    for name, views in data.items():
        if views is None:
            continue
        for key in ("context", "target"):
            if not isinstance(views, dict) or key not in views:
                raise NVSDataError(f"{path}: entry {name!r} has no key {key!r}")
            if not isinstance(views[key], list) or not all(isinstance(i, int) for i in views[key]):
                raise NVSDataError(f"{path}: entry {name!r} field {key!r} must be a list of frame indices")
        index[name] = {"context": list(views["context"]), "target": list(views["target"])}
    return index


# --------------------------------------------------------------------------------------------------------------
# Cameras and samples
# --------------------------------------------------------------------------------------------------------------


def _intrinsics(fx, fy, cx, cy, origin: str) -> torch.Tensor:
    shift = 0.5 if origin == "corner" else 0.0
    return torch.tensor([[fx, 0.0, cx - shift], [0.0, fy, cy - shift], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _extrinsics(w2c, path: Path, i: int) -> torch.Tensor:
    matrix = torch.as_tensor(np.asarray(w2c, dtype=np.float64))
    if tuple(matrix.shape) not in ((4, 4), (3, 4)):
        raise NVSDataError(f"{path}: frames[{i}]['w2c'] must be a 4x4 or 3x4 matrix, got shape {list(matrix.shape)}")
    return matrix[:3]


def make_sample(
    images: torch.Tensor,
    extrinsics: torch.Tensor,
    intrinsics: torch.Tensor,
    num_context: int,
    name: str,
    indices: Sequence[int] | None = None,
    scale_mode: str = "mean",
) -> dict:
    """Split ``S`` views (context first) into a sample, normalising the cameras into view 0's frame.

    Args:
        images: ``[S, 3, H, W]`` in [0, 1]; extrinsics ``[S, 3, 4]`` camera-from-world; intrinsics ``[S, 3, 3]``.
        num_context: ``Sc``; the remaining ``S - Sc`` views are targets.
        name: the sample's name; indices: the views' frame indices (default ``0 .. S-1``).
        scale_mode: see :func:`~vggt_ft.tasks.nvs.rays.normalize_cameras` (scale from the context views).

    Returns:
        The sample dict described in the module docstring.
    """
    num = images.shape[0]
    if not 1 <= num_context < num:
        raise ValueError(f"num_context must be in [1, {num - 1}] for {num} views, got {num_context}")
    extrinsics, scale = normalize_cameras(extrinsics.to(torch.float64), 0, scale_mode, scale_views=num_context)
    indices = torch.arange(num) if indices is None else torch.as_tensor(list(indices), dtype=torch.int64)
    f32 = torch.float32
    c = num_context
    return {
        "context_images": images[:c].to(f32).contiguous(),
        "context_extrinsics": extrinsics[:c].to(f32).contiguous(),
        "context_intrinsics": intrinsics[:c].to(f32).contiguous(),
        "target_images": images[c:].to(f32).contiguous(),
        "target_extrinsics": extrinsics[c:].to(f32).contiguous(),
        "target_intrinsics": intrinsics[c:].to(f32).contiguous(),
        "scale": scale.to(f32),
        "context_indices": indices[:c],
        "target_indices": indices[c:],
        "name": name,
    }


def _image_hw(image_size: int | Sequence[int]) -> tuple[int, int]:
    hw = (image_size, image_size) if isinstance(image_size, int) else tuple(int(s) for s in image_size)
    if len(hw) != 2 or min(hw) <= 0 or any(s % 14 for s in hw):
        raise ValueError(f"image_size must be positive multiples of 14 (VGGT's patch size), got {image_size!r}")
    return hw


class _ViewsDataset(Dataset):
    """Shared view selection, loading and sample assembly of the file-backed datasets."""

    frame_keys: tuple[str, ...] = ()

    def __init__(self, num_context, num_target, image_size, index_file, seed, split, scale_mode,
                 principal_point_origin) -> None:
        if num_context < 1 or num_target < 1:
            raise ValueError(f"num_context and num_target must be >= 1, got {num_context} and {num_target}")
        if split not in _SPLITS:
            raise ValueError(f"split must be one of {_SPLITS}, got {split!r}")
        if scale_mode not in SCALE_MODES:
            raise ValueError(f"scale_mode must be one of {SCALE_MODES}, got {scale_mode!r}")
        if principal_point_origin not in _ORIGINS:
            raise ValueError(f"principal_point_origin must be one of {_ORIGINS}, got {principal_point_origin!r}")
        self.num_context, self.num_target = int(num_context), int(num_target)
        self.image_hw = _image_hw(image_size)
        self.index = load_view_index(index_file) if index_file is not None else None
        self.seed, self.split, self.epoch = int(seed), split, 0
        self.scale_mode, self.origin = scale_mode, principal_point_origin
        self.items: list[tuple[str, Path]] = []  # (name, camera JSON)

    def set_epoch(self, epoch: int) -> None:
        """Re-draw the training views: they are a function of ``(seed, epoch, index)``."""
        self.epoch = int(epoch)

    def _restrict_to_index(self, source: str) -> None:
        if self.index is None:
            return
        present = {name for name, _ in self.items}
        missing = sorted(set(self.index) - present)
        if missing:
            # Metrics over a subset of the benchmark are not comparable with published ones: say so.
            warnings.warn(f"{source}: {len(missing)} entries of the evaluation index are absent, e.g. {missing[:3]}",
                          stacklevel=3)
        self.items = [(name, path) for name, path in self.items if name in self.index]
        if not self.items:
            raise NVSDataError(f"{source}: none of its entries is named in the evaluation index file")

    def __len__(self) -> int:
        return len(self.items)

    def _rng(self, index: int) -> np.random.Generator:
        # Validation and test draw epoch-independent views, so metrics compare across epochs.
        epoch = self.epoch if self.split == "train" else 0
        return np.random.default_rng([self.seed, epoch, index])

    def _select(self, index: int, name: str, path: Path, num_frames: int) -> tuple[list[int], list[int]]:
        if self.index is not None and name in self.index:
            views = self.index[name]
            for i in views["context"] + views["target"]:
                if not 0 <= i < num_frames:
                    raise NVSDataError(f"evaluation index entry {name!r}: frame {i} is out of range for {path} "
                                       f"({num_frames} frames)")
            return views["context"], views["target"]
        return self._sample_views(self._rng(index), path, num_frames)

    def _sample_views(self, rng: np.random.Generator, path: Path, num_frames: int):
        raise NotImplementedError

    def _load_frame(self, frame: dict, path: Path, i: int):
        """``(image [3, h, w], intrinsics [3, 3] float64 of that image)`` of one frame."""
        raise NotImplementedError

    def __getitem__(self, index: int) -> dict:
        return self._item(index, _camera_json(self.items[index][1], self.frame_keys))

    def _item(self, index: int, data: dict) -> dict:
        name, path = self.items[index]
        frames = data["frames"]
        context, target = self._select(index, name, path, len(frames))
        images, intrinsics, extrinsics = [], [], []
        for i in list(context) + list(target):
            image, k = self._load_frame(frames[i], path, i)
            image, k, _, _ = resize_crop(image, k, self.image_hw)
            images.append(image)
            intrinsics.append(k)
            extrinsics.append(_extrinsics(frames[i]["w2c"], path, i))
        name = str(data.get("scene_name", name))
        return make_sample(torch.stack(images), torch.stack(extrinsics), torch.stack(intrinsics), len(context),
                           name, list(context) + list(target), self.scale_mode)


class ObjectViewsDataset(_ViewsDataset):
    """Rendered objects, one folder each with ``opencv_cameras.json`` (layout in the module docstring).

    Views: from ``index_file`` for the objects it names (the dataset then holds only those, and the index's view
    counts override ``num_context`` / ``num_target``); otherwise
    ``num_context + num_target`` distinct views drawn uniformly, a function of ``(seed, epoch, index)`` for
    ``split="train"`` (see :meth:`set_epoch`) and of ``(seed, index)`` for ``"val"`` / ``"test"``.
    A ``w x h`` in the JSON that differs from the image file's size rescales the intrinsics to the file.
    ``root``: the folder of object folders; from a recipe, ``--data.root`` (``--data.val_root`` for the val / test
    objects when they are another set, e.g. GSO).
    """

    frame_keys = _OBJECT_FRAME_KEYS
    data_roots = {"root": "root"}  # filled by vggt-ft from --data.root / --data.val_root (vggt_ft.data.roots)

    def __init__(
        self,
        root: str | Path | None = None,
        num_context: int = 4,
        num_target: int = 4,
        image_size: int | Sequence[int] = 224,
        index_file: str | Path | None = None,
        seed: int = 0,
        split: str = "train",
        scale_mode: str = "mean",
        principal_point_origin: str = "corner",
    ) -> None:
        super().__init__(num_context, num_target, image_size, index_file, seed, split, scale_mode,
                         principal_point_origin)
        self.root = require_root(root, "ObjectViewsDataset", "root")
        if not self.root.is_dir():
            raise FileNotFoundError(f"ObjectViewsDataset: root {self.root} is not a directory")
        self.items = [(d.name, d / OBJECT_CAMERAS_FILE) for d in sorted(self.root.iterdir())
                      if (d / OBJECT_CAMERAS_FILE).is_file()]
        if not self.items:
            raise FileNotFoundError(f"ObjectViewsDataset: no folder of {self.root} holds {OBJECT_CAMERAS_FILE}")
        self._restrict_to_index(str(self.root))

    def _sample_views(self, rng, path, num_frames):
        need = self.num_context + self.num_target
        if num_frames < need:
            raise NVSDataError(f"{path}: {num_frames} frames, fewer than num_context + num_target = {need}")
        views = rng.choice(num_frames, size=need, replace=False).tolist()
        return views[: self.num_context], views[self.num_context :]

    def _load_frame(self, frame, path, i):
        file = Path(frame["file_path"])
        image = load_rgb(file if file.is_absolute() else path.parent / file)
        height, width = image.shape[1:]
        # fx .. cy describe a w x h image; scale them to the file (exact in corner-origin coordinates).
        sx, sy = width / float(frame["w"]), height / float(frame["h"])
        k = _intrinsics(float(frame["fx"]) * sx, float(frame["fy"]) * sy, float(frame["cx"]) * sx,
                        float(frame["cy"]) * sy, self.origin)
        return image, k


class SceneViewsDataset(_ViewsDataset):
    """Scene videos in LVSM's RealEstate10K JSON layout (module docstring).

    ``source`` is a ``full_list.txt`` (one JSON path a line), a folder holding one (or else the ``*.json`` files
    of it or of its ``metadata/``), or a list of JSON paths. Names are the JSON file stems (as LVSM matches the
    index file). Relative ``image_path``
    values are looked up next to the JSON, then from the working directory.

    Views: from ``index_file`` for the scenes it names (the dataset then holds only those, with the index's view
    counts); otherwise LVSM's
    selector: a span of ``d`` frames, ``d`` uniform in ``[min_frame_dist, max_frame_dist]`` (clipped to the video),
    context = its two ends plus ``num_context - 2`` frames inside, targets ``num_target`` other frames inside,
    drawn as in :class:`ObjectViewsDataset`. A training scene too short for that is replaced by the next one that
    is long enough (LVSM re-draws a random scene); in ``"val"`` / ``"test"`` it is an error.
    """

    frame_keys = _SCENE_FRAME_KEYS

    def __init__(
        self,
        source: str | Path | Sequence[str | Path],
        num_context: int = 2,
        num_target: int = 3,
        image_size: int | Sequence[int] = 224,
        index_file: str | Path | None = None,
        seed: int = 0,
        split: str = "train",
        min_frame_dist: int = 25,
        max_frame_dist: int = 192,
        scale_mode: str = "mean",
        principal_point_origin: str = "corner",
    ) -> None:
        super().__init__(num_context, num_target, image_size, index_file, seed, split, scale_mode,
                         principal_point_origin)
        if not 1 <= min_frame_dist <= max_frame_dist:
            raise ValueError(f"need 1 <= min_frame_dist <= max_frame_dist, got {min_frame_dist}, {max_frame_dist}")
        self.min_frame_dist, self.max_frame_dist = int(min_frame_dist), int(max_frame_dist)
        paths, described = self._scene_paths(source)
        if not paths:
            raise FileNotFoundError(f"SceneViewsDataset: {described} lists no scene JSON")
        self.items = [(p.stem, p) for p in paths]
        self._restrict_to_index(described)

    @staticmethod
    def _scene_paths(source) -> tuple[list[Path], str]:
        if not isinstance(source, (str, Path)):
            return [Path(p) for p in source], "the scene list"
        source = Path(source)
        if source.is_dir():
            if (source / SCENE_LIST_FILE).is_file():
                source = source / SCENE_LIST_FILE
            else:
                folder = source / "metadata" if (source / "metadata").is_dir() else source
                return sorted(folder.glob("*.json")), str(folder)
        if not source.is_file():
            raise FileNotFoundError(f"SceneViewsDataset: {source} does not exist")
        if source.suffix == ".json":
            return [source], str(source)
        lines = [line.strip() for line in source.read_text().splitlines() if line.strip()]
        # Relative entries are relative to the list file's folder.
        return [Path(line) if Path(line).is_absolute() else source.parent / line for line in lines], str(source)

    def _span(self, num_frames: int) -> tuple[int, int] | None:
        hi = min(self.max_frame_dist, num_frames - 1)
        lo = min(self.min_frame_dist, hi)
        # The span's interior must hold the extra context views and all targets.
        if hi - 1 < self.num_context - 2 + self.num_target:
            return None
        return max(lo, self.num_context - 1 + self.num_target), hi

    def _sample_views(self, rng, path, num_frames):
        if self.num_context < 2:
            raise NVSDataError(f"{path}: LVSM's view selector takes the span's two ends as context, so it needs "
                               f"num_context >= 2 (got {self.num_context}); give fixed views in an index file")
        span = self._span(num_frames)
        if span is None:
            raise NVSDataError(
                f"{path}: {num_frames} frames cannot give {self.num_context} context views (the span's two ends and "
                f"frames inside) plus {self.num_target} targets inside a span of at most {self.max_frame_dist} frames"
            )
        dist = int(rng.integers(span[0], span[1] + 1))
        start = int(rng.integers(0, num_frames - dist))
        inside = rng.choice(np.arange(start + 1, start + dist), size=self.num_context - 2 + self.num_target,
                            replace=False).tolist()
        return [start, start + dist] + inside[: self.num_context - 2], inside[self.num_context - 2 :]

    def __getitem__(self, index: int) -> dict:
        if self.split != "train" or self.index is not None:
            return super().__getitem__(index)
        for step in range(len(self)):
            candidate = (index + step) % len(self)
            data = _camera_json(self.items[candidate][1], self.frame_keys)
            if self._span(len(data["frames"])) is not None:
                return self._item(candidate, data)
        raise NVSDataError(f"SceneViewsDataset: no scene is long enough for {self.num_context} context and "
                           f"{self.num_target} target views")

    def _load_frame(self, frame, path, i):
        file = Path(frame["image_path"])
        if not file.is_absolute() and (path.parent / file).is_file():
            file = path.parent / file
        image = load_rgb(file)
        values = frame["fxfycxcy"]
        if not isinstance(values, (list, tuple)) or len(values) != 4:
            raise NVSDataError(f"{path}: frames[{i}]['fxfycxcy'] must be 4 numbers [fx, fy, cx, cy], got {values!r}")
        return image, _intrinsics(*(float(v) for v in values), self.origin)


class SyntheticObjectViews(Dataset):
    """Procedural objects on white (the embedded default data): scene ``i`` is :func:`render_scene` with
    ``background="white"``, static objects and ``num_context + num_target`` cameras on an arc of a sphere looking
    at the origin, seed ``seed + i``.

    Views along the arc: context views are evenly spaced from its first to its last camera (view 0, the reference,
    is the first), targets are the cameras between them. Cameras are normalised as in the other datasets.
    """

    def __init__(
        self,
        num_scenes: int,
        num_context: int = 4,
        num_target: int = 2,
        image_size: int = 112,
        seed: int = 0,
        num_objects: int = 3,
        fov_deg: float = 50.0,
        scale_mode: str = "mean",
    ) -> None:
        if num_scenes < 0:
            raise ValueError(f"num_scenes must be >= 0, got {num_scenes}")
        if num_context < 1 or num_target < 1:
            raise ValueError(f"num_context and num_target must be >= 1, got {num_context} and {num_target}")
        self.num_scenes, self.num_context, self.num_target = int(num_scenes), int(num_context), int(num_target)
        self.image_hw = _image_hw(image_size)
        self.seed, self.num_objects, self.fov_deg, self.scale_mode = int(seed), num_objects, fov_deg, scale_mode
        total = num_context + num_target
        # Steps of the spacing are >= 1 frame, so the rounded positions are distinct.
        spaced = [round(x) for x in np.linspace(0, total - 1, num_context)] if num_context > 1 else [0]
        self.context_views = spaced
        self.target_views = [i for i in range(total) if i not in spaced]

    def __len__(self) -> int:
        return self.num_scenes

    def config(self, index: int) -> SceneConfig:
        """The :class:`SceneConfig` of scene ``index``."""
        if not 0 <= index < self.num_scenes:
            raise IndexError(f"scene index {index} out of range for {self.num_scenes} scenes")
        height, width = self.image_hw
        return SceneConfig(num_frames=self.num_context + self.num_target, height=height, width=width,
                           num_objects=self.num_objects, motion="static", background="white", num_tracks=0,
                           fov_deg=self.fov_deg, seed=self.seed + index)

    def __getitem__(self, index: int) -> dict:
        scene = render_scene(self.config(index))
        order = self.context_views + self.target_views
        return make_sample(scene["images"][order], scene["extrinsics"][order], scene["intrinsics"][order],
                           self.num_context, f"synthetic_{self.seed + index:06d}", order, self.scale_mode)
