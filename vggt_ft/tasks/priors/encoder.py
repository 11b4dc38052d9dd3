"""What a user knows, as patch-token offsets: intrinsics (a ray map), poses, depth, each optional per frame.

Each prior is encoded on its own and added to the frame's patch tokens before VGGT's first attention block
(``patch_tokens + offset``, :meth:`PriorEncoder.forward`). Every adapter ends in a zero-initialised linear layer
and its output is multiplied by the frame's presence flag, so at initialisation, and for a frame without that
prior, it adds exactly zero: the released VGGT's outputs are unchanged.

Encodings (each invariant to what the user cannot know; shapes per scene ``[S, ...]``):

- intrinsics of any camera model of :mod:`vggt_ft.cameras` (pinhole, Kannala-Brandt, equirectangular) become the
  unit ray of every pixel centre (:func:`~vggt_ft.cameras.frame_rays`), ``[3, H, W]``, patchified like the image;
- poses (OpenCV camera-from-world) become each frame's pose relative to the *pose reference*, the first frame of
  the scene with a pose: rotation as a quaternion (xyzw) and translation divided by the mean distance of the posed
  camera centres from the reference's, so poses given in any world frame and at any scale encode the same; plus
  a flag marking the reference (8 values, through an MLP, added to every patch token of the frame);
- depth (z-depth, dense or sparse, with a validity mask) becomes ``log(d / m)`` where valid, ``m`` the median of
  the scene's valid prior depth, so depth in any unit encodes the same, the mask itself, and per patch the mean of
  ``log(d / m)`` over its valid pixels and whether it has any (broadcast over the patch): ``[4, H, W]``. The patch
  mean is what makes the encoding density-invariant (Uhrig et al., "Sparsity Invariant CNNs", 2017): a patch with
  2 valid pixels and one with 196 of the same surface give it the same value, where a convolution alone sums
  ``value x weight`` over however many pixels are there.

Outputs stay in VGGT's normalised scale (frame 0's camera, unit mean point distance): none of these encodings
carries a metric scale.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import Tensor, nn

from vggt_ft.cameras import closed_form_inverse_se3, frame_rays, mat_to_quat

PRIORS = ("intrinsics", "pose", "depth")

# Batch keys each prior reads (besides its presence flag ``has_<prior> [B, S]`` bool).
PRIOR_KEYS = {"intrinsics": ("intrinsics",), "pose": ("extrinsics",), "depth": ("prior_depth", "prior_depth_valid")}


def check_priors(names: Sequence[str], field: str = "priors") -> tuple[str, ...]:
    """``names`` as a tuple, each one of :data:`PRIORS`, else a ValueError naming ``field``."""
    names = tuple(names)
    unknown = [n for n in names if n not in PRIORS]
    if unknown or len(set(names)) != len(names):
        raise ValueError(f"{field}: expected distinct names among {PRIORS}, got {list(names)}")
    return names


class _ZeroLinear(nn.Linear):
    """A linear layer that starts at exactly zero (weight and bias), so its adapter adds nothing until it trains."""

    def reset_parameters(self) -> None:
        nn.init.zeros_(self.weight)
        nn.init.zeros_(self.bias)


class PatchAdapter(nn.Module):
    """``[B, S, in, H, W]`` -> ``[B, S, (H/p)(W/p), C]``: a patchifying convolution, GELU, a zero-initialised
    linear layer (row-major patch grid, as the patch embedding's)."""

    def __init__(self, in_channels: int, embed_dim: int, patch_size: int) -> None:
        super().__init__()
        self.patchify = nn.Conv2d(in_channels, embed_dim, patch_size, stride=patch_size)
        self.act = nn.GELU()
        self.out = _ZeroLinear(embed_dim, embed_dim)

    def forward(self, x: Tensor) -> Tensor:
        B, S = x.shape[:2]
        y = self.patchify(x.flatten(0, 1)).flatten(2).transpose(1, 2)  # [B S, N, C]
        return self.out(self.act(y)).unflatten(0, (B, S))


class PriorEncoder(nn.Module):
    """Priors of a batch -> an additive offset for its patch tokens ``[B, S, N, C]``, or ``None`` when no frame of
    the batch has any (the caller then runs VGGT unchanged).

    Args:
        embed_dim: the aggregator's token width ``C``.
        patch_size: the patch embedding's stride (14).
        priors: which priors this encoder takes (a subset of :data:`PRIORS`).

    ``forward(batch, grid_hw)`` reads ``has_<prior> [B, S]`` and the keys of :data:`PRIOR_KEYS`: ``intrinsics
    [B, S, 3, 3]`` pixels (with ``camera_model [B, S]`` and ``distortion [B, S, 4]`` when not all pinhole),
    ``extrinsics [B, S, 3, 4]`` camera-from-world, ``prior_depth [B, S, H, W]`` z-depth and ``prior_depth_valid
    [B, S, H, W]`` bool. A prior this encoder does not take, or whose flag is absent, counts as absent.
    """

    def __init__(self, embed_dim: int, patch_size: int, priors: Sequence[str] = PRIORS) -> None:
        super().__init__()
        self.priors = check_priors(priors)
        self.patch_size = int(patch_size)
        self.rays = PatchAdapter(3, embed_dim, patch_size) if "intrinsics" in self.priors else None
        self.depth = PatchAdapter(4, embed_dim, patch_size) if "depth" in self.priors else None
        self.pose = (nn.Sequential(nn.Linear(8, embed_dim), nn.GELU(), _ZeroLinear(embed_dim, embed_dim))
                     if "pose" in self.priors else None)

    def present(self, batch: Mapping[str, Tensor], prior: str) -> Tensor | None:
        """``has_<prior>`` ``[B, S]`` bool where this encoder takes the prior and some frame has it, else None."""
        flag = batch.get(f"has_{prior}")
        if prior not in self.priors or flag is None or not bool(flag.any()):
            return None
        return flag.bool()

    def forward(self, batch: Mapping[str, Tensor], grid_hw: tuple[int, int]) -> Tensor | None:
        images = batch["images"]
        H, W = images.shape[-2:]
        if (H, W) != (grid_hw[0] * self.patch_size, grid_hw[1] * self.patch_size):
            raise ValueError(f"priors: images are {H}x{W} but the patch grid {grid_hw} needs "
                             f"{grid_hw[0] * self.patch_size}x{grid_hw[1] * self.patch_size}")
        offset = None
        for prior in self.priors:
            flag = self.present(batch, prior)
            if flag is None:
                continue
            for key in PRIOR_KEYS[prior]:
                if key not in batch:
                    raise KeyError(f"priors: has_{prior} is set but the batch has no {key!r}")
            if prior == "intrinsics":
                term = self.rays(ray_map(batch, (H, W)).to(images.dtype))
            elif prior == "depth":
                term = self.depth(depth_map(batch["prior_depth"], batch["prior_depth_valid"] & flag[..., None, None],
                                            self.patch_size).to(images.dtype))
            else:
                term = self.pose(pose_features(batch["extrinsics"], flag).to(images.dtype))[:, :, None, :]
            term = term * flag[..., None, None].to(term.dtype)
            offset = term if offset is None else offset + term
        return offset

    def offset(self, images: Tensor, priors: Mapping[str, Tensor] | None) -> Tensor | None:
        """:meth:`forward` for ``images [B, S, 3, H, W]`` on their own patch grid: the ``patch_offset`` a backbone
        takes, ``None`` without priors (``None``, or no frame with one)."""
        if priors is None:
            return None
        p = self.patch_size
        return self({**priors, "images": images}, (images.shape[-2] // p, images.shape[-1] // p))


def vggt_with_priors(model, encoder: PriorEncoder, images: Tensor, priors: Mapping[str, Tensor] | None,
                     query_points: Tensor | None = None) -> dict:
    """A :class:`~vggt_ft.backbone.VGGT`'s predictions for ``images`` ``[B, S, 3, H, W]`` in [0, 1] with
    ``encoder``'s offsets for ``priors`` (:meth:`PriorEncoder.forward`'s keys, ``images`` added here) on the patch
    tokens; with no prior (``None``, or no frame with one) the model's own forward, bit for bit."""
    return model(images, query_points, patch_offset=encoder.offset(images, priors))


def ray_map(batch: Mapping[str, Tensor], image_hw: tuple[int, int]) -> Tensor:
    """Unit rays of every pixel centre ``[B, S, 3, H, W]`` (camera frame, OpenCV axes) from the batch's cameras."""
    intrinsics = batch["intrinsics"].float()
    lead = intrinsics.shape[:-2]
    model = batch.get("camera_model")
    model = torch.zeros(lead, dtype=torch.int64, device=intrinsics.device) if model is None else model
    distortion = batch.get("distortion")
    distortion = intrinsics.new_zeros(*lead, 4) if distortion is None else distortion.float()
    rays, _ = frame_rays(model, intrinsics, distortion, *image_hw)
    return rays.permute(0, 1, 4, 2, 3)


def depth_map(depth: Tensor, valid: Tensor, patch_size: int) -> Tensor:
    """``[B, S, H, W]`` depth and validity -> ``[B, S, 4, H, W]``: ``log(d / median)`` where valid (the median of
    each scene's valid depth), 0 elsewhere; the mask; each ``patch_size`` patch's mean of that log over its valid
    pixels (0 where it has none) and 1 where it has any, both broadcast over the patch's pixels."""
    valid = valid & torch.isfinite(depth) & (depth > 0)
    logs = []
    for d, v in zip(depth.float(), valid):
        m = d[v].median() if bool(v.any()) else d.new_ones(())
        logs.append(torch.where(v, torch.log(d.clamp_min(1e-12) / m), torch.zeros_like(d)))
    log_depth, mask = torch.stack(logs), valid.float()
    B, S, H, W = log_depth.shape
    # torch has no masked pooling: the sum of the valid pixels' logs over their count, per patch.
    total = torch.nn.functional.avg_pool2d(log_depth.reshape(B * S, 1, H, W), patch_size)
    count = torch.nn.functional.avg_pool2d(mask.reshape(B * S, 1, H, W), patch_size)
    mean = torch.where(count > 0, total / count.clamp_min(1e-12), torch.zeros_like(total))
    pooled = torch.cat([mean, (count > 0).float()], dim=1).repeat_interleave(patch_size, dim=2)
    pooled = pooled.repeat_interleave(patch_size, dim=3).reshape(B, S, 2, H, W)
    return torch.cat([log_depth[:, :, None], mask[:, :, None], pooled], dim=2)


def pose_features(extrinsics: Tensor, has_pose: Tensor) -> Tensor:
    """``[B, S, 3, 4]`` camera-from-world and ``[B, S]`` flags -> ``[B, S, 8]``: each posed frame's pose relative to
    the scene's first posed frame (quaternion xyzw, translation over the mean distance of the posed centres from
    the reference's), and 1 on the reference. Frames without a pose get zeros (and are masked by the caller)."""
    B, S = has_pose.shape
    e = extrinsics.float()
    ref = has_pose.int().argmax(dim=1)  # the first posed frame (0 where none: then every flag is False anyway)
    e_ref = e[torch.arange(B), ref]  # [B, 3, 4]
    ref_h = torch.cat([e_ref, e_ref.new_tensor([0.0, 0.0, 0.0, 1.0]).expand(B, 1, 4)], dim=1)
    relative = e @ closed_form_inverse_se3(ref_h)[:, None]  # camera i from camera ref: [B, S, 3, 4]
    rotation, translation = relative[..., :3], relative[..., 3]
    centres = -(rotation.transpose(-1, -2) @ translation[..., None])[..., 0]  # in the reference camera's frame
    distance = centres.norm(dim=-1) * has_pose
    others = (has_pose.sum(dim=1) - 1).clamp_min(1)
    scale = (distance.sum(dim=1) / others).clamp_min(1e-6)  # [B]
    flag = torch.zeros(B, S, 1, device=e.device)
    flag[torch.arange(B), ref] = 1.0
    out = torch.cat([mat_to_quat(rotation), translation / scale[:, None, None], flag], dim=-1)
    return out * has_pose[..., None]
