"""Our `vggt-ft colmap --ba --tracks head` against VGGT's `demo_colmap.py --use_ba`, on the same predictions and
the same tracks: the anchor of issue 27.

    python -m venv /tmp/demo-colmap && /tmp/demo-colmap/bin/pip install pycolmap==3.10.0 torch einops pillow
    python benchmarks/colmap_ba_vs_demo_colmap.py --reference /path/to/facebookresearch-vggt \\
        --reference-python /tmp/demo-colmap/bin/python [--seeds 3] [--frames 8]

`demo_colmap.py` cannot run whole here: its tracks come from VGGSfM's tracker, whose weights it downloads. Its
own comment says its tracks can be swapped for any tracker's, so both sides get the same tracks: those of a
track head right to ``--track-noise`` px (:func:`vggt_ft.colmap.checks.head_tracks_from_truth`: 8 query frames,
512 queries each, as our `--tracks head` queries), with ``--outliers`` of the visible observations off by 4 to
30 px in a random direction (a tracker that locks onto the wrong corner), on synthetic rooms whose
predictions are the truth with camera noise (:func:`~vggt_ft.colmap.checks.predictions_from_truth`).

The reference's side runs in a child process with the reference's own environment (its pinned pycolmap 3.10;
its code needs the API of that version) and the reference's code from the checkout, never vendored:
``vggt.dependency.np_to_pycolmap.batch_np_matrix_to_pycolmap`` with the demo's arguments (visibility > 0.2,
``max_reproj_error`` 8 px, ``--camera_type`` SIMPLE_PINHOLE, per-photo or ``--shared_camera``), then
``pycolmap.bundle_adjustment`` with default options, exactly as ``demo_fn`` does. Its 3D points are the demo's:
the predicted point map of the query frame at the query pixel. Ours: the same predictions and tracks written as
`vggt-ft infer --tracks head` writes them, then ``export_colmap(ba=True, tracks="head")`` with the same camera
model (its rounds, robust loss and re-triangulation). Both work at the model's input size (photos = renders).

Prints, per case, the mean over ``--seeds`` rooms: relative rotation and translation-direction error (deg) and
focal error (%) against the truth, mean reprojection error over the observations each keeps (px), observations
kept, and ours / reference ratios (below 1 is better for ours).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

# (rotation deg, translation units, focal fraction)
NOISE = {"1 deg, 0.03, 3 %": (1.0, 0.03, 0.03), "2 deg, 0.06, 5 %": (2.0, 0.06, 0.05)}
# (track noise px, outlier fraction)
TRACKS = {"0.3 px": (0.3, 0.0), "1 px, 10 % outliers": (1.0, 0.10)}
DEMO_VIS_THRESHOLD = 0.2
DEMO_MAX_REPROJ_ERROR = 8.0
CAMERA = "SIMPLE_PINHOLE"  # demo_colmap.py's default --camera_type


# --------------------------------------------------------------------------------------------------------------
# The reference's side: runs in the reference's environment, imports nothing of vggt-ft.
# --------------------------------------------------------------------------------------------------------------

def reference_child(checkout: str, cases: str, out: str) -> None:
    sys.path.insert(0, checkout)
    import pycolmap
    from vggt.dependency.np_to_pycolmap import batch_np_matrix_to_pycolmap

    results = {}
    for path in sorted(Path(cases).glob("*.npz")):
        case = dict(np.load(path))
        start = time.perf_counter()
        # demo_fn, --use_ba branch, with its tracks replaced (their shapes: tracks [S, P, 2], masks [S, P]).
        reconstruction, _ = batch_np_matrix_to_pycolmap(
            case["points3d"], case["extrinsics"], case["intrinsics"], case["tracks"], case["image_size"],
            masks=case["vis"] > DEMO_VIS_THRESHOLD, max_reproj_error=DEMO_MAX_REPROJ_ERROR,
            shared_camera=bool(case["shared"]), camera_type=CAMERA)
        if reconstruction is None:
            results[path.stem] = None
            continue
        before = reconstruction.compute_num_observations()
        pycolmap.bundle_adjustment(reconstruction, pycolmap.BundleAdjustmentOptions())
        seconds = time.perf_counter() - start
        S = len(case["extrinsics"])
        E = [reconstruction.images[i + 1].cam_from_world.matrix()[:3] for i in range(S)]
        K = [reconstruction.cameras[reconstruction.images[i + 1].camera_id].calibration_matrix() for i in range(S)]
        # pycolmap 3.10's compute_mean_reprojection_error reads errors bundle_adjustment does not update: projected
        # here, the same way for every observation.
        residuals = []
        for i in range(S):
            observed = [p for p in reconstruction.images[i + 1].points2D if p.has_point3D()]
            xyz = np.array([reconstruction.points3D[p.point3D_id].xyz for p in observed])
            uvw = (xyz @ E[i][:, :3].T + E[i][:, 3]) @ K[i].T
            residuals.append(np.linalg.norm(uvw[:, :2] / uvw[:, 2:] - np.array([p.xy for p in observed]), axis=1))
        results[path.stem] = {"extrinsics": [e.tolist() for e in E], "intrinsics": [k.tolist() for k in K],
                              "seconds": seconds, "error_px": float(np.concatenate(residuals).mean()),
                              "observations": reconstruction.compute_num_observations(),
                              "observations_given": int(before), "tracked": int((case["vis"] > 0).sum())}
    Path(out).write_text(json.dumps(results))


# --------------------------------------------------------------------------------------------------------------
# Ours, and the cases both sides get.
# --------------------------------------------------------------------------------------------------------------

def with_outliers(tracks, fraction: float, width: int, height: int, seed: int):
    """``tracks`` (HeadTracks) with ``fraction`` of the visible observations off their query moved 4-30 px."""
    from vggt_ft.colmap.head_tracks import HeadTracks

    rng = np.random.default_rng(seed)
    xy = tracks.xy.copy()
    candidates = np.argwhere(tracks.vis > 0)
    candidates = candidates[candidates[:, 1] != tracks.query_frame[candidates[:, 0]]]
    chosen = candidates[rng.random(len(candidates)) < fraction]
    angle = rng.uniform(0, 2 * np.pi, len(chosen))
    radius = rng.uniform(4.0, 30.0, len(chosen))
    moved = xy[chosen[:, 0], chosen[:, 1]] + np.stack([np.cos(angle), np.sin(angle)], 1) * radius[:, None]
    xy[chosen[:, 0], chosen[:, 1]] = np.clip(moved, 0, [width - 1, height - 1])
    return HeadTracks(tracks.query_frame, xy, tracks.vis)


def demo_inputs(scene_npz: Path, tracks, shared: bool) -> dict:
    """What ``demo_fn`` hands ``batch_np_matrix_to_pycolmap``, built from our predictions and tracks, in COLMAP's
    pixel convention (pixel centres at +0.5: vggt-ft's integer-centre positions and principal points shifted)."""
    import torch

    from vggt_ft.cameras import depth_to_world_points

    with np.load(scene_npz) as f:
        E, K, depth = f["extrinsics"].astype(np.float64), f["intrinsics"].astype(np.float64), f["depth"][..., 0]
    S, H, W = depth.shape
    # Its points: the query frame's point map (depth unprojected through the predicted camera) at the query's
    # nearest pixel, as its predict_tracks samples it.
    point_maps = depth_to_world_points(torch.from_numpy(depth).double(), torch.from_numpy(E),
                                       torch.from_numpy(K)).numpy()  # [S, H, W, 3]
    a = tracks.query_frame
    query = tracks.xy[np.arange(len(a)), a]
    world = point_maps[a, np.rint(query[:, 1]).astype(int), np.rint(query[:, 0]).astype(int)]
    shift = np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])
    return {"points3d": world, "extrinsics": E, "intrinsics": K + shift, "tracks": tracks.xy.transpose(1, 0, 2) + 0.5,
            "vis": tracks.vis.T, "image_size": np.array([W, H]), "shared": np.array(shared)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--reference", help="a facebookresearch/vggt checkout (the folder holding vggt/)")
    parser.add_argument("--reference-python", default=sys.executable,
                        help="a Python with the reference's dependencies (pycolmap 3.10, torch, einops, pillow)")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--child", nargs=2, metavar=("CASES", "OUT"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        return reference_child(args.reference, *args.child)
    if not args.reference:
        parser.error("--reference CHECKOUT is required")

    from vggt_ft.colmap import export_colmap, read_predictions
    from vggt_ft.colmap.checks import (add_head_tracks, focal_error, head_tracks_from_truth, predictions_from_truth,
                                       relative_rotation_error_deg, relative_translation_error_deg)
    from vggt_ft.data.colmap import camera_intrinsics, image_extrinsics, read_model
    from vggt_ft.data.synthetic import SceneConfig, render_scene

    H, W = 224, 294
    scenes = [render_scene(SceneConfig(num_frames=args.frames, height=H, width=W, motion="static", texture_noise=0.2,
                                       seed=seed)) for seed in range(args.seeds)]
    ours, truths, labels = {}, {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "cases").mkdir()
        for n, (noise, (deg, shift, focal)) in enumerate(NOISE.items()):
            for m, (quality, (track_px, outliers)) in enumerate(TRACKS.items()):
                for shared in (False, True):
                    for seed, scene in enumerate(scenes):
                        key = f"n{n}_t{m}_s{int(shared)}_{seed}"
                        labels[key] = (noise, quality, shared)
                        folder = tmp / key
                        path, E, K = predictions_from_truth(scene, folder, 1, deg, shift, focal, seed)
                        tracks = head_tracks_from_truth(scene, query_frames=8, queries_per_frame=512,
                                                        noise_px=track_px, seed=seed)
                        tracks = with_outliers(tracks, outliers, W, H, seed)
                        add_head_tracks(path, tracks)
                        np.savez(tmp / "cases" / f"{key}.npz", **demo_inputs(path, tracks, shared))
                        truth_E, truth_K = list(scene["extrinsics"].double().numpy()), list(
                            scene["intrinsics"].double().numpy())
                        truths[key] = (truth_E, truth_K, list(E), list(K))
                        start = time.perf_counter()
                        report = export_colmap(read_predictions(path), folder / "ws", camera_model=CAMERA,
                                               shared_camera=shared, conf_percentile=0, ba=True, tracks="head")
                        seconds = time.perf_counter() - start
                        model = read_model(folder / "ws" / "sparse" / "0")
                        images = sorted(model.images.values(), key=lambda im: im.id)
                        b = report.bundle
                        ours[key] = {"extrinsics": [image_extrinsics(im) for im in images],
                                     "intrinsics": [camera_intrinsics(model.cameras[im.camera_id])[0]
                                                    for im in images],
                                     "seconds": seconds, "error_px": b["error_after_px"],
                                     "observations": b["observations_after"]}
        out = tmp / "reference.json"
        child = subprocess.run([args.reference_python, __file__, "--reference", args.reference, "--child",
                                str(tmp / "cases"), str(out)], capture_output=True, text=True)
        if child.returncode:  # its log (COLMAP's and Ceres' banners) only where it failed
            sys.exit(f"the reference's side failed:\n{child.stdout}\n{child.stderr}")
        theirs = json.loads(out.read_text())

    def errors(result, truth_E, truth_K):
        if result is None:
            return [np.nan] * 3
        E = [np.asarray(e) for e in result["extrinsics"]]
        K = [np.asarray(k) for k in result["intrinsics"]]
        return [relative_rotation_error_deg(E, truth_E), relative_translation_error_deg(E, truth_E),
                100 * focal_error(K, truth_K)]

    print(f"{args.seeds} rooms of {args.frames} photos, {W}x{H}; mean over rooms. Cameras: {CAMERA}. "
          "rotation / translation direction (deg), focal (%), reprojection (px, over the observations kept), "
          "observations kept; ours / demo_colmap.py")
    print("| camera noise | tracks | camera | before: rotation, translation, focal | demo_colmap.py | ours | "
          "ratio rotation, translation, focal | observations demo / ours | time demo / ours (s) |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for case in dict.fromkeys(labels.values()):
        keys = [k for k, v in labels.items() if v == case]
        before = np.mean([errors({"extrinsics": truths[k][2], "intrinsics": truths[k][3]}, *truths[k][:2])
                          for k in keys], 0)
        ref = np.mean([errors(theirs[k], *truths[k][:2]) for k in keys], 0)
        own = np.mean([errors(ours[k], *truths[k][:2]) for k in keys], 0)
        failed = sum(theirs[k] is None for k in keys)
        mean = lambda side, field: np.mean([side[k][field] for k in keys if side[k] is not None])  # noqa: E731
        noise, quality, shared = case
        print(f"| {noise} | {quality} | {'shared' if shared else 'per photo'} | "
              f"{before[0]:.3f}, {before[1]:.2f}, {before[2]:.2f} | "
              f"{ref[0]:.3f}, {ref[1]:.3f}, {ref[2]:.2f}; {mean(theirs, 'error_px'):.2f} px | "
              f"{own[0]:.3f}, {own[1]:.3f}, {own[2]:.2f}; {mean(ours, 'error_px'):.2f} px | "
              f"{own[0] / ref[0]:.2f}, {own[1] / ref[1]:.2f}, {own[2] / max(ref[2], 1e-9):.2f} | "
              f"{mean(theirs, 'observations'):.0f} / {mean(ours, 'observations'):.0f} | "
              f"{mean(theirs, 'seconds'):.1f} / {mean(ours, 'seconds'):.1f} |"
              + (f" demo found too few inliers in {failed} rooms" if failed else ""), flush=True)


if __name__ == "__main__":
    main()
