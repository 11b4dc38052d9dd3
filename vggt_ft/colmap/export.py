"""Predictions -> a COLMAP workspace: ``OUT/images/`` (the photos at their own size) and ``OUT/sparse/0/``
(``cameras``, ``images``, ``points3D``), the layout COLMAP, nerfstudio and gsplat read.

- Cameras are in the photos' pixels: the working-size intrinsics are taken back through the resize, crop and
  padding the loader applied (:class:`~vggt_ft.backbone.images.PixelMap`), then shifted by +0.5 into COLMAP's
  convention. Models: PINHOLE, SIMPLE_PINHOLE (one focal length: the mean of fx and fy), SIMPLE_RADIAL and
  OPENCV (distortion zero: VGGT predicts pinhole cameras; bundle adjustment with ``refine_distortion`` fits it);
  OPENCV_FISHEYE for the fisheye task's Kannala-Brandt lenses (``fx fy cx cy k1 k2 k3 k4``, the same polynomial).
  COLMAP's OPENCV_FISHEYE projects through ``x / z``: a ray at or past 90 degrees from the axis has no pixel
  there and one near it ill-conditions bundle adjustment, so pixels at or past 85 degrees give no point and no
  observation (counted in the report).
  ``shared_camera``: one camera for all photos (the mean of the frames' parameters; the photos must share a size).
- Without bundle adjustment, points are the confident pixels' depth unprojected with the predicted cameras
  (above ``conf_percentile``, at most ``max_points``), each observed in its own frame; colours from the input.
- With it, points are the tracks of :func:`~vggt_ft.colmap.tracks.match_tracks` (or, asked for, those of VGGT's
  track head: :mod:`~vggt_ft.colmap.head_tracks`), refined with the cameras by
  :func:`~vggt_ft.colmap.bundle.bundle_adjust`, and the dense points as above through the adjusted cameras
  (distortion, when fitted, inverted with ``cv2.undistortPoints`` / the Kannala-Brandt lens).

Nothing is half-written: the workspace is assembled in a staging folder inside ``OUT`` and moved into place at
the end; an ``OUT`` that holds a model or images already is refused unless ``overwrite``.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from vggt_ft.cameras import mat_to_quat
from vggt_ft.data.colmap import ColmapCamera, ColmapImage, camera_intrinsics, fisheye_camera, image_extrinsics
from vggt_ft.errors import InputError, OutputError
from vggt_ft.scene_outputs import check_max_points, check_percentile, confident_mask, subsample

from .scene import COLMAP_PIXEL_SHIFT, PredictedScene
from .writer import Points3D, write_model

__all__ = ["CAMERA_MODELS", "TRACK_SOURCES", "ExportReport", "check_out", "colmap_cameras", "export_colmap",
           "read_masks"]

CAMERA_MODELS = ("PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "OPENCV", "OPENCV_FISHEYE")
PINHOLE_MODELS = CAMERA_MODELS[:4]
TRACK_SOURCES = ("photos", "head")


@dataclass
class ExportReport:
    """What an export wrote and, with bundle adjustment, what it changed (pixels: reprojection errors)."""

    out: Path
    num_images: int
    num_points: int
    num_observations: int
    bundle: dict = field(default_factory=dict)
    # Pixels left out because their ray is 85 degrees or more from the axis (fisheye; OPENCV_FISHEYE stops at 90).
    pixels_past_85_deg: int = 0


def _params(model: str, K: np.ndarray, distortion: np.ndarray | None = None) -> np.ndarray:
    fx, fy = K[0, 0], K[1, 1]
    cx, cy = K[0, 2] + COLMAP_PIXEL_SHIFT, K[1, 2] + COLMAP_PIXEL_SHIFT
    if model == "PINHOLE":
        return np.array([fx, fy, cx, cy])
    if model == "SIMPLE_PINHOLE":
        return np.array([0.5 * (fx + fy), cx, cy])
    if model == "SIMPLE_RADIAL":
        return np.array([0.5 * (fx + fy), cx, cy, 0.0])
    if model == "OPENCV":
        return np.array([fx, fy, cx, cy, 0.0, 0.0, 0.0, 0.0])
    if model == "OPENCV_FISHEYE":
        return np.array([fx, fy, cx, cy, *distortion])
    raise ValueError(f"camera_model must be one of {', '.join(CAMERA_MODELS)}, got {model!r}")


def camera_model_for(scene: PredictedScene, model: str | None) -> str:
    """The COLMAP model to write: the one asked for, checked against the predictions' lens (``None``: PINHOLE for
    pinhole predictions, OPENCV_FISHEYE for Kannala-Brandt ones)."""
    if model is None:
        return "OPENCV_FISHEYE" if scene.fisheye else "PINHOLE"
    if model not in CAMERA_MODELS:
        raise ValueError(f"--camera-model must be one of {', '.join(CAMERA_MODELS)}, got {model!r}")
    if scene.fisheye and model != "OPENCV_FISHEYE":
        raise InputError(f"{scene.source}: the predictions are Kannala-Brandt fisheye frames, which COLMAP writes as "
                         f"OPENCV_FISHEYE, not {model}")
    if not scene.fisheye and model == "OPENCV_FISHEYE":
        raise InputError(f"{scene.source}: the predictions are pinhole cameras; choose one of "
                         f"{', '.join(PINHOLE_MODELS)} (OPENCV_FISHEYE is for `vggt-ft predict fisheye` outputs)")
    return model


def colmap_cameras(scene: PredictedScene, model: str = "PINHOLE",
                   shared_camera: bool = False) -> tuple[list[ColmapCamera], list[int]]:
    """COLMAP cameras in the photos' pixels, and each frame's camera id."""
    Ks = [scene.photo_intrinsics(s) for s in range(scene.num_frames)]
    dist = [scene.distortion[s] if scene.fisheye else None for s in range(scene.num_frames)]
    sizes = [scene.photo_hw(s) for s in range(scene.num_frames)]
    if shared_camera:
        if len(set(sizes)) > 1:
            raise InputError(f"{scene.source}: --shared-camera needs photos of one size, got "
                             f"{', '.join(f'{w}x{h}' for h, w in sorted(set(sizes)))} (WxH)")
        params = np.mean([_params(model, K, d) for K, d in zip(Ks, dist)], axis=0)
        return [ColmapCamera(1, model, sizes[0][1], sizes[0][0], params)], [1] * scene.num_frames
    cameras = [ColmapCamera(s + 1, model, w, h, _params(model, K, d))
               for s, (K, d, (h, w)) in enumerate(zip(Ks, dist, sizes))]
    return cameras, [s + 1 for s in range(scene.num_frames)]


def _qvec_tvec(extrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    xyzw = mat_to_quat(torch.from_numpy(np.ascontiguousarray(extrinsics[:3, :3], np.float64))).numpy()
    return np.array([xyzw[3], xyzw[0], xyzw[1], xyzw[2]]), np.asarray(extrinsics[:3, 3], np.float64)


def read_masks(scene: PredictedScene, mask_dir: str | Path) -> np.ndarray:
    """``[S, H, W]`` bool at the input size: True where the photo's mask keeps the pixel. A mask is
    ``MASK_DIR/<image name>.png`` or ``MASK_DIR/<image stem>.png``, the photo's size, non-zero = keep (COLMAP's and
    nerfstudio's convention: zero pixels are masked out)."""
    folder = Path(mask_dir)
    if not folder.is_dir():
        raise InputError(f"--mask-dir {folder} does not exist or is not a folder")
    S, H, W = scene.depth.shape
    keep = np.ones((S, H, W), bool)
    for s, name in enumerate(scene.names):
        candidates = [folder / f"{name}.png", folder / Path(name).with_suffix(".png")]
        path = next((c for c in candidates if c.is_file()), None)
        if path is None:
            raise InputError(f"--mask-dir {folder}: no mask for {name} (expected {candidates[0].name} or "
                             f"{candidates[1].name})")
        mask = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if mask is None:
            raise InputError(f"{path}: not a readable image (expected a PNG mask, non-zero = keep)")
        h, w = scene.photo_hw(s)
        if mask.shape != (h, w):
            raise InputError(f"{path}: the mask is {mask.shape[1]}x{mask.shape[0]} (WxH), expected the photo's "
                             f"{w}x{h}")
        m = scene.maps[s]
        x = np.clip(np.rint((np.arange(W) - m.offset_x) / m.scale_x).astype(int), 0, w - 1)
        y = np.clip(np.rint((np.arange(H) - m.offset_y) / m.scale_y).astype(int), 0, h - 1)
        keep[s] = mask[y][:, x] > 0
    return keep


