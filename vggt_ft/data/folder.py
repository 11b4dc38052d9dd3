"""``ImageFolders``: scenes given as folders of images or as video files, for ``vggt-ft predict`` on your own data."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from vggt_ft.backbone.images import _MODES, _preprocess, load_and_preprocess_images
from vggt_ft.data.roots import require_root
from vggt_ft.errors import InputError
from vggt_ft.scene_outputs import SCENE_STEMS, OutputNames, scene_names

VIDEO_EXTENSIONS = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v")


def read_video_frames(path: Path, stride: int = 1, max_frames: int | None = None) -> list[np.ndarray]:
    """Every ``stride``-th frame of a video (at most ``max_frames``) as float32 RGB ``[H, W, 3]`` in [0, 1]."""
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise ValueError(f"{path}: OpenCV cannot open this video (unsupported codec or not a video file)")
    frames, index = [], 0
    try:
        while max_frames is None or len(frames) < max_frames:
            ok, frame = capture.read()
            if not ok:
                break
            if index % stride == 0:
                frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0)
            index += 1
    finally:
        capture.release()
    if not frames:
        raise ValueError(f"{path}: no frame could be decoded (empty or truncated video)")
    return frames


def scene_inputs(root: Path) -> list[Path]:
    """The scenes of ``root``: its subfolders and videos, sorted by name; ``root`` itself when it holds neither."""
    if not root.is_dir():
        raise FileNotFoundError(f"ImageFolders root folder does not exist: {root}")
    inputs = sorted(p for p in root.iterdir() if not p.name.startswith(".") and (
        p.is_dir() or (p.is_file() and p.suffix.lower() in VIDEO_EXTENSIONS)))
    return inputs or [root]


class ImageFolders(Dataset):
    """One scene per folder or video: ``{"images": [S, 3, H, W] in [0, 1], "name"}``, the name its path relative
    to the folder holding all of them, a video's without its suffix (:func:`~vggt_ft.scene_outputs.scene_names`:
    ``a/cam0, a/cam1`` -> ``cam0, cam1``; ``day1/cam0, day2/cam0`` keep their ``day1/``, ``day2/``), so two
    inputs of the same name still get different outputs. Inputs that would still write the same files (one folder
    given twice, names that differ only in case) are an :class:`~vggt_ft.errors.OutputError` naming both.

    Args:
        folders: folders of images (sorted by file name; frame 0 is the first) or video files (``VIDEO_EXTENSIONS``,
            decoded with OpenCV); or
        root: a folder of them (its subfolders and videos, sorted by name; a folder holding only images is itself
            the one scene); from a recipe, ``--data.root``.
        mode, size: preprocessing as :func:`~vggt_ft.backbone.images.load_and_preprocess_images` (``crop``: width
            ``size``; ``pad``: longest side ``size``), multiples of 14.
        video_stride, max_frames: for videos, every ``video_stride``-th frame, at most ``max_frames`` of them.
        intrinsics: known cameras of every image, for the priors task (``eval_priors: [intrinsics]``), in the
            formats of ``vggt-ft infer --intrinsics`` (:mod:`vggt_ft.tasks.priors.files`: a COLMAP model folder,
            a JSON / txt of 3x3 matrices by image name or in order, or one camera for all); ``{scene}`` in it is
            each scene's folder (``{scene}/intrinsics.json``). Items then hold ``intrinsics [S, 3, 3]`` (the
            model's input pixels, through the resize and crop), ``camera_model [S]`` and ``distortion [S, 4]``.
            Read and checked for every scene when the dataset is built; image folders only.
    """

    data_roots = {"root": "root"}  # filled by vggt-ft (vggt_ft.data.roots) unless folders lists the scenes
    own_folders = ("folders",)

    def __init__(self, folders: list[str] | None = None, mode: str = "crop", size: int = 518, video_stride: int = 1,
                 max_frames: int | None = None, root: str | None = None, intrinsics: str | None = None) -> None:
        if folders is not None and root is not None:
            raise InputError(f"ImageFolders: give folders (the scenes) or root (a folder of them), not both (root is "
                             f"{root})")
        if folders is None:
            folders = scene_inputs(require_root(root, "ImageFolders", "root"))
        self.folders = [Path(f) for f in folders]
        for folder in self.folders:
            if folder.is_file() and folder.suffix.lower() in VIDEO_EXTENSIONS:
                continue
            if not folder.is_dir():
                raise FileNotFoundError(f"image folder or video not found: {folder} (videos: {VIDEO_EXTENSIONS})")
        if mode not in _MODES:
            raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
        if video_stride < 1 or (max_frames is not None and max_frames < 1):
            raise ValueError(f"video_stride and max_frames must be >= 1, got {video_stride} and {max_frames}")
        self.mode, self.size = mode, int(size)
        self.video_stride, self.max_frames = int(video_stride), max_frames
        self.names = scene_names(self.folders)
        OutputNames(SCENE_STEMS).claim(self.names)  # refused now, not after the first scenes are written
        self.lenses = [self._read_lenses(folder, intrinsics) for folder in self.folders] if intrinsics else None

    @staticmethod
    def _read_lenses(folder: Path, intrinsics: str) -> list:
        """Every image's :class:`~vggt_ft.tasks.priors.files.Lens` of ``folder``, in file order."""
        from vggt_ft.backbone.images import _resolve_paths
        from vggt_ft.tasks.priors.files import read_intrinsics

        if folder.is_file():
            raise InputError(f"ImageFolders: intrinsics are read by image name, and {folder} is a video: extract its "
                             "frames into a folder (or leave intrinsics out)")
        source = Path(intrinsics.replace("{scene}", str(folder)))
        files = _resolve_paths(folder)
        lenses = read_intrinsics(source, files)
        missing = [f.name for i, f in enumerate(files) if i not in lenses]
        if missing:
            raise InputError(f"{source}: no camera for {len(missing)} of the {len(files)} images of {folder} (first "
                             f"{missing[0]}); the intrinsics prior is given to every frame or to none")
        return [lenses[i] for i in range(len(files))]

    def __len__(self) -> int:
        return len(self.folders)

    def __getitem__(self, index: int) -> dict:
        path = self.folders[index]
        if path.is_file():
            frames = [_preprocess(f, self.mode, self.size)
                      for f in read_video_frames(path, self.video_stride, self.max_frames)]
            images = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).clamp_(0.0, 1.0).contiguous()
            return {"images": images, "name": self.names[index]}
        if self.lenses is None:
            images = load_and_preprocess_images(path, mode=self.mode, target_size=self.size)
            return {"images": images, "name": self.names[index]}
        from vggt_ft.tasks.priors.inference import priors_batch

        images, files, maps = load_and_preprocess_images(path, mode=self.mode, target_size=self.size,
                                                         return_maps=True)
        lenses = dict(enumerate(self.lenses[index]))
        batch = priors_batch(files, maps, tuple(images.shape[-2:]), lenses=lenses)
        return {"images": images, "name": self.names[index], "intrinsics": batch["intrinsics"][0],
                "camera_model": batch["camera_model"][0], "distortion": batch["distortion"][0]}
