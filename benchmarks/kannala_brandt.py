"""Accuracy of Kannala-Brandt inverses by ray angle: ours (float32 / float64) against OpenCV and kornia.

    python benchmarks/kannala_brandt.py

For each calibration, rays at angles 0 .. max_angle are projected exactly (float64), then unprojected by each
implementation; printed: the worst pixel round-trip error per angle band and the worst recovered ray angle.
OpenCV's ``cv2.fisheye.undistortPoints`` and kornia's ``undistort_points_kannala_brandt`` return undistorted
normalised coordinates ``tan(theta) (cos phi, sin phi)``, which cannot express a ray at or past 90 degrees.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import torch

from vggt_ft.cameras import KannalaBrandt, ray_angle

CALIBRATIONS = {
    "gopro_like": (280.0, 282.0, 318.5, 241.2, 0.045, -0.012, 0.0021, -0.0003),
    "equidistant": (300.0, 300.0, 320.0, 240.0, 0.0, 0.0, 0.0, 0.0),
    "max_117deg": (250.0, 250.0, 320.0, 240.0, -0.08, 0.0, 0.0, 0.0),
}
BANDS = ((0, 30), (30, 60), (60, 90), (90, 120), (120, 180))


def _opencv_angles(pixels: np.ndarray, params) -> np.ndarray:
    fx, fy, cx, cy, *k = params
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
    undistorted = cv2.fisheye.undistortPoints(pixels[None].astype(np.float64), K, np.array(k, dtype=np.float64))[0]
    return np.degrees(np.arctan(np.linalg.norm(undistorted, axis=-1)))


def _kornia_angles(pixels: torch.Tensor, params) -> np.ndarray | None:
    try:
        from kornia.geometry.camera.distortion_kannala_brandt import undistort_points_kannala_brandt
    except ImportError:
        return None
    fx, fy, cx, cy, *k = params
    p = torch.tensor([fx, fy, cx, cy, *k], dtype=torch.float64)
    undistorted = undistort_points_kannala_brandt(pixels, p)
    return np.degrees(np.arctan(undistorted.norm(dim=-1).numpy()))


def main() -> None:
    for name, params in CALIBRATIONS.items():
        lens = KannalaBrandt(torch.tensor(params, dtype=torch.float64))
        limit = min(float(lens.max_angle()), math.pi - 1e-6)
        theta = torch.linspace(0.0, limit, 4001, dtype=torch.float64)
        phi = torch.rand(4001, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 2 * math.pi
        rays = torch.stack([torch.sin(theta) * torch.cos(phi), torch.sin(theta) * torch.sin(phi), torch.cos(theta)],
                           -1)
        pixels = lens.project(rays)
        ours64 = lens.unproject(pixels)
        ours32 = KannalaBrandt(torch.tensor(params, dtype=torch.float32)).unproject(pixels.float()).double()
        err64 = (lens.project(ours64) - pixels).norm(dim=-1)
        err32 = (lens.project(ours32) - pixels).norm(dim=-1)
        deg = torch.rad2deg(theta).numpy()
        cv_deg = _opencv_angles(pixels.numpy(), params)
        kornia_deg = _kornia_angles(pixels, params)
        print(f"\n{name}: max_angle {math.degrees(float(lens.max_angle())):.1f} deg")
        print("band (deg) | ours f64 px | ours f32 px | ours f64 angle err (deg) | OpenCV worst angle (deg, truth)"
              " | kornia worst angle")
        for lo, hi in BANDS:
            m = (deg >= lo) & (deg < hi)
            if not m.any():
                continue
            angle_err = (torch.rad2deg(ray_angle(ours64)).numpy() - deg)[m]
            worst = int(np.argmax(np.abs(cv_deg[m] - deg[m])))
            cv_text = f"{cv_deg[m][worst]:.1f} for {deg[m][worst]:.1f}"
            kornia_text = "n/a"
            if kornia_deg is not None:
                kw = int(np.argmax(np.abs(kornia_deg[m] - deg[m])))
                kornia_text = f"{kornia_deg[m][kw]:.1f} for {deg[m][kw]:.1f}"
            print(f"{lo:>3}-{hi:<3}     | {float(err64[m].max()):.1e}     | {float(err32[m].max()):.1e}     | "
                  f"{np.abs(angle_err).max():.1e}                  | {cv_text:<30} | {kornia_text}")


if __name__ == "__main__":
    main()
