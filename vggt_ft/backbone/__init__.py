"""The VGGT backbone, checkpoint-compatible with ``facebook/VGGT-1B``.

Tensor conventions (every module of vggt-ft follows them):

- images: ``[B, S, 3, H, W]`` float in [0, 1], RGB; ``S`` frames per scene, frame 0 is the reference
  frame; ``H`` and ``W`` multiples of the patch size (14).
- pixels: ``(x, y)``, x to the right, y down, integer values at pixel centres' indices
  (pixel (0, 0) is the top-left pixel), as the reference's depth unprojection uses.
- cameras: extrinsics ``[..., 3, 4]`` OpenCV camera-from-world ``[R | t]`` (x right, y down, z forward);
  intrinsics ``[..., 3, 3]`` in pixels. Predicted cameras live in frame 0's camera coordinates.
- pose encoding: ``[..., 9]`` = translation (3), quaternion xyzw (scalar last) (4), FoV (h, w) in radians.
- depth: ``[B, S, H, W, 1]`` z-depth (the fisheye task reads the same channel as range, the distance along the
  pixel's ray; camera models and ray conventions are in :mod:`vggt_ft.cameras`); point maps ``[B, S, H, W, 3]``
  in world (frame-0) coordinates; confidences ``[B, S, H, W]`` (> 1 for ``1 + exp``).
- tokens: aggregated layer ``l`` is ``[B, S, P, 2C]`` (frame-attention state ‖ global-attention state),
  ``P = 1 camera token + R register tokens + (H/14)(W/14) patch tokens``; patch tokens start at
  ``patch_start_idx = 1 + R`` and are row-major over the patch grid.
- tracks: ``[B, S, N, 2]`` pixels; visibility / confidence ``[B, S, N]`` probabilities.

What downstream code consumes:

- Tasks: ``VGGTBackbone.forward_features(images | patch_tokens=..., grid_hw=..., layers=..., dense=...)`` ->
  ``{"tokens": {layer: [B, S, P, 2C]}, "patch_start_idx", "image_hw"[, "dense": [B, S, C, H/2, W/2]]}``, with
  ``VGGTBackbone.embed_images`` for tasks that replace some frames' patch tokens; ``VGGTBackbone(images)`` for
  VGGT's own predictions. The three built-in tasks use only these.
- ``VGGT(config)(images, query_points)``: the reference's prediction dict.
- ``model.aggregator(images, layers=[...])`` -> ``({layer: tokens}, patch_start_idx)``; camera tokens are
  ``tokens[..., 0, :]``; ``model.required_layers()`` names the layers the enabled heads read.
- ``model.aggregator.embed_images`` + ``forward_tokens``: replace some frames' patch tokens with your own.
- ``VGGTBackbone(images, global_bias=fn)``: ``fn(global block, tokens [B, S, P, C]) -> [B, S, P] or None``, an
  additive bias on the attention every query pays each token in that global block (the dynamic task's mask head).
- ``model.set_token_merging(TokenMerging(ratio=...))``: FastVGGT's training-free token merging in global attention
  for long sequences (inference only; exact attention is the default).
- ``DPTHead(..., feature_only=True)``: dense feature maps ``[B, S, C, H/r, W/r]`` from chosen layers.
"""

from .aggregator import Aggregator
from .config import VGGTConfig, available_presets
from vggt_ft.cameras import (
    depth_to_world_points,
    extri_intri_to_pose_encoding,
    pose_encoding_to_extri_intri,
)
from .images import PixelMap, load_and_preprocess_images
from .model import VGGT
from .module import VGGTBackbone
from .token_merging import TokenMerging
from .weights import CheckpointMismatchError, load_into, read_state_dict, resolve_weights

__all__ = [
    "VGGT", "VGGTBackbone", "VGGTConfig", "Aggregator", "available_presets", "CheckpointMismatchError", "load_into",
    "read_state_dict", "resolve_weights", "PixelMap", "load_and_preprocess_images", "extri_intri_to_pose_encoding",
    "pose_encoding_to_extri_intri", "depth_to_world_points", "TokenMerging",
]
