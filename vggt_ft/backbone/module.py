"""``VGGTBackbone``: the VGGT a task fine-tunes, as one injectable module (config + weights + heads + policy).

Recipes build it with ``class_path: vggt_ft.backbone.VGGTBackbone`` and hand it to a task module. It owns a
:class:`~vggt_ft.backbone.model.VGGT` under ``.model`` with the reference's parameter names, so what it holds
exports back to a plain VGGT checkpoint (:meth:`reference_state_dict`).
"""

from __future__ import annotations

import functools
import hashlib
import os
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import torch
from torch import Tensor, nn

from .aggregator import GlobalBias
from .cache import FeatureCache, FeatureCacheConfig, check_cacheable, check_frozen, compute_context, tensors_digest
from .inputs import check_images
from .config import VGGTConfig
from .lora import LoRALinear
from .model import VGGT
from .token_merging import TokenMerging
from .trainable import LoRAConfig, Policy, TrainableSummary, frozen_children, set_trainable
from .weights import config_for_weights, load_into, read_state_dict, resolve_weights

BACKBONE_HEADS = ("camera", "depth", "point", "track", "track_features")
# What a command line or recipe writes for null (jsonargparse passes them on as strings): weights -> random init,
# config -> the weights' own architecture, tracker_weights -> none.
NULL_VALUES = ("", "none", "null", "~")
_HEAD_PREFIXES = ("camera_head.", "depth_head.", "point_head.", "track_head.")