def _dense_points(scene: PredictedScene, keep: np.ndarray, max_points: int | None) -> tuple[Points3D, list[list]]:
    """Each kept input pixel's depth unprojected, observed in its own frame: the points, and per frame the
    observations ``(x, y, point id)`` in COLMAP pixels of the photo."""
    S, H, W = scene.depth.shape
    index = subsample(np.flatnonzero(keep), max_points)
    s, y, x = np.unravel_index(index, (S, H, W))
    xy_input = np.stack([x, y], 1).astype(np.float64)
    z = scene.depth[s, y, x].astype(np.float64)
    xyz = np.empty((len(index), 3))
    observations: list[list] = [[] for _ in range(S)]
    tracks: list[np.ndarray] = [np.empty((0, 2), np.int64)] * len(index)
    for frame in range(S):
        sel = np.flatnonzero(s == frame)
        if not len(sel):
            continue
        photo_xy = scene.to_photo_pixels(frame, xy_input[sel])
        xyz[sel] = scene.world_points(frame, photo_xy, z[sel])
        for k, point in enumerate(sel):
            observations[frame].append((photo_xy[k] + COLMAP_PIXEL_SHIFT, point + 1))
            tracks[point] = np.array([[frame + 1, k]], dtype=np.int64)
    ids = np.arange(1, len(index) + 1, dtype=np.int64)
    points = Points3D(ids, xyz, scene.images[s, y, x], np.zeros(len(index)), tracks)
    return points, observations


