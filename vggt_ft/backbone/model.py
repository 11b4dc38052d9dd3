"""VGGT: aggregator + camera, depth, point and track heads, checkpoint-compatible with ``facebook/VGGT-1B``."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import torch
from torch import Tensor, nn

from .aggregator import Aggregator, GlobalBias
from .config import VGGTConfig
from .heads.camera import CameraHead
from .heads.dpt import DPTHead
from .heads.track import TrackHead
from .layers import Block
from .inputs import check_images, check_query_points
from .token_merging import TokenMerging
from .weights import config_for_weights, load_into, read_state_dict, resolve_weights

HEADS = ("camera", "depth", "point", "track")


class VGGT(nn.Module):
    """Visual Geometry Grounded Transformer (Wang et al., CVPR 2025).

    ``forward(images [B, S, 3, H, W] or [S, 3, H, W] in [0, 1], query_points [B, N, 2] pixels of frame 0)``
    returns the reference's keys (see :meth:`forward`). Heads can be left out with ``enable_*=False``; the
    aggregator then keeps only the layers the remaining heads read.
    """

    def __init__(self, config: VGGTConfig | dict | str | Path | None = None, *, enable_camera: bool = True,
                 enable_depth: bool = True, enable_point: bool = True, enable_track: bool = True,
                 frames_chunk_size: int | None = 8) -> None:
        super().__init__()
        self.config = c = VGGTConfig.resolve(config)
        dim = 2 * c.embed_dim
        dense = dict(patch_size=c.patch_size, features=c.dense_head.features, out_channels=c.dense_head.out_channels,
                     intermediate_layer_idx=c.dense_head.intermediate_layer_idx, frames_chunk_size=frames_chunk_size)
        self.aggregator = Aggregator(c)
        self.camera_head = CameraHead(dim, c.camera_head) if enable_camera else None
        self.point_head = DPTHead(dim, output_dim=4, activation="inv_log", conf_activation="expp1", **dense) if enable_point else None
        self.depth_head = DPTHead(dim, output_dim=2, activation="exp", conf_activation="expp1", **dense) if enable_depth else None
        self.track_head = TrackHead(dim, c.patch_size, c.track_head, c.dense_head.out_channels,
                                    c.dense_head.intermediate_layer_idx, frames_chunk_size) if enable_track else None

    # ------------------------------------------------------------------------------------------------
    # timm-style contract
    def set_grad_checkpointing(self, enable: bool = True) -> None:
        """Recompute in backward what is kept for it otherwise: each aggregator block, each DPT head's frame chunk
        (the heads' full-resolution maps, which outgrow the heads' gradients from a few frames on)."""
        self.aggregator.set_grad_checkpointing(enable)
        for head in self._dpt_heads():
            head.grad_checkpointing = enable

    def no_weight_decay(self) -> set[str]:
        names = {f"aggregator.{n}" for n in self.aggregator.no_weight_decay()}
        if self.camera_head is not None:
            names |= {f"camera_head.{n}" for n in self.camera_head.no_weight_decay()}
        if self.track_head is not None:
            names.add("track_head.tracker.query_ref_token")
            names.add("track_head.tracker.updateformer.virual_tracks")
        return names

    def compile_blocks(self, **compile_kwargs) -> "VGGT":
        """``torch.compile`` every transformer block in place (DINOv2, frame, global, camera trunk), returning self.

        Regional compilation: blocks of one kind share one compiled graph per token layout (parameters are graph
        inputs), so the first forward at a new shape compiles for seconds, not minutes. It fuses the norms,
        residuals, RoPE and GELU around the matmuls; ``benchmarks/backbone_vs_reference.py --compile`` measures it.
        Needs a C++ compiler on the CPU (Inductor). Off by default.
        """
        for module in self.modules():
            if isinstance(module, Block):
                module.compile(**compile_kwargs)
        return self

    def set_frames_chunk_size(self, size: int | None) -> None:
        """Frames per DPT chunk (``None``: all at once); bounds head memory in the number of frames."""
        for head in self._dpt_heads():
            head.frames_chunk_size = size

    def set_token_merging(self, merging: TokenMerging | None) -> None:
        """Merge similar tokens in global attention (FastVGGT; :class:`~vggt_ft.backbone.token_merging.TokenMerging`),
        or ``None``: exact attention (the default). Inference only: a forward with autograd on raises."""
        self.aggregator.set_token_merging(merging)

    def _dpt_heads(self) -> list[DPTHead]:
        """The DPT heads built: depth, point, and the track head's feature extractor."""
        heads = (self.depth_head, self.point_head, self.track_head and self.track_head.feature_extractor)
        return [head for head in heads if head is not None]

    def required_layers(self, with_track: bool = True) -> list[int]:
        """Aggregated layers the enabled heads read (the camera head reads the last one)."""
        layers: set[int] = set()
        if self.camera_head is not None:
            layers.add(self.config.num_layers - 1)
        if self.depth_head is not None or self.point_head is not None or (with_track and self.track_head is not None):
            layers |= set(self.config.dense_head.intermediate_layer_idx)
        return sorted(layers)

    def layers_for(self, with_queries: bool, extra_layers: Iterable[int] = ()) -> list[int]:
        """Aggregated layers :meth:`forward` computes: the heads' (the tracker's only with queries) and ``extra``."""
        return sorted(set(self.required_layers(with_track=with_queries)) | set(extra_layers))

    # ------------------------------------------------------------------------------------------------
    def forward(self, images: Tensor, query_points: Tensor | None = None, *,
                extra_layers: Iterable[int] = (), global_bias: GlobalBias | None = None,
                aggregated: tuple[dict[int, Tensor], int] | None = None, patch_offset: Tensor | None = None) -> dict:
        """Predict cameras, depth, points and (with queries) tracks.

        Returns a dict with
        ``pose_enc`` [B, S, 9] (last iteration) and ``pose_enc_list`` (every iteration): translation,
        quaternion xyzw and FoV (h, w) of OpenCV camera-from-world cameras in frame 0's coordinates;
        ``depth`` [B, S, H, W, 1], ``depth_conf`` [B, S, H, W]; ``world_points`` [B, S, H, W, 3],
        ``world_points_conf`` [B, S, H, W]; with ``query_points``: ``track`` [B, S, N, 2] pixels (x, y),
        ``vis`` and ``conf`` [B, S, N] in (0, 1), ``track_list`` (every iteration, for training);
        ``aggregated_tokens`` {layer: [B, S, P, 2C]} when
        ``extra_layers`` asks for layers; and in eval mode ``images`` (the input), as the reference does.
        ``global_bias``: a bias on global attention, see :meth:`Aggregator.forward_tokens` (``None``: VGGT's own).
        ``aggregated``: the aggregator's ``(tokens, patch_start_idx)`` for these images, computed elsewhere (the
        feature cache): the heads run on them and the aggregator does not; they must hold :meth:`layers_for`'s layers.
        ``patch_offset``: added to the patch tokens before the first block (:meth:`Aggregator.forward`).
        """
        images = check_images(images, self.config.patch_size)
        if query_points is not None:
            if query_points.dim() == 2:
                query_points = query_points[None]
            check_query_points(query_points, images)
        H, W = images.shape[-2:]
        extra = sorted(set(extra_layers))
        layers = self.layers_for(query_points is not None, extra)
        if aggregated is None:
            tokens, patch_start_idx = self.aggregator(images, layers=layers, global_bias=global_bias,
                                                      patch_offset=patch_offset)
        else:
            if global_bias is not None or patch_offset is not None:
                raise ValueError("VGGT.forward: global_bias and patch_offset change the aggregator, which `aggregated` "
                                 "replaces")
            tokens, patch_start_idx = aggregated
            missing = sorted(set(layers) - set(tokens))
            if missing:
                raise ValueError(f"VGGT.forward: `aggregated` lacks layers {missing} that the heads read")

        out: dict = {}
        # Like the reference, the camera and dense heads run in float32 even under autocast.
        with torch.autocast(device_type=images.device.type, enabled=False):
            fp32 = {k: v.float() for k, v in tokens.items()}
            if self.camera_head is not None:
                pose_enc_list = self.camera_head(fp32[self.config.num_layers - 1])
                out["pose_enc"] = pose_enc_list[-1]
                out["pose_enc_list"] = pose_enc_list
            if self.depth_head is not None:
                out["depth"], out["depth_conf"] = self.depth_head(fp32, (H, W), patch_start_idx)
            if self.point_head is not None:
                out["world_points"], out["world_points_conf"] = self.point_head(fp32, (H, W), patch_start_idx)
        if self.track_head is not None and query_points is not None:
            # Under autocast the tracker runs in it (as the reference); else in its weights' dtype.
            track_in = tokens if torch.is_autocast_enabled(images.device.type) else fp32
            track_list, out["vis"], out["conf"] = self.track_head(track_in, (H, W), patch_start_idx, query_points)
            out["track"] = track_list[-1]
            out["track_list"] = track_list
        if extra:
            out["aggregated_tokens"] = {i: tokens[i] for i in extra}
        if not self.training:
            out["images"] = images
        return out

    # ------------------------------------------------------------------------------------------------
    @classmethod
    def from_pretrained(cls, source: str | Path, config: VGGTConfig | dict | str | Path | None = None,
                        *, dtype: torch.dtype = torch.float32, device: str | torch.device = "cpu",
                        **kwargs) -> "VGGT":
        """Build ``config`` and load weights from a local file / folder, weights the package ships
        (``tiny-synthetic``) or a Hub repo id. ``config=None``: the architecture file beside the weights
        (``<stem>.config.json``), else VGGT-1B.

        The model is built on the meta device and the checkpoint tensors are assigned, so a 5 GB checkpoint is
        never held twice nor randomly initialised first. ``dtype`` is the aggregator's (0.9 B of VGGT-1B's 1.26 B
        parameters): ``torch.bfloat16`` halves its 3.6 GB for inference, which then runs in bfloat16 without
        autocast; the heads stay float32, where the reference computes them. Heads switched off with
        ``enable_*=False`` have their checkpoint tensors dropped; any other mismatch is an error.
        """
        path = resolve_weights(source)
        config = config_for_weights(config, path)
        state_dict = read_state_dict(path)
        with torch.device("meta"):
            model = cls(config, **kwargs)
            model.aggregator.to(dtype)  # each checkpoint tensor is cast to its parameter's dtype as it is assigned
        disabled = tuple(f"{h}_head." for h in HEADS if getattr(model, f"{h}_head") is None)
        if disabled:
            state_dict = {k: v for k, v in state_dict.items() if not k.startswith(disabled)}
        load_into(model, state_dict, source=str(path), assign=True, device=device)
        return model