class VGGTBackbone(nn.Module):
    """VGGT with a chosen set of heads, weights and trainable policy.

    Args:
        config: preset name (``vggt-1b``, ``small``, ``tiny``), a config file, a dict or a :class:`VGGTConfig`;
            ``None``: the architecture the weights came with (``<stem>.config.json`` beside them, as ``vggt-ft
            export`` and the shipped weights have it), else VGGT-1B. A config that differs from the weights'
            own is an error.
        weights: ``None`` (random init), weights the package ships (``tiny-synthetic``: the tiny VGGT trained on
            synthetic scenes, the embedded recipes' stand-in for VGGT-1B), a checkpoint file / folder, or a Hub
            id such as ``facebook/VGGT-1B``. The tensors of heads not built are ignored; anything else that
            does not fit is an error.
        heads: VGGT heads to build, among ``camera``, ``depth``, ``point``, ``track`` and ``track_features``
            (the track head's DPT feature extractor alone: dense features for a tracker of your own).
        trainable: policy for the aggregator (see :func:`~vggt_ft.backbone.trainable.set_trainable`): ``frozen``
            (the reference's fine-tuning default; the frozen aggregator is kept in eval mode), ``full``,
            ``last_k``, ``patterns`` (globs over the reference's parameter names, e.g. ``aggregator.global_blocks.2*``),
            ``lora``.
        train_heads: whether the VGGT heads built here train (the task's own heads always do).
        grad_checkpointing: recompute aggregator blocks and DPT frame chunks in backward (memory for compute).
        frames_chunk_size: frames per DPT chunk (``None``: all at once).
        cache: a :class:`~vggt_ft.backbone.cache.FeatureCacheConfig` (``dir``, ``dtype``, ``max_bytes``) or a
            folder: keep the frozen aggregator's outputs on disk, computed once per distinct input (see
            :mod:`vggt_ft.backbone.cache`). Refused unless the aggregator is frozen.
        eval_token_merging: a :class:`~vggt_ft.backbone.token_merging.TokenMerging` (FastVGGT's training-free
            merging in global attention, e.g. ``{ratio: 0.5}``) used while the module is in eval mode
            (validation, test, predict: long sequences); training always attends exactly. ``None``: exact
            everywhere. Refused with ``cache`` (cached features are the exact ones).
    """

    #: init args that name files and folders of the machine it runs on: a checkpoint's kept config never sets
    #: them (:mod:`vggt_ft.checkpoint_trust`); the command and recipe do.
    machine_hparams: tuple[str, ...] = ("weights", "cache")

    def __init__(self, config: str | dict | VGGTConfig | None = None, weights: str | None = None,
                 heads: Sequence[str] = ("camera", "depth", "point"), trainable: Policy = "frozen",
                 last_k: int = 0, patterns: list[str] | None = None, lora: LoRAConfig | None = None,
                 train_heads: bool = True, grad_checkpointing: bool = False,
                 frames_chunk_size: int | None = 8, cache: FeatureCacheConfig | None = None,
                 eval_token_merging: TokenMerging | None = None, verbose: bool = True) -> None:
        super().__init__()
        if eval_token_merging is not None and cache is not None:
            raise ValueError("backbone.eval_token_merging with backbone.cache: the cache holds the exact aggregator's "
                             "features, and merged ones would be stored beside them under the same inputs; drop one")
        self.eval_token_merging = eval_token_merging
        heads = list(heads)
        unknown = sorted(set(heads) - set(BACKBONE_HEADS))
        if unknown:
            raise ValueError(f"backbone heads {unknown} do not exist; choose from {list(BACKBONE_HEADS)}")
        self.heads = heads
        # `--...weights=null` reaches here as the string "None" (jsonargparse, for a `str | None` from the command
        # line): every spelling of "no weights" means random init, never a file of that name.
        self.weights = None if weights is None or str(weights).strip().lower() in NULL_VALUES else str(weights)
        if isinstance(config, str) and config.strip().lower() in NULL_VALUES:  # `--...config=null`, the same way
            config = None
        kwargs = dict(enable_camera="camera" in heads, enable_depth="depth" in heads,
                      enable_point="point" in heads,
                      enable_track="track" in heads or "track_features" in heads,
                      frames_chunk_size=frames_chunk_size)
        features_only = "track_features" in heads and "track" not in heads
        self.weights_path: Path | None = None if self.weights is None else resolve_weights(self.weights)
        config = config_for_weights(config, self.weights_path)
        with torch.device("meta" if self.weights_path is not None else "cpu"):
            self.model = VGGT(config, **kwargs)
        if features_only:
            self.model.track_head.tracker = None  # the feature extractor alone: a tracker of your own reads it
        if self.weights_path is not None:
            built = set(self.model.state_dict())
            # Tensors of heads (or the tracker) not built here are dropped; a missing or misshapen tensor fails.
            state_dict = {k: v for k, v in read_state_dict(self.weights_path).items()
                          if k in built or not k.startswith(_HEAD_PREFIXES)}
            load_into(self.model, state_dict, source=str(self.weights_path), assign=True)
        self.config: VGGTConfig = self.model.config

        # Heads first, so that a ``patterns`` policy may still pick head parameters and LoRA may freeze the
        # camera trunk's base weights.
        for name, child in self.model.named_children():
            if name != "aggregator":
                child.requires_grad_(train_heads)
        self.summary: TrainableSummary = set_trainable(self.model, trainable, last_k=last_k, patterns=patterns,
                                                       lora=lora)
        self.trainable_policy = trainable
        self.model.set_grad_checkpointing(grad_checkpointing)
        self.train(self.training)  # put the frozen modules in eval mode now; train() keeps them there
        self.frames_chunk_size = frames_chunk_size
        self.feature_cache: FeatureCache | None = None
        if cache is not None:
            check_cacheable(self, trainable)
            self.feature_cache = FeatureCache.from_config(cache)
        if verbose:
            from vggt_ft.console import describe_weights  # says a command's --ckpt_path, whose tensors replace these

            print(f"vggt-ft backbone: {self.trainable_count():,} of {self.parameter_count():,} parameters train "
                  f"(policy {trainable!r}, heads {heads}, weights {describe_weights(self.weights)})")

    # ------------------------------------------------------------------------------------------------
    def parameter_count(self) -> int:
        return sum(p.numel() for p in self.model.parameters())

    def trainable_count(self) -> int:
        return sum(p.numel() for p in self.model.parameters() if p.requires_grad)

    @property
    def frozen_modules(self) -> list[str]:
        """Top-level VGGT modules with no trainable parameter: kept in eval mode (no dropout, fixed stats)."""
        return frozen_children(self.model)

    def train(self, mode: bool = True) -> "VGGTBackbone":
        super().train(mode)
        for name in self.frozen_modules:
            getattr(self.model, name).eval()
        return self

    def _switch_token_merging(self) -> None:
        """Merging on in eval mode, off in train mode, decided per call: Lightning restores each module's mode
        after validation by setting ``training`` directly, without calling :meth:`train`. The module's own mode,
        not the aggregator's: a frozen aggregator is in eval mode while its task trains."""
        if self.eval_token_merging is not None:
            self.model.set_token_merging(None if self.training else self.eval_token_merging)

    # timm-style contract ----------------------------------------------------------------------------
    def set_grad_checkpointing(self, enable: bool = True) -> None:
        self.model.set_grad_checkpointing(enable)

    # entry points -----------------------------------------------------------------------------------
    @property
    def patch_size(self) -> int:
        return self.config.patch_size

    @property
    def token_dim(self) -> int:
        """Channels of an aggregated token: ``2 * embed_dim`` (frame ‖ global state)."""
        return 2 * self.config.embed_dim

    def forward(self, images: Tensor, query_points: Tensor | None = None, *, extra_layers: Iterable[int] = (),
                global_bias: GlobalBias | None = None, patch_offset: Tensor | None = None) -> dict:
        """VGGT's prediction dict for the heads built here (see :meth:`VGGT.forward`): cameras, depth, points,
        tracks. ``global_bias``: an additive bias on global attention (see
        :meth:`~vggt_ft.backbone.aggregator.Aggregator.forward_tokens`); ``patch_offset``: added to the patch
        tokens before the first block (the priors' adapters). Tasks that read VGGT's representations
        instead use :meth:`forward_features`. With a feature cache the aggregator's layers come from it."""
        self._switch_token_merging()
        if self.feature_cache is None:
            return self.model(images, query_points, extra_layers=extra_layers, global_bias=global_bias,
                              patch_offset=patch_offset)
        if global_bias is not None or patch_offset is not None:
            raise ValueError("feature cache: global_bias (the dynamic task's mask head) and patch_offset (the priors' "
                             "adapters) change the aggregator's outputs as their modules train, so they cannot be "
                             "cached; drop backbone.cache")
        images = check_images(images, self.patch_size)
        layers = self.model.layers_for(query_points is not None, extra_layers)
        tokens = self._cached(images, "tokens", layers,
                              lambda x: self.model.aggregator(x, layers=layers)[0])
        return self.model(images, query_points, extra_layers=extra_layers,
                          aggregated=(tokens, self.model.aggregator.patch_start_idx))

    @property
    def has_tracker(self) -> bool:
        """Whether VGGT's own iterative tracker was built (``heads`` includes ``track``)."""
        return self.model.track_head is not None and self.model.track_head.tracker is not None

    def embed_images(self, images: Tensor) -> Tensor:
        """``[B, S, 3, H, W]`` in [0, 1] -> patch tokens ``[B, S, (H/p)(W/p), C]``, before any attention: a task may
        replace some frames' tokens (NVS: Plücker-ray tokens of target views) and pass them to
        :meth:`forward_features`."""
        return self.model.aggregator.embed_images(images)

    def forward_features(self, images: Tensor | None = None, *, patch_tokens: Tensor | None = None,
                         grid_hw: tuple[int, int] | None = None, layers: Iterable[int] | None = None,
                         dense: bool = False) -> dict:
        """The one entry point for tasks that consume the backbone's representations (timm's contract).

        Args:
            images: ``[B, S, 3, H, W]`` in [0, 1] (sides multiples of the patch size); or
            patch_tokens: ``[B, S, N, C]`` from :meth:`embed_images` (some frames replaced), with
            grid_hw: their patch grid ``(H/p, W/p)``.
            layers: aggregated layers to return (``None``: all; with ``dense``, the DPT's layers are added).
            dense: also run the track head's DPT feature extractor (built with ``heads`` including
                ``track_features`` or ``track``); needs ``images``' size, so ``images`` or ``grid_hw``.

        Returns:
            ``{"tokens": {layer: [B, S, P, 2C]}, "patch_start_idx": int, "image_hw": (H, W)}`` (P = camera and
            register tokens, then patches), plus ``"dense": [B, S, C_track, H/2, W/2]`` with ``dense=True``.
        """
        if (images is None) == (patch_tokens is None):
            raise ValueError("forward_features takes images or patch_tokens (with grid_hw), not both or neither")
        if images is not None and (images.ndim != 5 or images.shape[2] != 3):
            raise ValueError(f"images must be [B, S, 3, H, W] in [0, 1], got {list(images.shape)}")
        if images is None and grid_hw is None:
            raise ValueError("forward_features(patch_tokens=...) needs grid_hw, the tokens' patch grid")
        if dense and self.model.track_head is None:
            raise ValueError("dense features need the backbone built with heads including 'track_features' or "
                             f"'track'; got heads {self.heads}")
        self._switch_token_merging()
        if self.feature_cache is not None:
            if images is None:
                raise ValueError("feature cache: forward_features(patch_tokens=...) gets tokens from the task (e.g. "
                                 "NVS ray tokens, which train), so its outputs cannot be cached; drop backbone.cache")
            return self._cached_features(images, layers, dense)
        return self._features(images, patch_tokens, grid_hw, layers, dense)

    def _features(self, images: Tensor | None, patch_tokens: Tensor | None, grid_hw: tuple[int, int] | None,
                  layers: Iterable[int] | None, dense: bool) -> dict:
        """:meth:`forward_features` computed (arguments checked there)."""
        p = self.patch_size
        if images is not None:
            H, W = images.shape[-2:]
            patch_tokens, grid_hw = self.embed_images(images), (H // p, W // p)
        image_hw = (grid_hw[0] * p, grid_hw[1] * p)
        wanted = None if layers is None else set(layers)
        if dense and wanted is not None:
            wanted |= set(self.config.dense_head.intermediate_layer_idx)
        tokens, patch_start_idx = self.model.aggregator.forward_tokens(patch_tokens, tuple(grid_hw),
                                                                       layers=None if wanted is None else sorted(wanted))
        out = {"tokens": tokens, "patch_start_idx": patch_start_idx, "image_hw": image_hw}
        if dense:
            out["dense"] = self.model.track_head.feature_extractor(tokens, image_hw, patch_start_idx)
        return out

    # feature cache ----------------------------------------------------------------------------------
    def _cached(self, images: Tensor, kind: str, layers: Iterable[int],
                compute: Callable[[Tensor], dict]) -> dict:
        """``{layer: [B, S, P, 2C]}`` (``kind="tokens"``), plus ``"dense"`` for ``kind="dense"`` (the frozen DPT
        feature extractor's output), for ``images``: from the cache, or ``compute(images[missed])``."""
        check_frozen(self.model.aggregator)  # again per call: a policy may have been changed after building
        layers = sorted(set(layers))
        bad = [i for i in layers if not 0 <= i < self.config.depth]
        if bad:
            raise ValueError(f"aggregated layers {bad} do not exist; valid indices are 0..{self.config.depth - 1}")
        modules = [self.model.aggregator] + ([self.model.track_head.feature_extractor] if kind == "dense" else [])
        spec = {"kind": kind, "layers": layers, "config": self.config.to_dict(),
                "weights": [tensors_digest(m) for m in modules], "compute": compute_context(images.device)}
        if kind == "dense":
            spec["frames_chunk_size"] = self.frames_chunk_size
        names = [f"tokens.{i}" for i in layers] + (["dense"] if kind == "dense" else [])

        def run(x: Tensor) -> dict[str, Tensor]:
            out = compute(x)
            return {**{f"tokens.{i}": out[i] for i in layers}, **({"dense": out["dense"]} if kind == "dense" else {})}

        got = self.feature_cache.fetch(spec, images, names, run)
        out = {i: got[f"tokens.{i}"] for i in layers}
        if kind == "dense":
            out["dense"] = got["dense"]
        return out

    def _cached_features(self, images: Tensor, layers: Iterable[int] | None, dense: bool) -> dict:
        """:meth:`forward_features` through the cache. When the DPT feature extractor is frozen too, its output
        is what is cached, and ``tokens`` then holds only the ``layers`` asked for (not the DPT's own)."""
        H, W = images.shape[-2:]
        p = self.patch_size
        psi = self.model.aggregator.patch_start_idx
        image_hw = (H // p * p, W // p * p)
        requested = list(range(self.config.depth)) if layers is None else sorted(set(layers))
        extractor = self.model.track_head.feature_extractor if dense else None
        if dense and not any(q.requires_grad for q in extractor.parameters()):
            def compute(x: Tensor) -> dict:
                out = self._features(x, None, None, requested, dense=True)
                return {**{i: out["tokens"][i] for i in requested}, "dense": out["dense"]}

            got = self._cached(images, "dense", requested, compute)
            dense_out = got.pop("dense")
            return {"tokens": got, "patch_start_idx": psi, "image_hw": image_hw, "dense": dense_out}
        wanted = sorted(set(requested) | (set(self.config.dense_head.intermediate_layer_idx) if dense else set()))
        tokens = self._cached(images, "tokens", wanted,
                              lambda x: self._features(x, None, None, wanted, dense=False)["tokens"])
        out = {"tokens": tokens, "patch_start_idx": psi, "image_hw": image_hw}
        if dense:
            out["dense"] = extractor(tokens, image_hw, psi)
        return out

    # export -----------------------------------------------------------------------------------------
    def reference_state_dict(self) -> dict[str, Tensor]:
        """This VGGT's tensors under the reference's names, LoRA adapters merged (the module is not changed)."""
        out: dict[str, Tensor] = {}
        lora_prefixes = []
        for name, module in self.model.named_modules():
            if isinstance(module, LoRALinear):
                merged = module.merged()
                out[f"{name}.weight"] = merged.weight.detach().clone()
                if merged.bias is not None:
                    out[f"{name}.bias"] = merged.bias.detach().clone()
                lora_prefixes.append(f"{name}.")
        for key, value in self.model.state_dict().items():
            if lora_prefixes and key.startswith(tuple(lora_prefixes)):
                continue
            out[key] = value.detach().clone()
        return out

    def weights_fingerprint(self) -> dict | None:
        """What identifies the weights file the frozen tensors come from (path, size, SHA-256), or ``None``.

        The hash reads the whole file once per process (seconds for VGGT-1B's 5 GB): a size alone cannot tell two
        checkpoints of the same architecture apart.
        """
        if self.weights_path is None:
            return None
        return {"source": self.weights, "path": str(self.weights_path), "bytes": os.path.getsize(self.weights_path),
                "sha256": file_sha256(self.weights_path)}


@functools.lru_cache(maxsize=8)
def _sha256(path: str, size: int, mtime_ns: int) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 24), b""):
            digest.update(block)
    return digest.hexdigest()


def file_sha256(path: str | Path) -> str:
    """SHA-256 of a file's bytes, memoised per (path, size, mtime)."""
    stat = os.stat(path)
    return _sha256(str(path), stat.st_size, stat.st_mtime_ns)