def _images(scene: PredictedScene, camera_ids: list[int], observations: list[list]) -> list[ColmapImage]:
    images = []
    for frame in range(scene.num_frames):
        qvec, tvec = _qvec_tvec(scene.extrinsics[frame])
        obs = observations[frame]
        xys = np.array([xy for xy, _ in obs], dtype=np.float64).reshape(-1, 2)
        pids = np.array([pid for _, pid in obs], dtype=np.int64)
        images.append(ColmapImage(frame + 1, qvec, tvec, camera_ids[frame], scene.names[frame], xys, pids))
    return images


def check_out(out: Path, overwrite: bool, photos: list[Path] | None) -> None:
    """The workspace folder may be written: not a file, not around the photos, empty unless ``overwrite``."""
    if out.exists() and not out.is_dir():
        raise OutputError(f"--out {out} is a file; expected a folder for the COLMAP workspace")
    if photos is not None:
        for photo in photos:
            if (out / "images").resolve() in photo.resolve().parents or out.resolve() in photo.resolve().parents:
                raise OutputError(f"--out {out} would write over or beside the input photo {photo}; choose an --out "
                                  "outside the photos' folder")
    if not overwrite:
        taken = [p for p in (out / "sparse", out / "images") if p.exists() and any(p.iterdir())]
        if taken:
            raise OutputError(f"--out {out} holds a workspace already ({taken[0]} is not empty); pass --overwrite to "
                              "replace its images/ and sparse/, or choose another folder")


def adjusted_scene(scene: PredictedScene, cameras: list[ColmapCamera], images: list[ColmapImage]) -> PredictedScene:
    """``scene`` with the cameras of a COLMAP model of it (image ``s + 1`` is frame ``s``): poses, and intrinsics
    taken back to the input's pixels; a fitted distortion as OpenCV's coefficients (``radial``) or the lens's
    Kannala-Brandt ones."""
    by_id = {camera.id: camera for camera in cameras}
    ordered = sorted(images, key=lambda image: image.id)
    extrinsics, intrinsics, radial, fisheye = [], [], [], []
    for frame, image in enumerate(ordered):
        camera = by_id[image.camera_id]
        if camera.model == "OPENCV_FISHEYE":
            K, k = fisheye_camera(camera)
            fisheye.append(k)
        else:
            K, k = camera_intrinsics(camera)  # k1 k2 p1 p2, OpenCV's order
            radial.append(k)
        extrinsics.append(image_extrinsics(image))
        intrinsics.append(scene.maps[frame].matrix @ K)
    return dataclasses.replace(scene, extrinsics=np.stack(extrinsics), intrinsics=np.stack(intrinsics),
                               distortion=np.stack(fisheye) if fisheye else None,
                               radial=np.stack(radial) if radial and np.any(radial) else None)


def _merge(points: Points3D, images: list[ColmapImage], dense: Points3D,
           observations: list[list]) -> tuple[Points3D, list[ColmapImage]]:
    """Tracked points and their images, with dense points (ids after theirs) observed in their own frames."""
    offset = int(points.ids.max()) if len(points.ids) else 0
    merged_images, moved = [], {}
    for frame, image in enumerate(sorted(images, key=lambda im: im.id)):
        first = len(image.xys)
        extra = observations[frame]
        xys = np.concatenate([image.xys, np.array([xy for xy, _ in extra], np.float64).reshape(-1, 2)])
        pids = np.concatenate([image.point3d_ids, np.array([pid + offset for _, pid in extra], np.int64)])
        merged_images.append(dataclasses.replace(image, xys=xys, point3d_ids=pids))
        for k, (_, pid) in enumerate(extra):
            moved[pid] = np.array([[image.id, first + k]], np.int64)
    tracks = points.tracks + [moved[int(pid)] for pid in dense.ids]
    merged = Points3D(np.concatenate([points.ids, dense.ids + offset]), np.concatenate([points.xyz, dense.xyz]),
                      np.concatenate([points.rgb, dense.rgb]), np.concatenate([points.error, dense.error]), tracks)
    return merged, merged_images


