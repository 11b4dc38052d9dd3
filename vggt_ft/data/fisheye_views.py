"""``FisheyeViews``: Kannala-Brandt fisheye views of any pinhole scene dataset, made by remapping its images.

Each output pixel's fisheye ray is projected with the source frame's pinhole camera (same optical centre and
orientation, so the extrinsics are the source's) and the source is sampled there with ``cv2.remap``: RGB
bilinearly, depth and validity at the nearest source pixel. Depth becomes range along the fisheye ray: the nearest
source pixel's 3D point ``P`` (its z-depth times its pinhole ray) is exact, and so is its distance ``|P|`` from the
camera centre, which is the ``ray_depth``. The output point is ``ray_depth * ray``, on the fisheye ray; it is off
the surface by at most the nearest-neighbour error, ``|P|`` times the angle of half a source pixel diagonal
(``<= |P| * 0.71 / f_source``). ``depth`` (z) and ``world_points`` are of that same point, so every key agrees with
the fisheye camera (as :func:`~vggt_ft.data.synthetic.render_scene` does for its fisheye scenes).

Calibration, per scene, drawn from ``(seed, epoch, index)`` so that DDP ranks and workers agree:

- k1..k4 uniform in the ranges of one lens family, the family drawn uniformly (see :data:`DEFAULT_LENSES`);
- square pixels, principal point ``(W / 2, H / 2)`` (the toolkit's convention);
- the focal: a pinhole image holds nothing beyond its own field of view, so a fisheye view of a 60-degree image is
  a 60-degree fisheye image. The focal puts the fisheye's horizontal edge ray (``W / 2`` from the principal point)
  at the source's horizontal half field of view ``atan(W_s / 2 / fx_s)`` (the pose encoding's ``fov_w / 2``),
  times ``coverage`` drawn per scene: the fisheye spans the source from edge to edge, its edge columns see the
  source's edge columns, and only the radial spacing changes (relative to the edge, an equidistant lens magnifies
  the centre of a 60-degree view by ``tan(30 deg) / (30 deg) = 1.10``, an equisolid one by 1.12). Barrel
  distortion pulls the source's corners in, so the fisheye's corners look slightly past them: about 5 % of the
  pixels of a square 60-degree view, in the corners, are invalid. ``coverage > 1`` zooms out (an empty margin, as a
  circular fisheye has; the content is no more distorted), ``< 1`` crops. Strong fisheye distortion needs wide
  sources;
- the focal is lengthened where needed so that no pixel's ray is more than ``max_ray_deg`` off the axis, and every
  lens family must be monotone up to that angle (checked when the wrapper is built), so every drawn lens is
  one-to-one over the whole image. At sampling time the lens is checked again with
  :meth:`~vggt_ft.cameras.KannalaBrandt.max_angle` and shrunk towards the equidistant lens if it ever is not.

Label-free teacher-student adaptation (Fisheye3R, arXiv 2603.28896: perspective images without ground truth are
warped to fisheye and the frozen pinhole model's predictions on the originals supervise the student):
``keep_source=True`` adds the perspective originals and where each fisheye pixel samples them, and accepts sources
without depth (then there is no ``ray_depth`` / ``depth`` / ``world_points`` and ``valid`` is ``source_valid``) and,
with ``source_fov_deg``, without intrinsics (e.g. :class:`~vggt_ft.data.ImageFolders`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from ..cameras import KannalaBrandt, Pinhole, camera_model_id, camera_to_world

__all__ = ["DEFAULT_LENSES", "FisheyeViews"]

# k1..k4 ranges (lo, hi) of each lens family; a draw picks a family, then each coefficient uniformly in its range.
DEFAULT_LENSES: dict[str, tuple[tuple[float, float], ...]] = {
    # r = f theta, the ideal fisheye; near-equidistant real lenses (TUM-VI's, about (0.0035, 0.0007, -0.002,
    # 0.0002)) lie in these ranges.
    "equidistant": ((-0.02, 0.02), (-0.005, 0.005), (-0.002, 0.002), (-0.0002, 0.0002)),
    # r = 2 f sin(theta / 2) = f (theta - theta^3 / 24 + theta^5 / 1920 - ...), the common photographic fisheye.
    "equisolid": ((-0.048, -0.035), (0.0004, 0.0006), (0.0, 0.0), (0.0, 0.0)),
    # An OpenCV-fitted (cv2.fisheye) wide lens of the action-camera kind: the Intel RealSense T265's factory
    # calibration (-0.0081, 0.0432, -0.0399, 0.0069), +-10 %. Fitted coefficients alternate in sign and cancel, so
    # the ranges stay narrow: their lower ends (the least monotone lens, see _check_lenses) fold at 84 degrees.
    "opencv_fitted": ((-0.0089, -0.0073), (0.0389, 0.0475), (-0.0439, -0.0359), (0.0062, 0.0076)),
}

_PINHOLE = camera_model_id("pinhole")
_KANNALA_BRANDT = camera_model_id("kannala_brandt")


def _theta_d(theta: torch.Tensor | float, k: torch.Tensor) -> torch.Tensor:
    return KannalaBrandt.distort(torch.as_tensor(theta, dtype=torch.float64), k)


def _max_angle(k: torch.Tensor) -> float:
    """Radians where ``theta_d`` of k1..k4 ``[4]`` stops increasing (the focal plays no part)."""
    params = torch.cat([torch.tensor([1.0, 1.0, 0.0, 0.0], dtype=torch.float64), k.to(torch.float64)])
    return float(KannalaBrandt(params).max_angle())


def _check_lenses(lenses: Mapping[str, Sequence[Sequence[float]]], max_ray: float) -> dict[str, torch.Tensor]:
    """``{family: [4, 2] float64 (lo, hi)}``; ValueError unless every lens the ranges allow is monotone to
    ``max_ray``.

    The slope ``1 + 3 k1 u + 5 k2 u^2 + 7 k3 u^3 + 9 k4 u^4`` (``u = theta^2 > 0``) grows with every coefficient, so
    the lens of the ranges' lower ends has the smallest slope at every angle: if it is monotone up to ``max_ray``,
    all of them are.
    """
    if not isinstance(lenses, Mapping) or not lenses:
        raise ValueError(f"lenses must be a non-empty mapping of family name -> 4 (lo, hi) ranges of k1..k4, "
                         f"got {lenses!r}")
    out = {}
    for name, ranges in lenses.items():
        try:
            table = torch.tensor([[float(lo), float(hi)] for lo, hi in ranges], dtype=torch.float64)
        except (TypeError, ValueError):
            table = None
        if table is None or table.shape != (4, 2) or not bool(torch.isfinite(table).all()) \
                or bool((table[:, 0] > table[:, 1]).any()):
            raise ValueError(f"lens {name!r}: expected 4 finite (lo, hi) ranges with lo <= hi, for k1..k4, "
                             f"got {ranges!r}")
        worst = _max_angle(table[:, 0])
        if worst < max_ray:
            raise ValueError(
                f"lens {name!r}: the k1..k4 ranges {[tuple(r) for r in table.tolist()]} allow lenses that are not "
                f"monotone over the image: the lower ends {table[:, 0].tolist()} stop increasing at "
                f"{math.degrees(worst):.1f} degrees, before max_ray_deg={math.degrees(max_ray):g}; narrow the "
                "ranges or lower max_ray_deg")
        out[str(name)] = table
    return out


class FisheyeViews(Dataset):
    """Kannala-Brandt fisheye views of a pinhole scene dataset (see the module docstring for the geometry).

    Args:
        dataset: the source (``class_path`` in recipes): samples with ``images [S, 3, Hs, Ws]`` in [0, 1],
            ``intrinsics [S, 3, 3]`` pixels, ``extrinsics [S, 3, 4]`` and z-``depth [S, Hs, Ws]`` (0 invalid), maybe
            ``valid [S, Hs, Ws]`` bool. Only pinhole sources: non-zero ``distortion`` is refused.
        out_hw: output ``(H, W)``, multiples of 14; default the source's size.
        lenses: lens families ``{name: [(lo, hi)] * 4}`` for k1..k4; default :data:`DEFAULT_LENSES`.
        coverage: ``(lo, hi)``: the fisheye's horizontal edge ray as a multiple of the source's horizontal half
            field of view, drawn per scene (1: edge to edge).
        max_ray_deg: no pixel's ray is further than this off the optical axis (the focal is lengthened where it
            would be); every lens family must be monotone up to it.
        keep_source: add ``source_images``, ``source_intrinsics``, ``source_pixels`` and ``source_valid``, and accept
            sources without depth (label-free adaptation).
        source_fov_deg: horizontal field of view assumed for sources without intrinsics (principal point at the
            centre); sources with intrinsics use theirs.
        seed: the calibration draw's seed: scene ``index`` of epoch ``e`` draws from ``(seed, e, index)``.

    Items: ``index`` or ``(index, num_frames)`` when the source takes a frame count. Returned (``S`` frames,
    output ``H x W``): ``images [S, 3, H, W]`` in [0, 1] (0 outside the source), ``intrinsics [S, 3, 3]``,
    ``distortion [S, 4]`` k1..k4, ``camera_model [S]`` int64 (Kannala-Brandt), ``valid [S, H, W]`` bool, the
    source's ``extrinsics`` and ``name``; with depth ``ray_depth [S, H, W]`` (range), ``depth [S, H, W]`` (z, negative
    past 90 degrees), ``world_points [S, H, W, 3]`` (0 where invalid); with ``keep_source`` also
    ``source_images [S, 3, Hs, Ws]``, ``source_intrinsics [S, 3, 3]``, ``source_pixels [S, H, W, 2]`` (the source pixel
    ``(x, y)`` each output pixel samples; -1 where its ray misses the source camera's front) and
    ``source_valid [S, H, W]`` (it lies inside the source image).
    """

    def __init__(self, dataset: Dataset, out_hw: tuple[int, int] | None = None,
                 lenses: dict[str, list[tuple[float, float]]] | None = None,
                 coverage: tuple[float, float] = (1.0, 1.0), max_ray_deg: float = 80.0, keep_source: bool = False,
                 source_fov_deg: float | None = None, seed: int = 0) -> None:
        if out_hw is not None:
            if len(out_hw) != 2 or any(not isinstance(v, int) or isinstance(v, bool) or v <= 0 or v % 14
                                       for v in out_hw):
                raise ValueError(f"out_hw must be (height, width), positive multiples of 14, got {out_hw!r}")
            out_hw = (int(out_hw[0]), int(out_hw[1]))
        if len(coverage) != 2 or not 0 < float(coverage[0]) <= float(coverage[1]) \
                or not math.isfinite(float(coverage[1])):
            raise ValueError(f"coverage must be (lo, hi) with 0 < lo <= hi, got {coverage!r}")
        if not 0 < float(max_ray_deg) <= 180:
            raise ValueError(f"max_ray_deg must be in (0, 180], got {max_ray_deg!r}")
        if source_fov_deg is not None and not 0 < float(source_fov_deg) < 180:
            raise ValueError(f"source_fov_deg must be in (0, 180) (a pinhole field of view), got {source_fov_deg!r}")
        self.dataset = dataset
        self.out_hw = out_hw
        self.max_ray = math.radians(float(max_ray_deg))
        self.lenses = _check_lenses(DEFAULT_LENSES if lenses is None else lenses, self.max_ray)
        self.coverage = (float(coverage[0]), float(coverage[1]))
        self.keep_source = bool(keep_source)
        self.source_fov_deg = None if source_fov_deg is None else float(source_fov_deg)
        self.seed, self.epoch = int(seed), 0

    @property
    def takes_frame_count(self) -> bool:
        """The source's: items ``(index, num_frames)`` are passed on to it."""
        return bool(getattr(self.dataset, "takes_frame_count", False))

    def __len__(self) -> int:
        return len(self.dataset)

    def set_epoch(self, epoch: int) -> None:
        """New calibrations for the same scenes; the source's own ``set_epoch`` too, when it has one."""
        self.epoch = int(epoch)
        if hasattr(self.dataset, "set_epoch"):
            self.dataset.set_epoch(epoch)

    # ----------------------------------------------------------------------------------------------------------
    # Calibration
    # ----------------------------------------------------------------------------------------------------------

    def lens(self, index: int) -> tuple[str, torch.Tensor, float]:
        """Scene ``index``'s draw: lens family, k1..k4 ``[4]`` float64 and coverage (before any shrinking)."""
        rng = np.random.default_rng([self.seed % 2**64, self.epoch, int(index) % 2**64])
        names = list(self.lenses)
        name = names[int(rng.integers(len(names)))]
        table = self.lenses[name].numpy()
        k = torch.from_numpy(rng.uniform(table[:, 0], table[:, 1]))
        return name, k, float(rng.uniform(*self.coverage))

    def calibration(self, index: int, source_intrinsics: torch.Tensor, source_hw: Sequence[int],
                    out_hw: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor]:
        """Scene ``index``'s fisheye ``intrinsics [S, 3, 3]`` and k1..k4 ``[S, 4]`` (float64) for source frames of
        ``source_intrinsics [S, 3, 3]`` and ``source_hw``, output ``out_hw``: one lens per scene, one focal per
        frame (frames of different source focals get different fisheye focals)."""
        _, k, coverage = self.lens(index)
        # Never taken for ranges __init__ accepted (their every lens is monotone up to max_ray); a lens that
        # is not must still never reach the image: theta_d(t k) has the slope (1 - t) + t slope(k) > 0 for t -> 0.
        for _ in range(64):
            if _max_angle(k) >= self.max_ray:
                break
            k = k * 0.5
        else:
            k = torch.zeros_like(k)
        height, width = int(out_hw[0]), int(out_hw[1])
        fx_s = source_intrinsics[:, 0, 0].to(torch.float64)
        edge = coverage * torch.atan((int(source_hw[1]) / 2) / fx_s)  # [S] radians
        focal = (width / 2) / _theta_d(edge, k)
        # The farthest pixel corner from the principal point keeps its ray within max_ray (theta_d increases up
        # to it, so this bounds every pixel's ray).
        corner = math.hypot(width / 2 + 0.5, height / 2 + 0.5)
        focal = torch.clamp(focal, min=float(corner / _theta_d(self.max_ray, k)))
        intrinsics = torch.zeros(len(focal), 3, 3, dtype=torch.float64)
        intrinsics[:, 0, 0] = intrinsics[:, 1, 1] = focal
        intrinsics[:, 0, 2], intrinsics[:, 1, 2], intrinsics[:, 2, 2] = width / 2, height / 2, 1.0
        return intrinsics, k.expand(len(focal), 4).clone()

    # ----------------------------------------------------------------------------------------------------------
    # Samples
    # ----------------------------------------------------------------------------------------------------------

    def _where(self, item) -> str:
        return f"FisheyeViews sample {item!r} of {type(self.dataset).__name__}"

    def _field(self, sample: dict, item, key: str, shape: tuple, expected: str, dtype=None) -> torch.Tensor:
        value = sample[key]
        if not isinstance(value, torch.Tensor) or tuple(value.shape) != shape or \
                (dtype is not None and value.dtype != dtype):
            got = f"{list(value.shape)} {value.dtype}" if isinstance(value, torch.Tensor) else type(value).__name__
            raise ValueError(f"{self._where(item)}: {key!r} must be {expected} = {list(shape)}"
                             f"{'' if dtype is None else f' {dtype}'}, got {got}")
        return value

    def _source_intrinsics(self, sample: dict, item, frames: int, hw: tuple[int, int]) -> torch.Tensor:
        if "intrinsics" in sample:
            return self._field(sample, item, "intrinsics", (frames, 3, 3), "[S, 3, 3]").to(torch.float64)
        if self.source_fov_deg is None:
            raise ValueError(f"{self._where(item)} has no 'intrinsics': set source_fov_deg to assume a horizontal "
                             "field of view for sources without them")
        focal = (hw[1] / 2) / math.tan(math.radians(self.source_fov_deg) / 2)
        intrinsics = torch.tensor([[focal, 0.0, hw[1] / 2], [0.0, focal, hw[0] / 2], [0.0, 0.0, 1.0]],
                                  dtype=torch.float64)
        return intrinsics.expand(frames, 3, 3).clone()

    def _check_pinhole(self, sample: dict, item, frames: int) -> None:
        if "camera_model" in sample and bool((torch.as_tensor(sample["camera_model"]) != _PINHOLE).any()):
            raise ValueError(f"{self._where(item)}: FisheyeViews needs pinhole sources, got camera_model "
                             f"{torch.as_tensor(sample['camera_model']).tolist()}")
        if "distortion" in sample:
            distortion = self._field(sample, item, "distortion", (frames, 4), "[S, 4]")
            if bool((distortion != 0).any()):
                raise ValueError(f"{self._where(item)}: FisheyeViews needs pinhole sources, got non-zero "
                                 f"distortion {distortion.tolist()}")

    def __getitem__(self, item) -> dict:
        sample = self.dataset[item]
        if not isinstance(sample, Mapping) or "images" not in sample:
            got = sorted(sample) if isinstance(sample, Mapping) else type(sample).__name__
            raise ValueError(f"{self._where(item)}: expected a dict with 'images' [S, 3, H, W], got {got}")
        images = sample["images"]
        if not isinstance(images, torch.Tensor) or images.ndim != 4 or images.shape[1] != 3 \
                or not images.is_floating_point():
            got = f"{list(images.shape)} {images.dtype}" if isinstance(images, torch.Tensor) else type(images).__name__
            raise ValueError(f"{self._where(item)}: 'images' must be a float tensor [S, 3, H, W] in [0, 1], got {got}")
        frames, hs, ws = images.shape[0], images.shape[2], images.shape[3]
        has_depth = "depth" in sample
        if not has_depth and not self.keep_source:
            raise ValueError(f"{self._where(item)} has no 'depth' (keys {sorted(sample)}): fisheye ground truth "
                             "needs z-depth; for label-free views of a source without depth set keep_source=True")
        out_hw = self.out_hw
        if out_hw is None:
            if hs % 14 or ws % 14:
                raise ValueError(f"{self._where(item)}: the source is {hs}x{ws} (HxW), not multiples of 14: set "
                                 "out_hw")
            out_hw = (hs, ws)
        height, width = out_hw
        self._check_pinhole(sample, item, frames)
        source_k = self._source_intrinsics(sample, item, frames, (hs, ws))
        extrinsics = None
        if "extrinsics" in sample:
            extrinsics = self._field(sample, item, "extrinsics", (frames, 3, 4), "[S, 3, 4]")
        if has_depth:
            depth = self._field(sample, item, "depth", (frames, hs, ws), "[S, H, W] to match the images")
            if extrinsics is None:
                raise ValueError(f"{self._where(item)} has 'depth' but no 'extrinsics' [S, 3, 4]: world_points need "
                                 "them")
            source_valid_px = torch.isfinite(depth) & (depth > 0)
            if "valid" in sample:
                source_valid_px &= self._field(sample, item, "valid", (frames, hs, ws),
                                               "[S, H, W] to match the images", torch.bool)

        index = int(item[0]) if isinstance(item, (tuple, list)) else int(item)
        if index < 0:
            index += len(self)
        intrinsics, distortion = self.calibration(index, source_k, (hs, ws), out_hw)
        params = torch.cat([intrinsics[:, 0, 0, None], intrinsics[:, 1, 1, None], intrinsics[:, :2, 2],
                            distortion], dim=-1)
        # Frames of one source camera share their rays: unproject each distinct calibration once.
        unique, inverse = torch.unique(params, dim=0, return_inverse=True)
        rays, ray_valid = KannalaBrandt(unique).rays(height, width)
        rays, ray_valid = rays[inverse], ray_valid[inverse]  # [S, H, W, 3], [S, H, W]
        pixels, front = Pinhole.from_matrix(source_k).project(rays.reshape(frames, -1, 3), return_valid=True)
        pixels, front = pixels.reshape(frames, height, width, 2), front.reshape(frames, height, width)
        x, y = pixels.unbind(-1)
        inside = ray_valid & front & (x >= -0.5) & (x <= ws - 0.5) & (y >= -0.5) & (y <= hs - 0.5)
        # Rays without a source pixel (no fisheye ray, or not in front of the source camera) sample nothing.
        pixels = torch.where((ray_valid & front)[..., None], pixels, torch.full_like(pixels, -1.0))
        # Far-off coordinates only need to stay off the image: clamped so cv2's fixed-point maps cannot overflow.
        map_x = pixels[..., 0].clamp(-1.0, ws).to(torch.float32).numpy()
        map_y = pixels[..., 1].clamp(-1.0, hs).to(torch.float32).numpy()

        rgb_source = images.detach().to(torch.float32).permute(0, 2, 3, 1).contiguous().numpy()
        rgb = np.stack([cv2.remap(rgb_source[s], map_x[s], map_y[s], cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_REPLICATE) for s in range(frames)])
        rgb = torch.from_numpy(rgb).permute(0, 3, 1, 2)
        rgb = torch.where(inside[:, None], rgb, torch.zeros_like(rgb)).contiguous()

        out = {
            "images": rgb,
            "intrinsics": intrinsics.to(torch.float32),
            "distortion": distortion.to(torch.float32),
            "camera_model": torch.full((frames,), _KANNALA_BRANDT, dtype=torch.int64),
        }
        if extrinsics is not None:
            out["extrinsics"] = extrinsics
        valid = inside
        if has_depth:
            # The nearest source pixel's own coordinates travel with its depth, so its 3D point is rebuilt
            # exactly, whichever way cv2 rounds; outside the image everything reads 0 (invalid).
            ys, xs = torch.meshgrid(torch.arange(hs, dtype=torch.float32), torch.arange(ws, dtype=torch.float32),
                                    indexing="ij")
            fields = torch.stack([xs.expand(frames, hs, ws), ys.expand(frames, hs, ws),
                                  torch.where(source_valid_px, depth.to(torch.float32), torch.zeros(())),
                                  source_valid_px.to(torch.float32)], dim=-1).contiguous().numpy()
            nearest = torch.from_numpy(np.stack([
                cv2.remap(fields[s], map_x[s], map_y[s], cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=0) for s in range(frames)])).to(torch.float64)  # [S, H, W, 4]
            xn, yn, zn, vn = nearest.unbind(-1)
            valid = inside & (vn > 0.5) & (zn > 0)
            fx, fy, cx, cy = (source_k[:, i, j, None, None] for i, j in ((0, 0), (1, 1), (0, 2), (1, 2)))
            point = torch.stack([(xn - cx) / fx * zn, (yn - cy) / fy * zn, zn], dim=-1)
            ray_depth = torch.where(valid, torch.linalg.vector_norm(point, dim=-1), torch.zeros_like(zn))
            cam = ray_depth[..., None] * rays
            world = camera_to_world(cam, extrinsics.to(torch.float64))
            out["ray_depth"] = ray_depth.to(torch.float32)
            out["depth"] = cam[..., 2].to(torch.float32)
            out["world_points"] = torch.where(valid[..., None], world, torch.zeros_like(world)).to(torch.float32)
        out["valid"] = valid
        if self.keep_source:
            out["source_images"] = images
            out["source_intrinsics"] = source_k.to(torch.float32)
            out["source_pixels"] = pixels.to(torch.float32)
            out["source_valid"] = inside
        if "name" in sample:
            out["name"] = sample["name"]
        return out
