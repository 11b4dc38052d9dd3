"""Bundle adjustment of exported cameras and tracked points with pycolmap's adjuster (Ceres), the gauge fixed by
two cameras (``TWO_CAMS_FROM_WORLD``: the first pose, and one coordinate of the second one's position, so the world frame and
scale stay the prediction's), iterated: adjust
with a robust (Cauchy) loss, drop observations whose reprojection error is above the round's threshold
(``pycolmap.ObservationManager.filter_all_points3D``, which also drops points left with fewer than two
observations or too small a triangulation angle), adjust again. Points are triangulated once, from the anchor
frame's depth, and move with every adjustment; a dropped observation is not re-added.

pycolmap (>= 4.0) is an optional dependency (``pip install vggt-ft[colmap]``): the export without ``--ba`` does
not need it.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from vggt_ft.data.colmap import ColmapCamera, ColmapImage
from vggt_ft.errors import VggtFtError

from .scene import COLMAP_PIXEL_SHIFT, PredictedScene
from .tracks import Tracks
from .writer import Points3D, write_model

__all__ = ["ROUNDS_PX", "bundle_adjust"]

# Each round's outlier threshold (pixels of the photo, reprojection error): loose first, while the cameras are
# the prediction's; then at the accuracy of Lucas-Kanade matches.
ROUNDS_PX = (8.0, 4.0, 2.0)
# Degrees: points seen from nearly one direction constrain no depth (COLMAP's mapper default is 1.5).
MIN_TRIANGULATION_ANGLE = 1.0


class MissingDependency(VggtFtError, ImportError):
    """An optional package a requested feature needs is not installed."""


def _require_pycolmap():
    try:
        import pycolmap
    except ImportError:
        raise MissingDependency("--ba needs pycolmap (COLMAP's Python bindings, whose bundle adjuster it runs): "
                                "pip install 'pycolmap>=4.0'") from None
    return pycolmap


def _as_colmap(scene: PredictedScene, camera_ids: list[int], tracks: Tracks) -> tuple[list[ColmapImage], Points3D]:
    from .export import _images

    observations: list[list] = [[] for _ in range(scene.num_frames)]
    point_tracks = []
    for p, (frames, xys) in enumerate(zip(tracks.frames, tracks.xy)):
        track = []
        for frame, xy in zip(frames, xys):
            track.append((int(frame) + 1, len(observations[frame])))
            observations[frame].append((xy + COLMAP_PIXEL_SHIFT, p + 1))
        point_tracks.append(np.array(track, dtype=np.int64))
    P = len(tracks.frames)
    points = Points3D(np.arange(1, P + 1, dtype=np.int64), tracks.xyz, tracks.rgb, np.zeros(P), point_tracks)
    return _images(scene, camera_ids, observations), points


def _from_pycolmap(rec) -> tuple[list[ColmapCamera], list[ColmapImage], Points3D]:
    cameras = [ColmapCamera(cid, cam.model.name, int(cam.width), int(cam.height), np.array(cam.params, np.float64))
               for cid, cam in sorted(rec.cameras.items())]
    images = []
    for iid, im in sorted(rec.images.items()):
        pose = im.cam_from_world()
        x, y, z, w = np.array(pose.rotation.quat, np.float64)  # pycolmap: xyzw
        points2d = im.points2D
        xys = np.array([p.xy for p in points2d], np.float64).reshape(-1, 2)
        pids = np.array([p.point3D_id if p.has_point3D() else -1 for p in points2d], np.int64)
        images.append(ColmapImage(iid, np.array([w, x, y, z]), np.array(pose.translation, np.float64), im.camera_id,
                                  im.name, xys, pids))
    ids = sorted(rec.points3D.keys())
    xyz = np.array([rec.points3D[i].xyz for i in ids], np.float64).reshape(-1, 3)
    rgb = np.array([rec.points3D[i].color for i in ids], np.uint8).reshape(-1, 3)
    error = np.array([rec.points3D[i].error for i in ids], np.float64)
    tracks = [np.array([(e.image_id, e.point2D_idx) for e in rec.points3D[i].track.elements], np.int64).reshape(-1, 2)
              for i in ids]
    return cameras, images, Points3D(np.array(ids, np.int64), xyz, rgb, error, tracks)


def _mean_error(rec) -> float:
    rec.update_point_3d_errors()
    return float(rec.compute_mean_reprojection_error())


def bundle_adjust(scene: PredictedScene, cameras: list[ColmapCamera], camera_ids: list[int], tracks: Tracks,
                  refine_focal: bool = True, refine_distortion: bool = False,
                  rounds_px: tuple[float, ...] = ROUNDS_PX) -> tuple[list[ColmapCamera], list[ColmapImage], Points3D, dict]:
    """Adjust the scene's cameras (poses, focal lengths, with ``refine_distortion`` the model's distortion) and
    the tracks' points. Returns the adjusted cameras, images (with their observations) and points, and a report:
    reprojection error before and after (pixels), observations and points before and after."""
    pycolmap = _require_pycolmap()
    if not tracks.frames:
        raise ValueError(f"{scene.source}: no point was matched across two photos, so bundle adjustment has nothing "
                         "to adjust; are the photos of one scene, and the predicted depth confident?")
    images, points = _as_colmap(scene, camera_ids, tracks)
    # COLMAP logs each adjustment's banner at INFO; the report below says what a user needs.
    pycolmap.logging.minloglevel = max(int(pycolmap.logging.minloglevel), int(pycolmap.logging.WARNING))
    with tempfile.TemporaryDirectory(prefix="vggt-ft-ba-") as tmp:
        write_model(Path(tmp), cameras, images, points)
        rec = pycolmap.Reconstruction(tmp)
    report = {"error_before_px": _mean_error(rec), "observations_before": int(rec.compute_num_observations()),
              "points_before": int(rec.num_points3D())}
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = refine_focal
    options.refine_principal_point = False
    options.refine_extra_params = refine_distortion
    options.print_summary = False
    options.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    options.ceres.loss_function_scale = 1.0
    manager = pycolmap.ObservationManager(rec)
    for threshold in rounds_px:
        manager.filter_all_points3D(threshold * 4, MIN_TRIANGULATION_ANGLE)
        # The gauge (where the world is, its scale) fixed by two cameras, as COLMAP's global adjustment does:
        # without it the normal equations are singular and Ceres' Cholesky fails on some scenes.
        config = pycolmap.BundleAdjustmentConfig()
        for image_id in rec.reg_image_ids():
            config.add_image(image_id)
        config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
        pycolmap.create_default_bundle_adjuster(options, config, rec).solve()
        manager.filter_all_points3D(threshold, MIN_TRIANGULATION_ANGLE)
    report.update({"error_after_px": _mean_error(rec), "observations_after": int(rec.compute_num_observations()),
                   "points_after": int(rec.num_points3D()), "rounds_px": list(rounds_px)})
    return (*_from_pycolmap(rec), report)