def _swap_in(staging: Path, out: Path, parts: tuple[str, ...]) -> None:
    """Move ``staging/<part>`` to ``out/<part>`` for every part, the old ones (``--overwrite``) aside into staging
    first; if a move fails, the old parts go back, so ``out`` holds the old workspace or the new one."""
    moved_aside, moved_in = [], []
    try:
        for part in parts:
            if (out / part).exists():
                os.replace(out / part, staging / f"old-{part}")
                moved_aside.append(part)
        for part in parts:
            os.replace(staging / part, out / part)
            moved_in.append(part)
    except OSError:
        for part in moved_in:
            os.replace(out / part, staging / part)
        for part in moved_aside:
            os.replace(staging / f"old-{part}", out / part)
        raise


def export_colmap(scene: PredictedScene, out: str | Path, camera_model: str | None = None, shared_camera: bool = False,
                  conf_percentile: float = 50.0, max_points: int | None = 200_000, mask_dir: str | Path | None = None,
                  ba: bool = False, refine_distortion: bool = False, text: bool = False, overwrite: bool = False,
                  corners_per_frame: int | None = None, retriangulate: bool = True,
                  tracks: str = "photos") -> ExportReport:
    """Write ``scene`` as a COLMAP workspace in ``out`` (module doc); ``camera_model`` ``None``: PINHOLE, or
    OPENCV_FISHEYE for fisheye predictions; ``retriangulate``: between bundle adjustment's rounds (on by
    default; off only to measure what it brings). ``tracks`` (with ``ba``): ``photos`` matches them on the photos
    (:func:`~vggt_ft.colmap.tracks.match_tracks`), ``head`` takes the track head's that the predictions hold
    (:func:`~vggt_ft.colmap.head_tracks.tracks_from_head`)."""
    if tracks not in TRACK_SOURCES:
        raise ValueError(f"tracks must be one of {list(TRACK_SOURCES)}, got {tracks!r}")
    camera_model = camera_model_for(scene, camera_model)
    check_percentile(conf_percentile, "--conf-percentile")
    check_max_points(max_points, "--max-points")
    out = Path(out)
    check_out(out, overwrite, scene.photos)
    valid = np.isfinite(scene.depth) & (scene.depth > 0) & scene.inside_photo()
    if scene.valid is not None:
        valid &= scene.valid
    forward = scene.in_front()
    past_85 = int((valid & ~forward).sum())
    valid &= forward
    if mask_dir is not None:
        valid &= read_masks(scene, mask_dir)
    keep = confident_mask(scene.conf, valid, conf_percentile)
    cameras, camera_ids = colmap_cameras(scene, camera_model, shared_camera)
    bundle: dict = {}
    if ba:
        from .bundle import bundle_adjust

        if tracks == "head":
            from .head_tracks import tracks_from_head

            observed = tracks_from_head(scene, keep)
        else:
            from .tracks import match_tracks

            observed = match_tracks(scene, keep, corners_per_frame=corners_per_frame)
        cameras, images, points, bundle = bundle_adjust(scene, cameras, camera_ids, observed,
                                                        refine_distortion=refine_distortion,
                                                        retriangulate=retriangulate)
        # The dense points too, through the adjusted cameras: what splatting starts from.
        dense, observations = _dense_points(adjusted_scene(scene, cameras, images), keep, max_points)
        points, images = _merge(points, images, dense, observations)
        bundle["dense_points"] = len(dense.ids)
        bundle["tracks"] = tracks
    else:
        points, observations = _dense_points(scene, keep, max_points)
        images = _images(scene, camera_ids, observations)
    out.mkdir(parents=True, exist_ok=True)
    staging = out / f".vggt-ft-staging-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        for frame in range(scene.num_frames):
            target = staging / "images" / scene.names[frame]
            target.parent.mkdir(parents=True, exist_ok=True)
            if scene.photos is not None:
                shutil.copyfile(scene.photos[frame], target)
            elif not cv2.imwrite(str(target), cv2.cvtColor(scene.images[frame], cv2.COLOR_RGB2BGR)):
                raise OutputError(f"could not write {target}")
        write_model(staging / "sparse" / "0", cameras, images, points)
        if text:
            write_model(staging / "sparse" / "0", cameras, images, points, text=True)
        _swap_in(staging, out, ("images", "sparse"))
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    # Observations: 2D points with a 3D point (after --ba, observations dropped as outliers stay as keypoints).
    num_obs = int(sum((im.point3d_ids >= 0).sum() for im in images))
    return ExportReport(out, len(images), len(points.ids), num_obs, bundle, past_85)
