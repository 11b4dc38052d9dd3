"""Priors at inference (``vggt-ft infer --intrinsics / --poses / --depth``): the exported prior encoder, a user's
priors as a batch in the model's input pixels, and the similarity that puts the outputs in the priors' frame and
unit.

The network's outputs are in VGGT's normalised frame (frame 0's camera, unit mean point distance) with or without
priors: the encodings carry no metric scale (:mod:`~vggt_ft.tasks.priors.encoder`). What the priors fix, the
outputs are then moved to by one similarity ``X_model = s R X_out + t``:

- scale ``s``: from depth when given (the median ratio of predicted to given depth at the given pixels: outputs in
  the depth's unit, metres), else from the poses when two or more posed frames stand apart (the scale at which the
  given poses' parallax makes the predicted depth maps agree, :func:`parallax_scale`: outputs in the poses'
  unit), else 1 (normalised);
- frame ``R, t``: the given poses' world when any is given (``R`` the chordal mean of the posed frames' rotation
  offsets, ``t`` the least-squares fit of their centres at that scale), else VGGT's (frame 0's camera).

Written into the npz: ``depth_unit``, ``world_points_unit``, ``translation_unit`` (``metre``, ``poses`` or
``normalised``), ``world_frame`` (``poses`` or ``first camera``) and ``similarity [4, 4]`` (``[sR | t]``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from vggt_ft.cameras import camera_to_world, closed_form_inverse_se3, depth_to_camera_points, project_points
from vggt_ft.errors import InputError

from .encoder import PRIORS, PriorEncoder, check_priors
from .files import Lens
from .inputs import evaluation_depth_pixels

TASK_NAME = "PriorsTask"


def prior_encoder_path(weights: str | Path) -> Path:
    """Where ``vggt-ft export`` puts a priors checkpoint's encoder beside its VGGT: ``<stem>.task.safetensors``."""
    weights = Path(weights)
    return weights.with_name(weights.stem + ".task.safetensors")


