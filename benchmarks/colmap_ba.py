"""`vggt-ft colmap --ba` on synthetic rooms with a known truth: noise in, errors out, before and after bundle
adjustment, per camera model; and the time of ``--ba`` per scene size.

    python benchmarks/colmap_ba.py [--frames 8] [--seeds 3] [--photo-scale 2] [--timing 10,50]   # --seeds 0: timing only

Predictions are the truth with noise (:func:`vggt_ft.colmap.checks.predictions_from_truth`: true depth, cameras
perturbed on every frame but the first); photos are the renders at ``--photo-scale`` times the model's input, so
matches and cameras live at the photos' size as they do for real photos. Prints, per noise level and camera
model, the mean over seeds of: relative rotation error (deg), relative translation direction error (deg), focal
error (%), reprojection error (px of the photo), observations kept, and the ratios before / after; then the
same adjustment without re-triangulation between rounds (``retriangulate=False``, same run): its rotation error
and observations kept. The depth-scale noise (each frame's depth off by its own factor, as a feed-forward
model's per-frame depth is) is pinhole only: the fisheye writer's ray depth takes no such noise. OPENCV_FISHEYE
rows are fisheye rooms (200 degrees) written as `vggt-ft predict fisheye` writes them (input-size images).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from vggt_ft.colmap import export_colmap, read_predictions
from vggt_ft.colmap.checks import (fisheye_predictions_from_truth, focal_error, predictions_from_truth,
                                   relative_rotation_error_deg, relative_translation_error_deg)
from vggt_ft.data.colmap import camera_intrinsics, fisheye_camera, image_extrinsics, read_model
from vggt_ft.data.synthetic import SceneConfig, render_scene

# (rotation deg, translation units, focal fraction, each frame's depth scale fraction)
NOISE = {"none": (0.0, 0.0, 0.0, 0.0), "1 deg, 0.03, 3 %": (1.0, 0.03, 0.03, 0.0),
         "2 deg, 0.06, 5 %": (2.0, 0.06, 0.05, 0.0), "2 deg, 0.06, 5 %, depth 10 %": (2.0, 0.06, 0.05, 0.1)}
# (camera model, shared camera, refine distortion)
MODELS = [("PINHOLE", False, False), ("SIMPLE_PINHOLE", False, False), ("PINHOLE", True, False),
          ("SIMPLE_RADIAL", True, True), ("OPENCV", True, True), ("OPENCV_FISHEYE", True, False)]
# The fisheye rooms: 200 degrees edge to edge, an image circle of 110 degrees (some rays past 90).
FISHEYE = dict(camera="fisheye", fov_deg=200.0, max_ray_deg=110.0)


def score(folder: Path, truth_E, truth_K, photo_scale: int) -> tuple[float, float, float]:
    model = read_model(folder / "sparse" / "0")
    images = sorted(model.images.values(), key=lambda im: im.id)
    E = [image_extrinsics(im) for im in images]
    intrinsics = lambda c: (fisheye_camera(c) if c.model == "OPENCV_FISHEYE" else camera_intrinsics(c))[0]  # noqa: E731
    K = [intrinsics(model.cameras[im.camera_id]) for im in images]
    K_true = [np.diag([photo_scale, photo_scale, 1.0]) @ k for k in truth_K]
    return (relative_rotation_error_deg(E, truth_E), relative_translation_error_deg(E, truth_E),
            100 * focal_error(K, K_true))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--photo-scale", type=int, default=2)
    parser.add_argument("--timing", default="10,50", help="frame counts to time --ba on (PINHOLE)")
    args = parser.parse_args()
    H, W = 224, 294
    print(f"{args.frames} frames of {W * args.photo_scale}x{H * args.photo_scale} photos (model input {W}x{H}), "
          f"{args.seeds} scenes; mean over scenes")
    print("| noise (rotation, translation, focal, depth) | camera | rotation deg before -> after | translation deg "
          "before -> after | focal % before -> after | reprojection px before -> after | observations kept | "
          "without re-triangulation: rotation deg, kept |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    scenes = {kind: [render_scene(SceneConfig(num_frames=args.frames, height=H, width=W, motion="static",
                                              texture_noise=0.2, seed=seed, **extra)) for seed in range(args.seeds)]
              for kind, extra in (("pinhole", {}), ("fisheye", FISHEYE))}
    for label, (deg, shift, focal, depth_scale) in NOISE.items() if args.seeds else ():
        for model, shared, distortion in MODELS:
            rows = []
            fisheye = model == "OPENCV_FISHEYE"
            if fisheye and depth_scale:
                continue
            scale = 1 if fisheye else args.photo_scale  # the fisheye writer keeps no photos: input-size images
            for seed, scene in enumerate(scenes["fisheye" if fisheye else "pinhole"]):
                with tempfile.TemporaryDirectory() as tmp:
                    tmp = Path(tmp)
                    if fisheye:
                        path, E, K = fisheye_predictions_from_truth(scene, tmp, deg, shift, focal, seed)
                    else:
                        path, E, K = predictions_from_truth(scene, tmp, scale, deg, shift, focal, seed, depth_scale)
                    truth_E = list(scene["extrinsics"].double().numpy())
                    truth_K = list(scene["intrinsics"].double().numpy())
                    zoom = np.diag([scale, scale, 1.0])
                    before = (relative_rotation_error_deg(list(E), truth_E), relative_translation_error_deg(list(E), truth_E),
                              100 * focal_error([zoom @ k for k in K], [zoom @ k for k in truth_K]))
                    report = export_colmap(read_predictions(path), tmp / "ws", camera_model=model, shared_camera=shared,
                                           conf_percentile=0, ba=True, refine_distortion=distortion)
                    after = score(tmp / "ws", truth_E, truth_K, scale)
                    plain = export_colmap(read_predictions(path), tmp / "plain", camera_model=model,
                                          shared_camera=shared, conf_percentile=0, ba=True,
                                          refine_distortion=distortion, retriangulate=False)
                    plain_rotation = score(tmp / "plain", truth_E, truth_K, scale)[0]
                    b, p = report.bundle, plain.bundle
                    rows.append([*before, *after, b["error_before_px"], b["error_after_px"],
                                 b["observations_after"] / b["observations_before"], plain_rotation,
                                 p["observations_after"] / p["observations_before"]])
            m = np.mean(rows, axis=0)
            name = model + (" shared" if shared else "") + (" +distortion" if distortion else "")
            print(f"| {label} | {name} | {m[0]:.3f} -> {m[3]:.3f} ({m[0] / max(m[3], 1e-9):.1f}x) | {m[1]:.2f} -> "
                  f"{m[4]:.2f} ({m[1] / max(m[4], 1e-9):.1f}x) | {m[2]:.2f} -> {m[5]:.2f} | {m[6]:.2f} -> {m[7]:.3f} "
                  f"({m[6] / max(m[7], 1e-9):.1f}x) | {100 * m[8]:.1f} % | {m[9]:.3f}, {100 * m[10]:.1f} % |",
                  flush=True)
    for frames in (int(f) for f in args.timing.split(",") if f):
        scene = render_scene(SceneConfig(num_frames=frames, height=H, width=W, motion="static", texture_noise=0.2,
                                         seed=0))
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            path, _, _ = predictions_from_truth(scene, tmp, args.photo_scale, *NOISE["1 deg, 0.03, 3 %"][:3])
            export_colmap(read_predictions(path), tmp / "warm-up", conf_percentile=0)  # imports, caches: not timed
            start = time.perf_counter()
            export_colmap(read_predictions(path), tmp / "plain", conf_percentile=0)
            plain = time.perf_counter() - start
            start = time.perf_counter()
            report = export_colmap(read_predictions(path), tmp / "ws", conf_percentile=0, ba=True, shared_camera=True)
            adjusted = time.perf_counter() - start
            truth = list(scene["extrinsics"].double().numpy())
            rotation = score(tmp / "ws", truth, list(scene["intrinsics"].double().numpy()), args.photo_scale)[0]
            before = relative_rotation_error_deg(list(read_predictions(path).extrinsics), truth)
        print(f"{frames} photos: export {plain:.1f} s, with --ba {adjusted:.1f} s ({adjusted / plain:.1f}x); "
              f"{report.bundle['points_after']} tracked points, {report.bundle['observations_after']} observations; "
              f"rotation error {before:.3f} -> {rotation:.3f} deg")


if __name__ == "__main__":
    main()
