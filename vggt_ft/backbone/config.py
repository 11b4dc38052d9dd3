"""VGGT architecture configuration.

The field names are those of the reference config schema (``shared/reference/README.md``): a config file
written by the reference tooling loads here as it is, and every field it lacks takes the VGGT-1B value.
Unknown fields are errors, so a typo in a recipe never silently falls back to a default. A file that is not UTF-8,
not valid JSON / YAML or holds an impossible value (a size or head count below one, a non-finite float) is an
:class:`~vggt_ft.errors.InputError` of one line naming the file (and the line or field).
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from vggt_ft.errors import InputError, first_line
from vggt_ft.io import read_utf8

# Package data (vggt_ft/configs links to the top-level configs/ in a checkout): found from any folder.
PRESETS_DIR = Path(__file__).resolve().parents[1] / "configs" / "backbone"


@dataclass
class PatchEmbedConfig:
    """The per-frame patch embedding: a DINOv2 ViT (cls + register tokens) or a plain patch conv."""

    kind: Literal["dinov2", "conv"] = "dinov2"
    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    init_values: float = 1.0
    interpolate_antialias: bool = True
    interpolate_offset: float = 0.0


@dataclass
class CameraHeadConfig:
    """The camera trunk over the last layer's camera tokens (4 refinement iterations)."""

    trunk_depth: int = 4
    num_heads: int = 16
    mlp_ratio: float = 4
    init_values: float = 0.01


@dataclass
class DenseHeadConfig:
    """DPT heads: fusion width, per-level projection widths and the aggregated layers they read."""

    features: int = 256
    out_channels: list[int] = field(default_factory=lambda: [256, 512, 1024, 1024])
    intermediate_layer_idx: list[int] = field(default_factory=lambda: [4, 11, 17, 23])


@dataclass
class TrackHeadConfig:
    """The track head: DPT feature channels and the iterative tracker's correlation / width settings."""

    features: int = 128
    iters: int = 4
    stride: int = 2
    corr_levels: int = 7
    corr_radius: int = 4
    hidden_size: int = 384


