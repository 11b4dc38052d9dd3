"""VGGT's tracking features as CoTracker2's ``fnet``: a whole clip in, ``[B, T, 128, H/4, W/4]`` feature maps out.

The paper (Sec. "Dynamic Point Tracking", Table 8) swaps CoTracker2's per-frame CNN for VGGT: the aggregator
attends over all frames of the clip, and the track head's DPT feature extractor turns its tokens into dense
features that enter the rest of CoTracker2 unchanged. :class:`VGGTTrackingFeatures` does that for a clip
``[B, T, 3, H, W]`` in [0, 1]:

1. **Resolution.** VGGT needs sides that are multiples of its patch size (14); CoTracker2 works at
   ``model_resolution`` (384x512 for the release, sides multiples of its stride 4). The clip is resized
   (bilinear, antialiased) to ``vggt_size`` (default: each side rounded to the nearest multiple of 14, so
   384x512 -> 378x518), run through VGGT, and the features are resized to exactly ``(H // stride, W // stride)``
   of the input clip.
2. **Stride and channels.** The DPT feature extractor gives ``track_head.features`` channels (128 for VGGT-1B) at
   half the VGGT resolution; CoTracker2 wants ``latent_dim`` (128) at ``1 / stride`` (1/4). The adapter resamples
   the features to the output grid (bilinear, antialiased: an average over each output cell, not a 2x decimation
   that would alias) and applies a 1x1 convolution to ``latent_dim``. When the channels already agree, the 1x1
   convolution starts as the identity, so pretrained VGGT features reach the tracker unchanged at step 0.
   ``normalize=True`` standardises each channel over each frame first (instance norm, no affine: the 1x1
   convolution is the affine). CoTracker2 correlates features by dot products next to position and time
   embeddings of size ~1, so features that hardly vary over a frame give it no signal to learn from; an
   untrained VGGT's do (a per-channel spread of ~0.01 over a frame for the tiny preset).
3. **Long clips.** ``max_frames_per_chunk`` bounds the frames one aggregator pass sees (global attention is
   quadratic in frames x patches). Chunk 0 holds frames ``0 .. m-1``; every later chunk is frame 0 followed by the
   next ``m - 1`` frames, and frame 0's output is used from chunk 0 only. Frame 0 is repeated because VGGT treats
   the first frame of its input as the reference (its camera token and coordinate frame): frame 0 is shared so
   that every chunk has the same reference frame (queries may be on any frame; in TAP-Vid's "first" mode each
   track is queried at its own first visible frame, not at frame 0). With one chunk holding the whole clip the
   result is exactly the unchunked one.

The backbone is a :class:`~vggt_ft.backbone.module.VGGTBackbone` (built with ``heads`` including
``track_features``), so its trainable policies apply: ``full`` (what the paper does), ``frozen`` (aggregator fixed,
the DPT head and the adapter train) or ``lora``.

For the official CoTracker code, whose ``fnet`` maps ``[B*T, 3, H, W]`` in [-1, 1] to ``[B*T, 128, H/4, W/4]``,
wrap this module in :class:`CoTrackerFnetAdapter`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vggt_ft.backbone.module import VGGTBackbone

__all__ = ["CoTrackerFnetAdapter", "VGGTTrackingFeatures", "chunk_frame_indices", "round_to_multiple"]

_NORM_EPS = 1e-8  # variance floor of ``normalize`` (a std of 1e-4)


def round_to_multiple(size: tuple[int, int], multiple: int) -> tuple[int, int]:
    """``(H, W)`` with each side rounded to the nearest positive multiple of ``multiple``."""
    return tuple(max(multiple, int(round(s / multiple)) * multiple) for s in size)  # type: ignore[return-value]


def chunk_frame_indices(num_frames: int, max_frames: int | None) -> list[list[int]]:
    """Frame indices of every aggregator pass: ``[0 .. m-1]``, then ``[0] + the next m - 1 frames``, ...

    ``max_frames=None`` (or ``>= num_frames``) gives one chunk with every frame.
    """
    if num_frames < 1:
        raise ValueError(f"num_frames: expected at least 1 frame, got {num_frames}")
    if max_frames is None or max_frames >= num_frames:
        return [list(range(num_frames))]
    if max_frames < 2:
        raise ValueError(f"max_frames_per_chunk: expected >= 2 (frame 0 plus at least one new frame), got {max_frames}")
    chunks = [list(range(max_frames))]
    for start in range(max_frames, num_frames, max_frames - 1):
        chunks.append([0] + list(range(start, min(start + max_frames - 1, num_frames))))
    return chunks


class VGGTTrackingFeatures(nn.Module):
    """Clip ``[B, T, 3, H, W]`` in [0, 1] -> CoTracker ``fmaps`` ``[B, T, latent_dim, H // stride, W // stride]``.

    Args:
        backbone: a :class:`VGGTBackbone` with the track head's feature extractor (``heads: [track_features]``).
        latent_dim: output channels (CoTracker2's ``latent_dim``, 128).
        stride: output stride in pixels of the input clip (CoTracker2's ``stride``, 4).
        vggt_size: ``(H, W)`` the clip is resized to for VGGT, multiples of the patch size; ``None``: the input
            size with each side rounded to the nearest multiple (384x512 -> 378x518).
        max_frames_per_chunk: frames per aggregator pass, frame 0 shared by all passes (``None``: the whole clip).
        normalize: standardise each DPT channel over each frame before the 1x1 convolution (see above).
        register_backbone: hold ``backbone`` as a submodule. A task that already registers the backbone (under
            ``backbone.``, the prefix slim checkpoints and parameter groups key on) passes ``False`` so that its
            state dict has one copy; the module then follows the task's device and mode through that copy.
    """

    def __init__(self, backbone: VGGTBackbone, latent_dim: int = 128, stride: int = 4,
                 vggt_size: tuple[int, int] | None = None, max_frames_per_chunk: int | None = None,
                 normalize: bool = False, register_backbone: bool = True) -> None:
        super().__init__()
        if backbone.model.track_head is None:
            raise ValueError("backbone: build it with heads including 'track_features' (the DPT feature extractor "
                             f"of VGGT's track head); got heads {backbone.heads}")
        if stride < 1 or latent_dim < 1:
            raise ValueError(f"stride and latent_dim must be >= 1, got stride={stride}, latent_dim={latent_dim}")
        patch = backbone.patch_size
        if vggt_size is not None:
            vggt_size = (int(vggt_size[0]), int(vggt_size[1]))
            if vggt_size[0] % patch or vggt_size[1] % patch or min(vggt_size) <= 0:
                raise ValueError(f"vggt_size: expected (H, W) positive multiples of the patch size {patch}, got "
                                 f"{vggt_size}")
        if max_frames_per_chunk is not None and max_frames_per_chunk < 2:
            raise ValueError(f"max_frames_per_chunk: expected >= 2 or None, got {max_frames_per_chunk}")
        if register_backbone:
            self.backbone = backbone
        else:
            # A tuple hides the module from nn.Module's registry: no second copy in state_dict / parameters().
            self._backbone_ref = (backbone,)
        self.latent_dim, self.stride = int(latent_dim), int(stride)
        self.vggt_size = vggt_size
        self.max_frames_per_chunk = max_frames_per_chunk
        self.normalize = bool(normalize)
        self.feature_dim = int(backbone.config.track_head.features)
        self.proj = nn.Conv2d(self.feature_dim, self.latent_dim, kernel_size=1)
        if self.feature_dim == self.latent_dim:
            with torch.no_grad():
                self.proj.weight.copy_(torch.eye(self.latent_dim)[:, :, None, None])
                self.proj.bias.zero_()

    @property
    def vggt(self) -> VGGTBackbone:
        return self.backbone if "backbone" in self._modules else self._backbone_ref[0]

    def output_size(self, image_hw: tuple[int, int]) -> tuple[int, int]:
        """``(H // stride, W // stride)`` of an input clip of ``image_hw`` pixels (CoTracker's feature grid)."""
        return image_hw[0] // self.stride, image_hw[1] // self.stride

    def vggt_input_size(self, image_hw: tuple[int, int]) -> tuple[int, int]:
        """``(H, W)`` the clip is resized to before VGGT."""
        return self.vggt_size or round_to_multiple(image_hw, self.vggt.patch_size)

    def _adapt(self, feats: Tensor, out_hw: tuple[int, int]) -> Tensor:
        """``[N, C_vggt, h, w]`` DPT features -> ``[N, latent_dim, *out_hw]``: resample, [standardise], 1x1 conv."""
        if tuple(feats.shape[-2:]) != out_hw:
            shrink = feats.shape[-2] > out_hw[0] or feats.shape[-1] > out_hw[1]
            feats = F.interpolate(feats, size=out_hw, mode="bilinear", align_corners=False, antialias=shrink)
        if self.normalize:
            # eps far below the default 1e-5: an untrained VGGT's channels vary by ~0.005-0.01 over a frame, and
            # eps = 1e-5 would shrink those to 0.7-0.95 of unit variance instead of standardising them.
            feats = F.instance_norm(feats, eps=_NORM_EPS)
        return self.proj(feats)

    def forward(self, video: Tensor) -> Tensor:
        """``video`` ``[B, T, 3, H, W]`` in [0, 1] -> ``[B, T, latent_dim, H // stride, W // stride]``."""
        if video.ndim != 5 or video.shape[2] != 3:
            raise ValueError(f"video: expected [B, T, 3, H, W] in [0, 1], got shape {tuple(video.shape)}")
        B, T, _, H, W = video.shape
        out_hw = self.output_size((H, W))
        if min(out_hw) < 1:
            raise ValueError(f"video: frames of {H}x{W} are smaller than the stride {self.stride}")
        size = self.vggt_input_size((H, W))
        if (H, W) != size:
            video = F.interpolate(video.flatten(0, 1), size=size, mode="bilinear", align_corners=False,
                                  antialias=H > size[0] or W > size[1]).unflatten(0, (B, T))
        backbone = self.vggt
        parts = []
        for k, idx in enumerate(chunk_frame_indices(T, self.max_frames_per_chunk)):
            clip = video if len(idx) == T else video[:, idx]
            # Only the DPT's layers: the aggregator keeps no other.
            feats = backbone.forward_features(clip, layers=(), dense=True)["dense"]  # [B, n, C_vggt, h/2, w/2]
            if k > 0:
                feats = feats[:, 1:]  # the shared reference frame: its features come from chunk 0
            n = feats.shape[1]
            parts.append(self._adapt(feats.flatten(0, 1), out_hw).unflatten(0, (B, n)))
        return parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)


class CoTrackerFnetAdapter(nn.Module):
    """:class:`VGGTTrackingFeatures` with the official CoTracker ``fnet`` calling convention.

    ``forward(x)``: ``[N, 3, H, W]`` in [-1, 1] (CoTracker's ``2 * video / 255 - 1``) -> ``[N, 128, H/4, W/4]``.

    CoTracker2 (``cotracker2v1_release``, offline mode) calls ``fnet`` once on all frames of the padded batch,
    flattened batch-major (``video.reshape(-1, C, H, W)``), so the adapter can give VGGT the whole clip back: it
    splits the ``N`` frames into ``num_clips`` clips of ``N / num_clips`` frames (the batch size B; 1 for the
    predictor on one video), or into clips of ``clip_len`` frames when that is known instead. Each clip is seen
    by VGGT as a whole. In CoTracker's online mode every call holds one window (``window_len`` frames per clip),
    so VGGT sees only that window: the whole-clip context the paper relies on is lost (as it is for any per-frame
    call), and features of different windows have different reference frames.

    Args:
        features: the :class:`VGGTTrackingFeatures` (its ``latent_dim`` / ``stride`` must be CoTracker's).
        num_clips: clips in every call (CoTracker's B); ignored when ``clip_len`` is given.
        clip_len: frames per clip (CoTracker's padded T), when known.
    """

    def __init__(self, features: VGGTTrackingFeatures, num_clips: int = 1, clip_len: int | None = None) -> None:
        super().__init__()
        if num_clips < 1 or (clip_len is not None and clip_len < 1):
            raise ValueError(f"num_clips and clip_len must be >= 1, got num_clips={num_clips}, clip_len={clip_len}")
        self.features = features
        self.num_clips, self.clip_len = int(num_clips), clip_len

    def forward(self, frames: Tensor) -> Tensor:
        """``frames`` ``[N, 3, H, W]`` in [-1, 1] -> ``[N, latent_dim, H // stride, W // stride]``."""
        if frames.ndim != 4 or frames.shape[1] != 3:
            raise ValueError(f"frames: expected [B*T, 3, H, W] in [-1, 1], got shape {tuple(frames.shape)}")
        N = frames.shape[0]
        per_clip = self.clip_len if self.clip_len is not None else N // self.num_clips
        if per_clip < 1 or N % per_clip:
            which = f"clip_len={self.clip_len}" if self.clip_len is not None else f"num_clips={self.num_clips}"
            raise ValueError(f"frames: {N} frames do not split into whole clips with {which}")
        video = ((frames + 1) / 2).reshape(N // per_clip, per_clip, *frames.shape[1:])
        return self.features(video).flatten(0, 1)
