"""Camera models: how a pixel maps to a ray and back. Pinhole, Kannala-Brandt fisheye and equirectangular panoramas.

Every model has the same contract (the toolkit's conventions, see :mod:`vggt_ft.cameras`):

- ``project(points [..., N, 3]) -> pixels [..., N, 2]`` for camera-frame points (OpenCV axes, x right, y down,
  z forward); ``unproject(pixels [..., N, 2]) -> rays [..., N, 3]``, unit camera-frame directions;
- ``return_valid=True`` adds a bool mask ``[..., N]``: the pixel has a ray (inside the lens's image circle) or the
  point has a pixel (in front of a pinhole, within a fisheye's monotone range). Invalid rays are zero vectors and
  invalid pixels are finite: nothing is ever NaN;
- ``rays(height, width)``: the ray and mask of every pixel centre, ``[*C, H, W, 3]`` and ``[*C, H, W]``;
- parameters ``[*C, P]`` line up with the leading dims of the points (``C`` first, the rest broadcast), so one
  camera per frame serves a whole grid: params ``[B, S, 8]`` with pixels ``[B, S, H * W, 2]``.

Ray depth ("range") is the distance along the ray: a point is ``range * ray``. It stays positive for rays past
90 degrees, where z-depth is negative, which is why wide-angle tasks use it.

Library check (kornia 0.9, OpenCV 4.10, pycolmap 3.x): each implements Kannala-Brandt projection, but their
inverses (kornia's ``undistort_points_kannala_brandt``, ``cv2.fisheye.undistortPoints``, pycolmap's
``cam_from_img``) go through ``tan(theta)`` or an unsafeguarded Newton and fail near and past 90 degrees, so the
inverse below is our own: a bracketed Newton iteration with a bisection fallback on ``[0, max_angle]``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .geometry import align_to_points

__all__ = ["CAMERA_MODELS", "CameraModel", "Equirectangular", "KannalaBrandt", "PINHOLE_AS_KANNALA_BRANDT", "Pinhole",
           "camera_model_id", "frame_rays", "ray_angle"]

# tan(theta) = theta (1 + theta^2 / 3 + 2 theta^4 / 15 + 17 theta^6 / 315 + 62 theta^8 / 2835 + ...): the
# Kannala-Brandt coefficients that best imitate a pinhole lens near the axis (error < 0.1 % up to 45 degrees).
PINHOLE_AS_KANNALA_BRANDT = (1 / 3, 2 / 15, 17 / 315, 62 / 2835)

_TINY = 1e-12


def _check_last(name: str, x: Tensor, size: int, expected: str) -> None:
    if x.ndim < 1 or x.shape[-1] != size:
        raise ValueError(f"{name} must have shape {expected}, got {list(x.shape)}")


def ray_angle(rays: Tensor) -> Tensor:
    """Angle ``[...]`` in radians between rays ``[..., 3]`` (any length) and the optical axis +z, in ``[0, pi]``."""
    return torch.atan2(torch.linalg.vector_norm(rays[..., :2], dim=-1), rays[..., 2])


def _pixel_grid(height: int, width: int, dtype: torch.dtype, device) -> Tensor:
    """Pixel centres ``[H * W, 2]`` ``(x, y)``, row-major."""
    ys, xs = torch.meshgrid(torch.arange(height, dtype=dtype, device=device),
                            torch.arange(width, dtype=dtype, device=device), indexing="ij")
    return torch.stack([xs, ys], dim=-1).reshape(-1, 2)


def _safe_sqrt(x: Tensor) -> Tensor:
    """``sqrt`` whose gradient at 0 is 0 instead of NaN (callers treat the ``x == 0`` case apart)."""
    positive = x > _TINY * _TINY
    return torch.where(positive, torch.sqrt(torch.where(positive, x, torch.ones_like(x))), torch.zeros_like(x))


class CameraModel:
    """A camera model with per-camera parameters ``[*C, P]`` (``P = num_params``)."""

    num_params: int = 0
    name: str = ""

    def __init__(self, params: Tensor) -> None:
        _check_last(f"{type(self).__name__} params", params, self.num_params, f"[..., {self.num_params}]")
        self.params = params

    @property
    def batch_shape(self) -> torch.Size:
        return self.params.shape[:-1]

    def _align(self, points: Tensor) -> Tensor:
        return align_to_points(f"{type(self).__name__} params", self.params, points, 1)

    def project(self, points: Tensor, return_valid: bool = False):
        raise NotImplementedError

    def unproject(self, pixels: Tensor, return_valid: bool = False):
        raise NotImplementedError

    def rays(self, height: int, width: int) -> tuple[Tensor, Tensor]:
        """Unit rays ``[*C, H, W, 3]`` of every pixel centre and their mask ``[*C, H, W]``."""
        pixels = _pixel_grid(height, width, self.params.dtype, self.params.device)
        pixels = pixels.expand(*self.batch_shape, height * width, 2)
        rays, valid = self.unproject(pixels, return_valid=True)
        return rays.unflatten(-2, (height, width)), valid.unflatten(-1, (height, width))


class Pinhole(CameraModel):
    """The pinhole camera: ``params [..., 4] = (fx, fy, cx, cy)`` in pixels. Points with ``z <= 0`` are invalid."""

    num_params = 4
    name = "pinhole"

    @classmethod
    def from_matrix(cls, intrinsics: Tensor) -> "Pinhole":
        """From ``[..., 3, 3]`` intrinsic matrices."""
        if intrinsics.shape[-2:] != (3, 3):
            raise ValueError(f"intrinsics must have shape [..., 3, 3], got {list(intrinsics.shape)}")
        return cls(torch.stack([intrinsics[..., 0, 0], intrinsics[..., 1, 1], intrinsics[..., 0, 2],
                                intrinsics[..., 1, 2]], dim=-1))

    def project(self, points: Tensor, return_valid: bool = False):
        _check_last("points", points, 3, "[..., N, 3]")
        fx, fy, cx, cy = self._align(points).unbind(-1)
        x, y, z = points.unbind(-1)
        valid = z > _TINY
        z_safe = torch.where(valid, z, torch.ones_like(z))
        pixels = torch.stack([fx * x / z_safe + cx, fy * y / z_safe + cy], dim=-1)
        return (pixels, valid) if return_valid else pixels

    def unproject(self, pixels: Tensor, return_valid: bool = False):
        _check_last("pixels", pixels, 2, "[..., N, 2]")
        fx, fy, cx, cy = self._align(pixels).unbind(-1)
        rays = torch.stack([(pixels[..., 0] - cx) / fx, (pixels[..., 1] - cy) / fy,
                            torch.ones_like(pixels[..., 0])], dim=-1)
        rays = rays / torch.linalg.vector_norm(rays, dim=-1, keepdim=True)
        return (rays, torch.ones(rays.shape[:-1], dtype=torch.bool, device=rays.device)) if return_valid else rays


class KannalaBrandt(CameraModel):
    """Kannala-Brandt fisheye (OpenCV's ``cv2.fisheye`` model, COLMAP's ``OPENCV_FISHEYE``).

    ``params [..., 8] = (fx, fy, cx, cy, k1, k2, k3, k4)``, pixels in the toolkit's convention (integer at pixel
    centres; subtract 0.5 from COLMAP's principal point). A ray at angle ``theta`` from the axis lands at distance
    ``theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)`` from the principal point in
    normalised units: ``pixel = (fx theta_d cos(phi) + cx, fy theta_d sin(phi) + cy)``.

    The model is one-to-one only while ``theta_d`` increases: :meth:`max_angle` is where it stops (at most pi).
    Points past it and pixels beyond ``theta_d(max_angle)`` are invalid.
    """

    num_params = 8
    name = "kannala_brandt"
    newton_iterations = 60  # an upper bound: the loop stops once every pixel has converged

    @classmethod
    def from_matrix(cls, intrinsics: Tensor, distortion: Tensor) -> "KannalaBrandt":
        """From ``[..., 3, 3]`` intrinsic matrices and ``[..., 4]`` coefficients k1..k4."""
        if intrinsics.shape[-2:] != (3, 3):
            raise ValueError(f"intrinsics must have shape [..., 3, 3], got {list(intrinsics.shape)}")
        _check_last("distortion", distortion, 4, "[..., 4] (k1, k2, k3, k4)")
        focal_centre = torch.stack([intrinsics[..., 0, 0], intrinsics[..., 1, 1], intrinsics[..., 0, 2],
                                    intrinsics[..., 1, 2]], dim=-1)
        focal_centre, distortion = torch.broadcast_tensors(focal_centre[..., None, :], distortion[..., None, :])
        return cls(torch.cat([focal_centre, distortion], dim=-1)[..., 0, :])

    @property
    def distortion(self) -> Tensor:
        """``[..., 4]`` k1..k4."""
        return self.params[..., 4:]

    @staticmethod
    def distort(theta: Tensor, k: Tensor) -> Tensor:
        """``theta_d(theta)`` for ``k [..., 4]`` broadcasting against ``theta [...]``."""
        k1, k2, k3, k4 = k.unbind(-1)
        t2 = theta * theta
        return theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))

    @staticmethod
    def distort_slope(theta: Tensor, k: Tensor) -> Tensor:
        """``d theta_d / d theta``."""
        k1, k2, k3, k4 = k.unbind(-1)
        t2 = theta * theta
        return 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))

    def max_angle(self, samples: int = 4097) -> Tensor:
        """``[...]`` radians: the first angle in ``(0, pi]`` where ``theta_d`` stops increasing (pi if it never does).

        The slope ``1 + 3 k1 u + 5 k2 u^2 + 7 k3 u^3 + 9 k4 u^4`` (``u = theta^2``) is scanned on ``samples`` angles
        for its first non-positive value, then bisected to float64 precision. A dip below zero narrower than the
        scan step (0.8 mrad) would be missed; such a lens is flat there anyway.
        """
        k = self.distortion.detach().to(torch.float64)
        grid = torch.linspace(0.0, math.pi, samples, dtype=torch.float64, device=k.device)
        slope = self.distort_slope(grid, k[..., None, :])  # [..., G]
        bad = slope <= 0
        first = torch.where(bad.any(-1), bad.to(torch.int8).argmax(-1), torch.full(bad.shape[:-1], samples - 1,
                                                                                    device=k.device))
        hi = grid[first]
        lo = grid[(first - 1).clamp_min(0)]
        monotone = ~bad.any(-1)
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            positive = self.distort_slope(mid, k) > 0
            lo, hi = torch.where(positive, mid, lo), torch.where(positive, hi, mid)
        angle = torch.where(monotone, torch.full_like(lo, math.pi), lo)
        return angle.to(self.params.dtype)

    def project(self, points: Tensor, return_valid: bool = False):
        """Pixels ``[..., N, 2]`` of camera-frame points ``[..., N, 3]``; valid where ``theta <= max_angle``."""
        _check_last("points", points, 3, "[..., N, 3]")
        params = self._align(points)
        fx, fy, cx, cy = params[..., :4].unbind(-1)
        k = params[..., 4:]
        x, y, z = points.unbind(-1)
        rho = _safe_sqrt(x * x + y * y)
        theta = torch.atan2(rho, z)
        off_axis = rho > _TINY
        # On the axis theta_d / rho -> 1 / z (theta ~ rho / z): the limit, so gradients stay finite there.
        z_safe = torch.where(z.abs() > _TINY, z, torch.ones_like(z))
        scale = torch.where(off_axis, self.distort(theta, k) / torch.where(off_axis, rho, torch.ones_like(rho)),
                            1 / z_safe)
        pixels = torch.stack([fx * scale * x + cx, fy * scale * y + cy], dim=-1)
        if not return_valid:
            return pixels
        limit = align_to_points("max_angle", self.max_angle()[..., None], points, 1)[..., 0]
        valid = (off_axis | (z > _TINY)) & (theta <= limit)
        return pixels, valid

    def unproject(self, pixels: Tensor, return_valid: bool = False):
        """Unit rays ``[..., N, 3]`` of pixels ``[..., N, 2]``; zero rays where ``theta_d > theta_d(max_angle)``.

        ``theta`` solves ``theta_d(theta) = r`` by Newton steps kept inside a shrinking bracket ``[lo, hi]`` of
        ``[0, max_angle]`` (a step that leaves it is replaced by bisection), run without autograd; one last Newton
        step taken with autograd carries the implicit-function gradients ``dtheta/dr = 1 / theta_d'`` and
        ``dtheta/dk = -(dtheta_d/dk) / theta_d'``. The ray is ``(sin(theta) a / r, sin(theta) b / r, cos(theta))``,
        never through ``tan``.
        """
        _check_last("pixels", pixels, 2, "[..., N, 2]")
        params = self._align(pixels)
        fx, fy, cx, cy = params[..., :4].unbind(-1)
        k = params[..., 4:]
        a = (pixels[..., 0] - cx) / fx
        b = (pixels[..., 1] - cy) / fy
        r = _safe_sqrt(a * a + b * b)
        max_angle = self.max_angle()
        limit = align_to_points("max_angle", max_angle[..., None], pixels, 1)[..., 0]
        limit_r = align_to_points("max_angle", self.distort(max_angle, self.distortion.detach())[..., None],
                                  pixels, 1)[..., 0]
        # A few ulps of slack: a point projected at max_angle must come back, whatever the rounding.
        valid = torch.isfinite(r) & (r <= limit_r * (1 + 16 * torch.finfo(r.dtype).eps))
        r = torch.minimum(r, limit_r)

        with torch.no_grad():
            target = torch.where(valid, r, torch.zeros_like(r)).expand(torch.broadcast_shapes(r.shape, limit.shape))
            k_nograd = k.detach()
            hi = limit.expand_as(target).clone()
            lo = torch.zeros_like(target)
            theta = torch.minimum(target, hi)  # theta = theta_d: exact for the equidistant lens
            tol = 8 * torch.finfo(target.dtype).eps
            for _ in range(self.newton_iterations):
                residual = self.distort(theta, k_nograd) - target
                below = residual < 0
                lo = torch.where(below, theta, lo)
                hi = torch.where(below, hi, theta)
                slope = self.distort_slope(theta, k_nograd)
                step = residual / torch.where(slope > 0, slope, torch.ones_like(slope))
                newton = theta - step
                # Inclusive: an exact root sets hi = theta, and its (zero) Newton step must still be taken.
                inside = (slope > 0) & (newton >= lo) & (newton <= hi)
                theta_next = torch.where(inside, newton, 0.5 * (lo + hi))
                done = (theta_next - theta).abs() <= tol * (1 + theta.abs())
                theta = theta_next
                if bool(done.all()):
                    break

        # Implicit-function step: the value moves by one (tiny) Newton correction, the gradient is the exact one.
        slope = self.distort_slope(theta, k_nograd).clamp_min(torch.finfo(theta.dtype).eps)
        theta = theta - (self.distort(theta, k) - torch.where(valid, r, torch.zeros_like(r))) / slope
        theta = torch.where(valid, theta, torch.zeros_like(theta))
        off_axis = r > _TINY
        # sin(theta) / r -> 1 / theta_d'(0) = 1 on the axis.
        s = torch.where(off_axis, torch.sin(theta) / torch.where(off_axis, r, torch.ones_like(r)), torch.ones_like(r))
        rays = torch.stack([s * a, s * b, torch.cos(theta)], dim=-1)
        rays = torch.where(valid[..., None], rays, torch.zeros_like(rays))
        return (rays, valid) if return_valid else rays


class Equirectangular(CameraModel):
    """Equirectangular panorama ``width x height`` pixels covering the full sphere; no learnable parameters.

    Column ``x`` is longitude ``(x + 0.5) / W * 2 pi - pi`` (0 looks along +z, positive turns towards +x), row
    ``y`` is latitude ``(y + 0.5) / H * pi - pi / 2`` (positive looks down, +y): the ray is
    ``(cos(lat) sin(lon), sin(lat), cos(lat) cos(lon))``. Every pixel and every non-zero point is valid.
    """

    num_params = 0
    name = "equirectangular"

    def __init__(self, width: int, height: int, batch_shape: tuple[int, ...] = (),
                 dtype: torch.dtype = torch.float32, device=None) -> None:
        if int(width) <= 0 or int(height) <= 0:
            raise ValueError(f"Equirectangular width and height must be positive, got {width} x {height}")
        self.width, self.height = int(width), int(height)
        super().__init__(torch.zeros(*batch_shape, 0, dtype=dtype, device=device))

    def project(self, points: Tensor, return_valid: bool = False):
        _check_last("points", points, 3, "[..., N, 3]")
        x, y, z = points.unbind(-1)
        lon = torch.atan2(x, z)
        lat = torch.atan2(y, _safe_sqrt(x * x + z * z))
        pixels = torch.stack([(lon + math.pi) / (2 * math.pi) * self.width - 0.5,
                              (lat + math.pi / 2) / math.pi * self.height - 0.5], dim=-1)
        if not return_valid:
            return pixels
        return pixels, torch.linalg.vector_norm(points, dim=-1) > _TINY

    def unproject(self, pixels: Tensor, return_valid: bool = False):
        _check_last("pixels", pixels, 2, "[..., N, 2]")
        lon = (pixels[..., 0] + 0.5) / self.width * (2 * math.pi) - math.pi
        lat = (pixels[..., 1] + 0.5) / self.height * math.pi - math.pi / 2
        rays = torch.stack([torch.cos(lat) * torch.sin(lon), torch.sin(lat), torch.cos(lat) * torch.cos(lon)], dim=-1)
        return (rays, torch.ones(rays.shape[:-1], dtype=torch.bool, device=rays.device)) if return_valid else rays


# Datasets mark each frame's model with an index into CAMERA_MODELS (``camera_model [S]`` int64), so that frames
# of different models batch together.
CAMERA_MODELS = ("pinhole", "kannala_brandt", "equirectangular")


def camera_model_id(name: str) -> int:
    """The index of ``name`` in :data:`CAMERA_MODELS`; ValueError naming the known ones otherwise."""
    if name not in CAMERA_MODELS:
        raise ValueError(f"unknown camera model {name!r}: expected one of {CAMERA_MODELS}")
    return CAMERA_MODELS.index(name)


def frame_rays(camera_model: Tensor, intrinsics: Tensor, distortion: Tensor, height: int,
               width: int) -> tuple[Tensor, Tensor]:
    """Unit rays ``[..., H, W, 3]`` and masks ``[..., H, W]`` of frames of any mix of camera models.

    Args:
        camera_model: ``[...]`` int64 indices into :data:`CAMERA_MODELS`.
        intrinsics: ``[..., 3, 3]`` pixels (unused for equirectangular frames).
        distortion: ``[..., 4]`` Kannala-Brandt k1..k4 (unused for the other models).
        height, width: the image size in pixels.
    """
    kb = KannalaBrandt.from_matrix(intrinsics, distortion)
    rays, valid = kb.rays(height, width)
    pinhole_rays, _ = Pinhole(kb.params[..., :4]).rays(height, width)
    pano_rays, _ = Equirectangular(width, height, dtype=intrinsics.dtype, device=intrinsics.device).rays(height,
                                                                                                         width)
    model = camera_model[..., None, None]
    rays = torch.where((model == 0)[..., None], pinhole_rays, rays)
    rays = torch.where((model == 2)[..., None], pano_rays, rays)
    valid = torch.where(model == 1, valid, torch.ones_like(valid))
    return rays, valid