@dataclass
class VGGTConfig:
    """The whole architecture; defaults are VGGT-1B (``facebook/VGGT-1B``)."""

    img_size: int = 518
    patch_size: int = 14
    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    qk_norm: bool = True
    rope_freq: float = 100
    init_values: float = 0.01
    aa_order: list[str] = field(default_factory=lambda: ["frame", "global"])
    aa_block_size: int = 1
    patch_embed: PatchEmbedConfig = field(default_factory=PatchEmbedConfig)
    camera_head: CameraHeadConfig = field(default_factory=CameraHeadConfig)
    dense_head: DenseHeadConfig = field(default_factory=DenseHeadConfig)
    track_head: TrackHeadConfig = field(default_factory=TrackHeadConfig)

    def __post_init__(self) -> None:
        self.validate()

    # ----------------------------------------------------------------------------------------------
    # construction
    @classmethod
    def from_dict(cls, data: dict[str, Any], *, source: str = "config") -> "VGGTConfig":
        """Build from a (possibly nested) dict; unknown keys and wrong types raise ``InputError`` (a ``ValueError``)."""
        return _from_dict(cls, data, source)

    @classmethod
    def from_file(cls, path: str | Path) -> "VGGTConfig":
        """Read a JSON or YAML file with the schema's field names."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"VGGT config file not found: {path}")
        text = read_utf8(path, "config files are UTF-8")
        try:
            data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
        except json.JSONDecodeError as err:
            raise InputError(f"{path}:{err.lineno}: not valid JSON: {err.msg} (column {err.colno})") from None
        except yaml.YAMLError as err:
            mark = getattr(err, "problem_mark", None)
            where = f"{path}:{mark.line + 1}" if mark is not None else str(path)
            problem = getattr(err, "problem", None) or first_line(err)
            raise InputError(f"{where}: not valid YAML: {problem}") from None
        if not isinstance(data, dict):
            raise InputError(f"{path}: expected a mapping of config fields, got {type(data).__name__}")
        return cls.from_dict(data, source=str(path))

    @classmethod
    def from_preset(cls, name: str) -> "VGGTConfig":
        """A preset from ``configs/backbone/<name>.yaml`` (e.g. ``vggt-1b``, ``tiny``)."""
        path = PRESETS_DIR / f"{name}.yaml"
        if not path.is_file():
            raise InputError(f"unknown backbone preset {name!r}; available: {', '.join(available_presets())}")
        return cls.from_file(path)

    @classmethod
    def resolve(cls, spec: "VGGTConfig | dict | str | Path | None") -> "VGGTConfig":
        """Accept a config, a dict, a preset name or a file path (``None`` means VGGT-1B)."""
        if spec is None:
            return cls()
        if isinstance(spec, VGGTConfig):
            return spec
        if isinstance(spec, dict):
            return cls.from_dict(spec)
        text = str(spec)
        if text.endswith((".json", ".yaml", ".yml")) or Path(text).is_file():
            return cls.from_file(text)
        return cls.from_preset(text)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    # ----------------------------------------------------------------------------------------------
    @property
    def num_layers(self) -> int:
        """Aggregated layers the aggregator yields: one per frame/global block pair."""
        return self.depth

    def validate(self) -> None:
        def need(cond: bool, msg: str) -> None:
            if not cond:
                raise InputError(f"invalid VGGT config: {msg}")

        # Sizes, depths and head counts below one would divide by zero here or make negative tensor shapes later.
        for where, section in (("", self), ("patch_embed.", self.patch_embed), ("camera_head.", self.camera_head),
                               ("dense_head.", self.dense_head), ("track_head.", self.track_head)):
            for f in dataclasses.fields(section):
                value = getattr(section, f.name)
                if f.name in _MAY_BE_ZERO or isinstance(value, bool):
                    continue
                values = value if isinstance(value, list) and f.name != "intermediate_layer_idx" else [value]
                if all(isinstance(v, int) for v in values):
                    need(all(v > 0 for v in values), f"{where}{f.name} must be positive, got {value}")
                elif isinstance(value, float):
                    need(math.isfinite(value), f"{where}{f.name} must be finite, got {value}")
        need(self.num_register_tokens >= 0 and self.patch_embed.num_register_tokens >= 0,
             "num_register_tokens must be >= 0")
        need(self.mlp_ratio > 0 and self.patch_embed.mlp_ratio > 0 and self.camera_head.mlp_ratio > 0,
             "mlp_ratio must be positive")
        need(self.img_size % self.patch_size == 0, f"img_size {self.img_size} is not a multiple of patch_size {self.patch_size}")
        need(self.embed_dim % self.num_heads == 0, f"embed_dim {self.embed_dim} is not divisible by num_heads {self.num_heads}")
        need(self.depth > 0 and self.depth % self.aa_block_size == 0,
             f"depth ({self.depth}) must be a positive multiple of aa_block_size ({self.aa_block_size})")
        need(sorted(self.aa_order) == ["frame", "global"],
             f"aa_order must order 'frame' and 'global' once each, got {self.aa_order}")
        if self.rope_freq > 0:
            need((self.embed_dim // self.num_heads) % 4 == 0,
                 f"2D RoPE needs a head dim divisible by 4, got {self.embed_dim // self.num_heads}")
        pe = self.patch_embed
        need(pe.embed_dim == self.embed_dim,
             f"patch_embed.embed_dim ({pe.embed_dim}) must equal embed_dim ({self.embed_dim})")
        if pe.kind == "dinov2":
            need(pe.embed_dim % pe.num_heads == 0, "patch_embed.embed_dim must be divisible by patch_embed.num_heads")
        need((2 * self.embed_dim) % self.camera_head.num_heads == 0,
             f"camera_head.num_heads {self.camera_head.num_heads} must divide 2*embed_dim {2 * self.embed_dim}")
        dh = self.dense_head
        need(len(dh.out_channels) == 4, f"dense_head.out_channels needs 4 levels, got {dh.out_channels}")
        need(len(dh.intermediate_layer_idx) == 4,
             f"dense_head.intermediate_layer_idx needs 4 layers, got {dh.intermediate_layer_idx}")
        need(all(0 <= i < self.num_layers for i in dh.intermediate_layer_idx),
             f"dense_head.intermediate_layer_idx {dh.intermediate_layer_idx} must lie in [0, {self.num_layers})")
        th = self.track_head
        need(th.features % 2 == 0, f"track_head.features must be even, got {th.features}")
        # The tracker's 2D sin-cos position embedding splits 3*features+4 channels in quarters.
        need((3 * th.features + 4) % 4 == 0, f"track_head.features={th.features} gives an odd sin-cos split")


# Int fields where 0 is a valid setting (no register tokens, no camera trunk blocks).
_MAY_BE_ZERO = ("num_register_tokens", "trunk_depth", "intermediate_layer_idx")


def available_presets() -> list[str]:
    return sorted(p.stem for p in PRESETS_DIR.glob("*.yaml"))


def _from_dict(cls: type, data: dict[str, Any], where: str):
    if not isinstance(data, dict):
        raise InputError(f"{where}: expected a mapping for {cls.__name__}, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields), key=repr)  # YAML keys may be numbers too
    if unknown:
        raise InputError(f"{where}: unknown field(s) {unknown} for {cls.__name__}; known: {sorted(fields)}")
    hints = typing.get_type_hints(cls)
    kwargs = {name: _coerce(hints[name], value, f"{where}.{name}") for name, value in data.items()}
    try:
        return cls(**kwargs)
    except InputError as err:  # VGGTConfig.validate, which does not know the file
        raise InputError(f"{where}: {err}") from None


def _coerce(tp: Any, value: Any, where: str) -> Any:
    """Check ``value`` against the annotation; ints are accepted for floats, nothing else is converted."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        return _from_dict(tp, value, where)
    if origin is Literal:
        if value not in typing.get_args(tp):
            raise InputError(f"{where}: expected one of {list(typing.get_args(tp))}, got {value!r}")
        return value
    if origin is list:
        if not isinstance(value, (list, tuple)):
            raise InputError(f"{where}: expected a list, got {value!r}")
        (item,) = typing.get_args(tp)
        return [_coerce(item, v, f"{where}[{i}]") for i, v in enumerate(value)]
    if origin in (typing.Union, types.UnionType):
        raise TypeError(f"{where}: union types are not supported in the config schema")
    if tp is bool:
        ok = isinstance(value, bool)
    elif tp is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif tp is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        value = float(value) if ok else value
    else:
        ok = isinstance(value, tp)
    if not ok:
        raise InputError(f"{where}: expected {getattr(tp, '__name__', tp)}, got {value!r}")
    return value
