"""Bundle adjustment of exported cameras and tracked points with pycolmap's adjuster (Ceres), the gauge fixed by
two cameras (``TWO_CAMS_FROM_WORLD``: the first pose, and one coordinate of the second one's position, so the world
frame and scale stay the prediction's), iterated as COLMAP's mapper refines a reconstruction
(``IterativeGlobalRefinement``): adjust with a robust (Cauchy) loss, drop observations whose reprojection error is
above the round's threshold (``pycolmap.ObservationManager.filter_all_points3D``, which also drops points left
with fewer than two observations or too small a triangulation angle), then re-triangulate through the adjusted
cameras and adjust again. Points start from the anchor frame's depth. A photo left with fewer than 30
observations in a round keeps its pose in that round (the report names those no round adjusted).

Re-triangulation is COLMAP's own (``pycolmap.IncrementalTriangulator`` on a correspondence graph of the matched
tracks): an observation dropped while the cameras were the prediction's comes back when it reprojects within the
next round's threshold (``complete_all_tracks``), tracks whose observations now agree are merged
(``merge_all_tracks``), and a track whose point was dropped whole is triangulated again from its observations
(``triangulate_image``, three views or more, as COLMAP's mapper requires).

pycolmap (>= 4.0) is an optional dependency (``pip install vggt-ft[colmap]``): the export without ``--ba`` does
not need it.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from vggt_ft.data.colmap import ColmapCamera, ColmapImage
from vggt_ft.errors import InputError, VggtFtError

from .scene import COLMAP_PIXEL_SHIFT, PredictedScene
from .tracks import Tracks
from .writer import Points3D, write_model

__all__ = ["ROUNDS_PX", "bundle_adjust"]

# Each round's outlier threshold (pixels of the photo, reprojection error): loose first, while the cameras are
# the prediction's; then at the accuracy of Lucas-Kanade matches.
ROUNDS_PX = (8.0, 4.0, 2.0)
# Degrees: points seen from nearly one direction constrain no depth (COLMAP's mapper default is 1.5).
MIN_TRIANGULATION_ANGLE = 1.0
# Observations a photo needs for its pose to be adjusted (COLMAP's mapper registers an image on 30 inliers,
# ``abs_pose_min_num_inliers``).
MIN_FRAME_OBSERVATIONS = 30


class MissingDependency(VggtFtError, ImportError):
    """An optional package a requested feature needs is not installed."""


class BundleAdjustmentFailed(InputError):
    """The matches leave too few photos with enough observations to adjust."""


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


def _correspondence_graph(pycolmap, rec, points: Points3D):
    """The tracks as COLMAP's correspondence graph: each observation of a track matched to its anchor's (the
    triangulator follows them transitively), one two-view geometry per pair of images."""
    pairs: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for track in points.tracks:
        (anchor, anchor_index), others = track[0], track[1:]
        for image, index in others:
            if anchor < image:
                pairs.setdefault((int(anchor), int(image)), []).append((int(anchor_index), int(index)))
            else:
                pairs.setdefault((int(image), int(anchor)), []).append((int(index), int(anchor_index)))
    graph = pycolmap.CorrespondenceGraph()
    for image_id in rec.reg_image_ids():
        graph.add_image(image_id, len(rec.images[image_id].points2D))
    for (first, second), matches in sorted(pairs.items()):
        geometry = pycolmap.TwoViewGeometry()
        geometry.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
        geometry.inlier_matches = np.array(matches, dtype=np.uint32)
        graph.add_two_view_geometry(first, second, geometry)
    graph.finalize()
    return graph


def _retriangulate(pycolmap, rec, triangulator, threshold_px: float) -> int:
    """Observations added back or anew at the cameras as they are now, within ``threshold_px``; returns how many."""
    options = pycolmap.IncrementalTriangulatorOptions()
    options.complete_max_reproj_error = threshold_px
    options.merge_max_reproj_error = threshold_px
    # New and continued tracks are tested by the angle between rays: the threshold's pixels at the focal length.
    focal = float(np.median([camera.mean_focal_length() for camera in rec.cameras.values()]))
    options.create_max_angle_error = options.continue_max_angle_error = float(np.degrees(threshold_px / focal))
    options.min_angle = MIN_TRIANGULATION_ANGLE
    added = sum(triangulator.triangulate_image(options, image_id) for image_id in rec.reg_image_ids())
    added += triangulator.complete_all_tracks(options)
    added += triangulator.merge_all_tracks(options)
    return int(added)


def _mean_error(rec) -> float:
    rec.update_point_3d_errors()
    return float(rec.compute_mean_reprojection_error())


def bundle_adjust(scene: PredictedScene, cameras: list[ColmapCamera], camera_ids: list[int], tracks: Tracks,
                  refine_focal: bool = True, refine_distortion: bool = False, rounds_px: tuple[float, ...] = ROUNDS_PX,
                  retriangulate: bool = True) -> tuple[list[ColmapCamera], list[ColmapImage], Points3D, dict]:
    """Adjust the scene's cameras (poses, focal lengths, with ``refine_distortion`` the model's distortion) and
    the tracks' points, one round per threshold of ``rounds_px``, re-triangulating between rounds unless
    ``retriangulate`` is false (module doc). A photo with fewer than ``MIN_FRAME_OBSERVATIONS`` observations in a
    round keeps its pose that round. Returns the adjusted cameras, images (with their observations) and points,
    and a report: reprojection error before and after (pixels), observations and points before and after,
    observations re-triangulated, the photos no round adjusted (their pose is the predicted one)."""
    pycolmap = _require_pycolmap()
    if not tracks.frames:
        raise BundleAdjustmentFailed(f"{scene.source}: no point was matched across two photos, so bundle adjustment "
                                     "has nothing to adjust; are the photos of one scene, and the predicted depth "
                                     "confident?")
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
    # The graph, the observation manager and the triangulator hold references to each other and to ``rec``: they
    # live until the function returns.
    graph = _correspondence_graph(pycolmap, rec, points) if retriangulate else None
    manager = pycolmap.ObservationManager(rec, graph)
    triangulator = pycolmap.IncrementalTriangulator(graph, rec, manager) if retriangulate else None
    retriangulated = 0
    adjusted: set[int] = set()
    for round_index, threshold in enumerate(rounds_px):
        if triangulator is not None and round_index > 0:
            retriangulated += _retriangulate(pycolmap, rec, triangulator, threshold)
        manager.filter_all_points3D(threshold * 4, MIN_TRIANGULATION_ANGLE)
        # The gauge (where the world is, its scale) fixed by two cameras, as COLMAP's global adjustment does:
        # without it the normal equations are singular and Ceres' Cholesky fails on some scenes.
        # A photo left with too few observations to fix its six degrees of freedom keeps its pose
        # this round: adjusted, its pose would be a free direction of the problem (a singular system, and a
        # pose anywhere). Its observations are dropped too, or a camera known to be off would pull on the
        # points; re-triangulation brings back those that fit the adjusted points.
        config = pycolmap.BundleAdjustmentConfig()
        held = []
        for image_id in rec.reg_image_ids():
            image = rec.images[image_id]
            if image.num_points3D >= MIN_FRAME_OBSERVATIONS:
                config.add_image(image_id)
                adjusted.add(image_id)
                continue
            held.append(image_id)
            for index, point2d in enumerate(image.points2D):
                if point2d.has_point3D():
                    manager.delete_observation(image_id, index)
        if len(held) >= len(rec.reg_image_ids()) - 1:
            raise BundleAdjustmentFailed(
                f"{scene.source}: after the {threshold:g} px round's outlier filter at most one photo keeps "
                f"{MIN_FRAME_OBSERVATIONS} observations, so there is nothing to adjust; the predicted cameras are "
                "too far from the photos' matches (leave --ba off, or check the photos are of one scene)")
        config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
        pycolmap.create_default_bundle_adjuster(options, config, rec).solve()
        manager.filter_all_points3D(threshold, MIN_TRIANGULATION_ANGLE)
    # Held in every round: the predicted pose is what gets written.
    report["photos_not_adjusted"] = [rec.images[i].name for i in sorted(rec.reg_image_ids()) if i not in adjusted]
    report.update({"error_after_px": _mean_error(rec), "observations_after": int(rec.compute_num_observations()),
                   "points_after": int(rec.num_points3D()), "rounds_px": list(rounds_px),
                   "observations_retriangulated": retriangulated})
    return (*_from_pycolmap(rec), report)