def load_prior_encoder(path: str | Path, embed_dim: int, patch_size: int) -> tuple[PriorEncoder, float]:
    """The :class:`PriorEncoder` of a ``vggt-ft export`` of a priors checkpoint, and the depth density it was
    trained at. Errors name the file when it is not one (another task's heads, keys that do not fit)."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no prior encoder here; priors need the <stem>.task.safetensors that `vggt-ft export` "
                         "writes beside the VGGT of a `vggt-ft fit priors` checkpoint (or give --prior-encoder FILE)")
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
            state = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as err:  # safetensors raises its own error types for a bad header
        raise InputError(f"{path}: not a readable safetensors file ({err})") from None
    if metadata.get("task") != TASK_NAME:
        raise InputError(f"{path}: written for the task {metadata.get('task')!r}, not {TASK_NAME!r}: it holds no prior "
                         "encoder")
    try:
        priors = check_priors([p for p in metadata.get("priors", "").split(",") if p], f"{path}: metadata priors")
    except ValueError as err:
        raise InputError(str(err)) from None
    try:
        density = float(metadata.get("depth_density", "1"))
    except ValueError:
        density = math.nan
    if not 0.0 < density <= 1.0:  # NaN too
        raise InputError(f"{path}: metadata depth_density {metadata.get('depth_density')!r} is not in (0, 1]")
    encoder = PriorEncoder(embed_dim, patch_size, priors)
    prefix = "prior_encoder."
    missing, unexpected = encoder.load_state_dict({k[len(prefix):]: v for k, v in state.items()
                                                   if k.startswith(prefix)}, strict=False)
    if missing or unexpected:
        raise InputError(f"{path}: its prior encoder does not fit a {embed_dim}-wide backbone with patch {patch_size} "
                         f"taking {list(priors)}: missing {missing[:4]}, unexpected {unexpected[:4]}")
    for name, value in encoder.state_dict().items():
        if not torch.isfinite(value).all():
            raise InputError(f"{path}: {prefix}{name} has non-finite values")
    return encoder.eval(), density


def priors_batch(files: list[Path], maps: list, image_hw: tuple[int, int], lenses: dict[int, Lens] | None = None,
                 poses: dict[int, np.ndarray] | None = None, depths: dict[int, np.ndarray] | None = None,
                 depth_density: float = 1.0) -> dict[str, Tensor]:
    """A one-scene batch of priors (``[1, S, ...]``, :class:`PriorEncoder`'s keys) for images ``files`` preprocessed
    to ``image_hw`` with pixel maps ``maps`` (:class:`~vggt_ft.backbone.PixelMap`): intrinsics mapped to the input's
    pixels, poses as given, depth sampled at the input's pixel centres (nearest) and thinned to ``depth_density``
    as evaluation thins it. A frame missing from a dict has no prior of that kind."""
    S, (H, W) = len(files), image_hw
    batch: dict[str, Tensor] = {}
    if lenses is not None:
        K = torch.eye(3, dtype=torch.float64).repeat(S, 1, 1)
        model = torch.zeros(S, dtype=torch.int64)
        distortion = torch.zeros(S, 4, dtype=torch.float64)
        for i, lens in lenses.items():
            if lens.model == 2:  # equirectangular: the whole sphere must still fill the input
                _check_full_frame(files[i], maps[i], image_hw)
            K[i] = torch.from_numpy(maps[i].matrix @ lens.K)
            model[i], distortion[i] = lens.model, torch.from_numpy(lens.distortion)
        batch.update(intrinsics=K.float()[None], camera_model=model[None], distortion=distortion.float()[None],
                     has_intrinsics=_flags(S, lenses))
    if poses is not None:
        E = torch.eye(4, dtype=torch.float64)[:3].repeat(S, 1, 1)
        for i, pose in poses.items():
            E[i] = torch.from_numpy(pose)
        batch.update(extrinsics=E.float()[None], has_pose=_flags(S, poses))
    if depths is not None:
        depth = torch.zeros(S, H, W)
        for i, d in depths.items():
            depth[i] = torch.from_numpy(_resample_depth(files[i], d, maps[i], image_hw))
        valid = (depth > 0) & evaluation_depth_pixels((S, H, W), depth_density)
        batch.update(prior_depth=depth[None], prior_depth_valid=valid[None], has_depth=_flags(S, depths))
    return batch


def _flags(S: int, given: dict) -> Tensor:
    flags = torch.zeros(1, S, dtype=torch.bool)
    flags[0, list(given)] = True
    return flags


def _check_full_frame(file: Path, pixel_map, image_hw: tuple[int, int]) -> None:
    h, w = pixel_map.original_hw
    corners = np.array([[-0.5, -0.5, 1.0], [w - 0.5, h - 0.5, 1.0]]) @ pixel_map.matrix.T
    if not np.allclose(corners[:, :2], [[-0.5, -0.5], [image_hw[1] - 0.5, image_hw[0] - 0.5]], atol=1e-3):
        raise InputError(f"{file}: an equirectangular prior needs the whole panorama in the model's input, but "
                         "preprocessing cropped or padded it: use --mode pad with a 2:1 panorama")


def _resample_depth(file: Path, depth: np.ndarray, pixel_map, image_hw: tuple[int, int]) -> np.ndarray:
    """``depth [h, w]`` of the photo ``file`` (any resolution of its aspect ratio) at the input's pixel centres."""
    ph, pw = pixel_map.original_hw
    dh, dw = depth.shape
    if abs(dw / dh - pw / ph) > 0.01 * pw / ph:
        raise InputError(f"depth for {file.name}: {dw}x{dh} does not have the photo's aspect ratio ({pw}x{ph})")
    H, W = image_hw
    x_in, y_in = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    x = (x_in - pixel_map.offset_x) / pixel_map.scale_x  # photo pixels
    y = (y_in - pixel_map.offset_y) / pixel_map.scale_y
    xd = np.rint((x + 0.5) * dw / pw - 0.5).astype(np.int64)
    yd = np.rint((y + 0.5) * dh / ph - 0.5).astype(np.int64)
    inside = (xd >= 0) & (xd < dw) & (yd >= 0) & (yd < dh)
    out = np.zeros((H, W), dtype=np.float32)
    out[inside] = depth[yd[inside], xd[inside]]
    return out


@dataclass(frozen=True)
class Similarity:
    """``X_model = scale * rotation @ X_out + translation``: outputs in the priors' frame and unit."""

    scale: float
    rotation: np.ndarray
    translation: np.ndarray
    unit: str  # "metre", "poses" or "normalised"
    frame: str  # "poses" or "first camera"

    @property
    def matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = self.scale * self.rotation, self.translation
        return m


# The parallax search: candidate scales on a log grid around a first guess, then finer grids around the best.
_SEARCH_DECADES, _SEARCH_STEPS, _REFINE_STEPS, _REFINE_ROUNDS = 3.0, 241, 21, 4
_POINTS_PER_FRAME = 1024
_PARTNERS = 3  # each frame is compared with the frames whose given centres are nearest: the most overlap
_CANDIDATES_PER_CHUNK = 16  # bounds memory: [pairs, chunk, points, 3] float64
_OUTSIDE_COST = 1.0  # a point that lands behind or outside the other frame costs as a factor e off in depth
_MIN_GAIN = 0.2  # the best scale must cost at least 20 % less than no baseline at all, or the scale is unseen


def parallax_scale(depth: Tensor, intrinsics: Tensor, given: Tensor) -> float | None:
    """Model units per pose unit, from the parallax the given poses put between the predicted depth maps.

    ``depth [N, H, W]`` and ``intrinsics [N, 3, 3]`` (pixels, vggt-ft's convention) predicted, in model units;
    ``given [N, 3, 4]`` OpenCV camera-from-world in the poses' unit, for the same ``N >= 2`` frames. The scale
    ``s`` is the one at which each frame's depth, unprojected, moved by the given relative pose with its
    translation times ``s`` and projected into its nearest frames, agrees best with their depth (the median of
    ``|log(z / depth)|``, a point landing outside counting as :data:`_OUTSIDE_COST`): a search over ``s``, since
    where a point lands moves with ``s``. ``None`` where the baselines leave the scale unseen (the best ``s`` costs
    less than 20 % below no translation at all: camera centres that do not stand apart, or depth that does not fit).

    Why not the predicted camera centres: a barely trained model's carry no scale. On the priors recipe's held-out
    scenes at 300 steps (``benchmarks/priors_learning.py``) a least-squares fit of them gave a negative scale, so
    none, on 5 of 8 scenes, and the ratios of the distances between them were 66x off (median); this search gives
    every scene a scale, 13 % off (median). At 1000 steps, where the predicted centres do line up, both are 9 % off
    (0.089 against the fit's 0.090). Its error grows with the depth maps' disagreement over the baseline:
    each frame's depth off by its own few percent moves the scale by several times that on short baselines."""
    N, H, W = depth.shape
    if N < 2:
        return None
    depth, K, E = depth.double(), intrinsics.double(), given.double()
    stride = max(1, round(math.sqrt(H * W / _POINTS_PER_FRAME)))
    points = depth_to_camera_points(depth, K)[:, stride // 2::stride, stride // 2::stride].flatten(1, 2)  # [N, P, 3]
    centres = closed_form_inverse_se3(E)[:, :, 3]
    apart = torch.cdist(centres, centres) + torch.diag(torch.full((N,), torch.inf, dtype=torch.float64))
    nearest = apart.argsort(dim=1)[:, :min(_PARTNERS, N - 1)]
    source = torch.arange(N).repeat_interleave(nearest.shape[1])  # pairs (source[n], target[n])
    target = nearest.flatten()
    targets = depth[target][:, None]  # [pairs, 1, H, W]
    # World points at scale s are R^T p + s C: the rotated part once, the centres scaled per candidate.
    turned = camera_to_world(points, torch.cat([E[:, :, :3], torch.zeros_like(E[:, :, 3:])], dim=-1))[source]

    def cost(scales: Tensor) -> Tensor:  # [C] -> [C]
        out = []
        for chunk in scales.split(_CANDIDATES_PER_CHUNK):
            # The given world in model units: every given translation (so every centre) times the candidate scale.
            world = turned[:, None] + chunk[None, :, None, None] * centres[source][:, None, None]  # [pairs, C, P, 3]
            scaled = torch.cat([E[target, None, :, :3].expand(-1, len(chunk), 3, 3),
                                E[target, None, :, 3:] * chunk[None, :, None, None]], dim=-1)  # [pairs, C, 3, 4]
            uv, z = project_points(world, scaled, K[target][:, None].expand(-1, len(chunk), 3, 3))
            inside = (z > 0) & (uv[..., 0] >= 0) & (uv[..., 0] <= W - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= H - 1)
            grid = torch.stack([uv[..., 0] / max(W - 1, 1), uv[..., 1] / max(H - 1, 1)], -1) * 2 - 1
            seen = torch.nn.functional.grid_sample(targets, grid.nan_to_num(0).clamp(-2, 2).flatten(1, 2)[:, None],
                                                   align_corners=True)[:, 0, 0].reshape(z.shape)
            ok = inside & (seen > 0)
            residual = torch.where(ok, (z.clamp_min(1e-12) / seen.clamp_min(1e-12)).log().abs(),
                                   torch.full_like(z, _OUTSIDE_COST))
            out.append(residual.transpose(0, 1).flatten(1).median(dim=1).values)
        return torch.cat(out)

    baseline = apart[source, target].median()  # pose units: the first guess's
    if not bool(baseline > 0):
        return None
    scales = float(depth.median() / baseline) * torch.logspace(-_SEARCH_DECADES, _SEARCH_DECADES, _SEARCH_STEPS,
                                                                 dtype=torch.float64)
    for _ in range(_REFINE_ROUNDS + 1):
        costs = cost(scales)
        best = int(costs.argmin())
        scale, best_cost = float(scales[best]), float(costs[best])
        scales = torch.linspace(float(scales[max(best - 1, 0)]), float(scales[min(best + 1, len(scales) - 1)]),
                                _REFINE_STEPS, dtype=torch.float64)
    if best_cost > (1 - _MIN_GAIN) * float(cost(torch.zeros(1, dtype=torch.float64))[0]):
        return None
    return scale if math.isfinite(scale) and scale > 0 else None


def fit_similarity(extrinsics: Tensor, intrinsics: Tensor, depth: Tensor, priors: dict[str, Tensor]) -> Similarity:
    """The similarity from the given priors (module docstring) for one scene's predictions: ``extrinsics [S, 3, 4]``
    OpenCV camera-from-world, ``intrinsics [S, 3, 3]`` (pixels of the input) and ``depth [S, H, W]`` in VGGT's
    frame; ``priors`` as :func:`priors_batch` gives."""
    E = extrinsics.double()
    scale, unit = 1.0, "normalised"
    if "has_depth" in priors:
        valid = priors["prior_depth_valid"][0] & priors["has_depth"][0][:, None, None] & (depth > 0)
        if bool(valid.any()):
            scale, unit = float((depth.double()[valid] / priors["prior_depth"][0].double()[valid]).median()), "metre"
    if "has_pose" not in priors or not bool(priors["has_pose"].any()):
        return Similarity(scale, np.eye(3), np.zeros(3), unit, "first camera")
    posed = priors["has_pose"][0]
    Ep, Eu = E[posed], priors["extrinsics"][0][posed].double()
    Rp, Ru = Ep[:, :, :3], Eu[:, :, :3]
    # R_u = R_p R for every posed frame: R is the rotation nearest (chordal) to the mean of R_p^T R_u.
    u, _, vt = torch.linalg.svd((Rp.transpose(1, 2) @ Ru).sum(0))
    R = u @ torch.diag(torch.tensor([1.0, 1.0, float(torch.det(u @ vt).sign())], dtype=u.dtype)) @ vt
    Cp = -(Rp.transpose(1, 2) @ Ep[:, :, 3:])[..., 0]
    Cu = (R @ -(Ru.transpose(1, 2) @ Eu[:, :, 3:]))[..., 0]  # the given centres, turned into the model's axes
    if unit == "normalised":
        fitted = parallax_scale(depth[posed], intrinsics[posed], Eu)
        if fitted is not None:
            scale, unit = fitted, "poses"
    t = (Cp - scale * Cu).mean(0)
    return Similarity(scale, R.numpy(), t.numpy(), unit, "poses")


def apply_similarity(similarity: Similarity, extrinsics: Tensor, depth: Tensor, world_points: Tensor
                     ) -> tuple[Tensor, Tensor, Tensor]:
    """``extrinsics [..., 3, 4]``, ``depth [...]`` and ``world_points [..., 3]`` of the model's frame in the
    similarity's frame and unit (camera-from-world stays OpenCV)."""
    s = similarity.scale
    R = torch.as_tensor(similarity.rotation, dtype=extrinsics.dtype, device=extrinsics.device)
    t = torch.as_tensor(similarity.translation, dtype=extrinsics.dtype, device=extrinsics.device)
    rotation = extrinsics[..., :3] @ R
    translation = (extrinsics[..., 3] + (extrinsics[..., :3] @ t[:, None])[..., 0]) / s
    points = ((world_points - t.to(world_points.dtype)) @ R.to(world_points.dtype)) / s
    return torch.cat([rotation, translation[..., None]], dim=-1), depth / s, points


def used_priors(batch: dict[str, Tensor], S: int) -> dict[str, np.ndarray]:
    """What a scene was given, for its npz: ``priors_given [S, 3]`` bool (columns :data:`PRIORS`), the prior
    intrinsics (input pixels) and extrinsics, and how many depth pixels each frame got."""
    given = np.stack([batch[f"has_{p}"][0].numpy() if f"has_{p}" in batch else np.zeros(S, dtype=bool)
                      for p in PRIORS], axis=1)
    out = {"priors_given": given, "prior_names": np.array(PRIORS)}
    if "has_intrinsics" in batch:
        out["prior_intrinsics"] = batch["intrinsics"][0].numpy()
        out["prior_camera_model"] = batch["camera_model"][0].numpy()
        out["prior_distortion"] = batch["distortion"][0].numpy()
    if "has_pose" in batch:
        out["prior_extrinsics"] = batch["extrinsics"][0].numpy()
    if "has_depth" in batch:
        out["prior_depth_pixels"] = batch["prior_depth_valid"][0].sum(dim=(1, 2)).numpy()
    return out


def unit_arrays(similarity: Similarity | None) -> dict[str, np.ndarray]:
    """The npz's statement of each output's unit and frame (``None``: no priors, VGGT's normalised frame)."""
    if similarity is None:
        similarity = Similarity(1.0, np.eye(3), np.zeros(3), "normalised", "first camera")
    unit = np.array(similarity.unit)
    return {"depth_unit": unit, "world_points_unit": unit, "translation_unit": unit,
            "world_frame": np.array(similarity.frame), "similarity": similarity.matrix}


def read_scene_priors(files: list[Path], intrinsics: str | None = None, poses: str | None = None,
                      depth: str | None = None, depth_scale: float | None = None) -> dict[str, dict]:
    """The priors files of one scene, read and checked before any model is loaded: ``{"intrinsics" | "pose" |
    "depth": {image position: value}}`` for those given."""
    from .files import read_depth, read_intrinsics, read_poses

    out = {}
    if intrinsics is not None:
        out["intrinsics"] = read_intrinsics(intrinsics, files)
    if poses is not None:
        out["pose"] = read_poses(poses, files)
    if depth is not None:
        out["depth"] = read_depth(depth, files, depth_scale)
    elif depth_scale is not None:
        raise InputError("--depth-scale is the unit of --depth's files; give --depth too")
    return out


def predict_with_priors(model, encoder: PriorEncoder, images: Tensor, batch: dict[str, Tensor]
                        ) -> tuple[dict, dict[str, np.ndarray]]:
    """One scene ``images [S, 3, H, W]`` in [0, 1] through ``model`` with its priors ``batch``
    (:func:`priors_batch`), outputs moved to the priors' frame and unit (:func:`fit_similarity`); returns the
    outputs (``[1, S, ...]``, as :meth:`VGGT.forward`) and the npz arrays that say what was given and which unit."""
    from vggt_ft.cameras import extri_intri_to_pose_encoding, pose_encoding_to_extri_intri

    from .encoder import vggt_with_priors

    device = images.device
    on_device = {k: v.to(device) for k, v in batch.items()}
    with torch.no_grad():
        out = vggt_with_priors(model, encoder, images[None], on_device)
    hw = tuple(images.shape[-2:])
    extrinsics, intrinsics = pose_encoding_to_extri_intri(out["pose_enc"].float(), hw)
    similarity = fit_similarity(extrinsics[0].cpu(), intrinsics[0].cpu(), out["depth"][0, ..., 0].float().cpu(), batch)
    extrinsics, depth, points = apply_similarity(similarity, extrinsics.cpu().double(),
                                                 out["depth"].cpu().double(), out["world_points"].cpu().double())
    out = {**out, "pose_enc": extri_intri_to_pose_encoding(extrinsics, intrinsics.cpu().double(), hw),
           "depth": depth.float(), "world_points": points.float()}
    return out, {**used_priors(batch, images.shape[0]), **unit_arrays(similarity)}
