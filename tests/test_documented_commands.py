"""Every documented command runs: each ``vggt-ft ...`` line of the README's ```bash blocks and each ``#   vggt-ft ...``
line of the recipes' and presets' header comments is one test case (its id: the file and line), run in-process
through :func:`vggt_ft.cli.main` in a folder of its own, so a documented command cannot rot.

What a command reads that a test cannot have is replaced through one table, :data:`SUBSTITUTIONS`: the Hub's
VGGT-1B by the weights the package ships (``tiny-synthetic``), GPUs by the CPU, dataset folders by small fixtures
written in each dataset's released layout by the dataset tests' own writers (:data:`WRITERS`), ``CKPT`` (and
``...``) by the checkpoint of the documented fit that makes it. On top, every Lightning command runs on the CPU in
float32 and every fit two steps (:data:`CPU`, :data:`FIT`), the paper presets' VGGT-1B is the tiny config at
tiny sizes (:data:`TINY`) and each dataset is read small (:data:`SMALL`). Photos (``photos/``, ``DIR``: a folder of
../shared/images), a video and a queries file are written where the command names them. A command whose output
another reads (a checkpoint, predictions, ``infer``'s npz, a feature cache) runs first, once, and its outputs are
linked into the reader's folder at the documented paths (``runs/<run>/checkpoints/last.ckpt`` and the like).

A new documented command is a new case: it runs, or fails until it does, or is listed in :data:`SKIP` with why.
(tests/test_data_roots.py checks what the presets' header commands fill in; this file runs them.)
"""

from __future__ import annotations

import contextlib
import copy
import csv
import io
import json
import os
import re
import shlex
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from conftest import REPO, need_shared
from vggt_ft.cli import main, resolve_recipe
from vggt_ft.data.roots import EVAL_ROOT, EVAL_SPLITS, MODULE_ROOTS
from vggt_ft.lightning_cli import _dataset_nodes

ROOTS = (*MODULE_ROOTS, EVAL_ROOT)  # --data.root, --data.annotation_root, --data.depth_root, --data.val_root
WEIGHTS = "tiny-synthetic"  # the weights every command gets instead of the Hub's: shipped ("null": random init)
PHOTOS = "room"  # ../shared/images/<PHOTOS>: the photos a command's photo folder holds (3 photos)
EXPORTED = "geometry"  # `vggt-ft export CKPT` exports the checkpoint of this recipe's documented fit


# -- the documented commands -----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Command:
    where: str  # "README.md:42"
    text: str  # as documented, continuations joined

    @property
    def words(self) -> list[str]:
        """The words after ``vggt-ft``, shell-quoting and a trailing ``# comment`` removed."""
        return shlex.split(self.text, comments=True)[1:]

    @property
    def key(self) -> str:
        """The command without its comment and spacing: how :data:`SKIP` and :data:`BROKEN` name it."""
        return shlex.join(["vggt-ft", *self.words])


def readme_commands(path: Path = REPO / "README.md") -> list[Command]:
    """Each ``vggt-ft ...`` of a ```bash block (also after ``&&``), its ``\\`` continuations joined."""
    lines, out, block, i = path.read_text().splitlines(), [], False, 0
    while i < len(lines):
        line = lines[i]
        if line.startswith("```"):
            block = line.strip() == "```bash" if not block else False
        elif block:
            start, text = i, line.rstrip()
            while text.endswith("\\") and i + 1 < len(lines):
                i += 1
                text = text[:-1].rstrip() + " " + lines[i].strip()
            out += [Command(f"{path.name}:{start + 1}", part.strip()) for part in text.split("&&")
                    if part.strip().startswith("vggt-ft ")]
        i += 1
    return out


HEADER = re.compile(r"#\s+(vggt-ft .*)")


def header_commands(path: Path) -> list[Command]:
    """Each comment line ``#   vggt-ft ...`` of a YAML file, with its ``#     ...`` lines after a trailing ``\\``."""
    lines, out, i = path.read_text().splitlines(), [], 0
    while i < len(lines):
        match = HEADER.fullmatch(lines[i].rstrip())
        if match:
            start, text = i, match.group(1)
            while text.endswith("\\") and i + 1 < len(lines) and lines[i + 1].startswith("#"):
                i += 1
                text = text[:-1].rstrip() + " " + lines[i].lstrip("#").strip()
            out.append(Command(f"{path.relative_to(REPO)}:{start + 1}", text))
        i += 1
    return out


HEADER_FILES = sorted([*REPO.glob("recipes/*.yaml"), *REPO.glob("configs/*/*.yaml")])
COMMANDS = readme_commands() + [c for path in HEADER_FILES for c in header_commands(path)]

# Documented commands not run, each with why (keyed by Command.key).
SKIP = {
    "vggt-ft predict nvs --ckpt_path CKPT ...": "its `...` stands for the recipe header's arguments: "
                                                "recipes/nvs.yaml's predict command is run",
    "vggt-ft colmap out/photos.npz --out out/colmap_ba/photos --ba --shared-camera":
        "the shipped stand-in's depth on real photos matches no point across them, so there is nothing to adjust "
        "(it says so in one line); --ba is tested on synthetic scenes with a known truth (tests/test_colmap_export.py)",
}
# Documented commands that fail for a reason of the code, not of the test (strict: fixed, they must leave the table).
BROKEN = {}


def test_the_documentation_has_commands_and_the_tables_are_current():
    assert len(readme_commands()) >= 10 and len(COMMANDS) >= 40, [c.where for c in COMMANDS]
    keys = {c.key for c in COMMANDS}
    for name, table in (("SKIP", SKIP), ("BROKEN", BROKEN)):
        assert not set(table) - keys, f"{name} lists commands no longer documented: {sorted(set(table) - keys)}"


# -- what a command is -----------------------------------------------------------------------------------------------
LIGHTNING = ("fit", "validate", "test", "predict")
VALUELESS = {"--print_config", "--overwrite", "--dry-run", "--all", "--help", "-h", "--ba", "--text", "--shared-camera",
             "--refine-distortion"}


def split_words(words: list[str]) -> tuple[list[str], list[tuple[str, str | None]]]:
    """``(positional words, [(flag without dashes, value or None)])``; ``--k v`` and ``--k=v`` alike."""
    positional, flags, i = [], [], 0
    while i < len(words) and not words[i].startswith("-"):
        positional.append(words[i])
        i += 1
    while i < len(words):
        name, eq, value = words[i].partition("=")
        if not eq:
            value = None
            if name not in VALUELESS and i + 1 < len(words) and not words[i + 1].startswith("-"):
                value, i = words[i + 1], i + 1
        flags.append((name.lstrip("-"), value))
        i += 1
    return positional, flags


def flag_name(name: str) -> str:
    """One spelling per flag: ``data.init_args.root`` is ``data.root`` (and the other module roots alike)."""
    head, _, rest = name.partition(".init_args.")
    return f"data.{rest}" if head == "data" and rest in ROOTS else name


def _merge(base: dict, over: dict) -> None:
    """``over`` layered on ``base`` as the configs are: a new ``class_path`` replaces its node."""
    for key, value in over.items():
        old = base.get(key)
        if isinstance(value, dict) and isinstance(old, dict) and value.get("class_path", old.get("class_path")) \
                == old.get("class_path"):
            _merge(old, value)
        else:
            base[key] = copy.deepcopy(value)


def at(config: dict | None, key: str, default=None):
    node = config
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return default
        node = node[part]
    return node


@dataclass
class Described:
    """What a command is, read from its words and YAMLs (nothing run)."""
    command: Command
    kind: str  # fit, test, predict, print_config, infer, colmap, view, export, cache warm, cache info, cache clean
    configs: list[Path] = field(default_factory=list)  # the recipe, then the presets
    flags: list[tuple[str, str | None]] = field(default_factory=list)
    config: dict = field(default_factory=dict)  # the YAMLs merged
    makes: set[str] = field(default_factory=set)  # paths (relative to its folder) it writes for other commands
    # (documented word, path another command writes): at that path in its folder, or the word replaced by it
    needs: list[tuple[str, str]] = field(default_factory=list)
    continues: bool = False  # a fit that goes on from an earlier run's checkpoints

    @property
    def recipe(self) -> str | None:
        return self.configs[0].stem if self.configs else None

    @property
    def run_dir(self) -> str | None:
        for name, value in self.flags:
            if name == "trainer.default_root_dir":
                return value
        return at(self.config, "trainer.default_root_dir")

    def flag(self, name: str) -> str | None:
        return next((value for n, value in self.flags if flag_name(n) == name), None)


def describe(command: Command) -> Described:
    words = command.words
    if words[0] in LIGHTNING or words[:2] == ["cache", "warm"]:
        kind = "cache warm" if words[0] == "cache" else words[0]
        positional, flags = split_words(words[2:] if kind == "cache warm" else words[1:])
        configs = [resolve_recipe(p).resolve() for p in positional]
        config: dict = {}
        for path in configs:
            _merge(config, yaml.safe_load(path.read_text()) or {})
        described = Described(command, kind, configs, flags, config)
        if any(name == "print_config" for name, _ in flags):
            described.kind = "print_config"
            return described
        run = described.run_dir
        ckpt = described.flag("ckpt_path")
        if kind == "fit":
            described.makes.add(f"{run}/checkpoints/last.ckpt")
            if ckpt == "last" or any(name == "overwrite" for name, _ in flags):
                described.continues = True  # an earlier run's checkpoints in its run folder
                described.needs.append((f"{run}/checkpoints/last.ckpt",) * 2)
        elif kind == "predict":
            described.makes.add(f"{run}/predictions")
        elif kind == "cache warm":
            described.makes.add(at(config, "model.init_args.backbone.init_args.cache.dir"))
        if ckpt not in (None, "last"):
            described.needs.append((ckpt, ckpt if ckpt.startswith("runs/") else f"{run}/checkpoints/last.ckpt"))
        return described
    kind = " ".join(words[:2]) if words[0] == "cache" else words[0]
    positional, flags = split_words(words[2:] if words[0] == "cache" else words[1:])
    described = Described(command, kind, flags=flags)
    if kind in ("infer", "export", "colmap"):
        described.makes.add(described.flag("out"))
    if kind == "infer" and described.flag("colmap"):
        described.makes.add(described.flag("colmap"))
    weights = described.flag("weights")
    if kind == "infer" and weights and weights.endswith(".safetensors"):  # an earlier export's file
        described.needs.append((weights, weights))
    if kind == "export":
        ckpt = positional[0]
        described.needs.append((ckpt, f"runs/{EXPORTED}/checkpoints/last.ckpt" if ckpt == "CKPT" else ckpt))
    if kind in ("view", "cache info", "cache clean", "colmap"):
        described.needs.append((positional[0],) * 2)
    return described


def _described(command: Command) -> Described | Exception:
    try:
        return describe(command)
    except Exception as err:  # noqa: BLE001 - a command this file cannot read fails its own case, not the module
        return err


DESCRIBED = {c.where: _described(c) for c in COMMANDS if c.key not in SKIP}


def producer(path: str, consumer: Described) -> Described:
    """The documented command that writes ``path`` for ``consumer``: of the same recipe when it has one, the one
    sharing most of its presets, then the one with fewest others, then the first documented."""
    candidates = [d for d in DESCRIBED.values() if isinstance(d, Described)
                  and path in d.makes and not d.continues and d.command != consumer.command
                  and (consumer.recipe is None or d.recipe is None or d.recipe == consumer.recipe)]
    if not candidates:
        raise AssertionError(f"{consumer.command.where} reads {path}: no documented command writes it")
    shared = lambda d: len(set(d.configs) & set(consumer.configs))  # noqa: E731
    return max(candidates, key=lambda d: (shared(d), -len(d.configs)))


# -- what the tests give instead -------------------------------------------------------------------------------------
def yaml_value(value) -> str:
    return "null" if value is None else yaml.safe_dump(value, default_flow_style=True, width=10_000).strip() \
        .removesuffix("\n...").strip()


# The one table: a documented word, or the value of a documented flag (``--name``, either spelling), -> what the
# test runs instead; ``ctx``: the command's Context (its dataset fixtures, the checkpoint a placeholder stands for).
SUBSTITUTIONS = {
    "facebook/VGGT-1B": lambda word, ctx: WEIGHTS,  # the Hub's VGGT-1B: the weights the package ships
    "CKPT": lambda word, ctx: ctx.checkpoint,  # a checkpoint: that of the documented fit that makes it
    "--ckpt_path": lambda value, ctx: ctx.checkpoint or value,  # CKPT, ... likewise; last, runs/...: linked there
    "--trainer.devices": lambda value, ctx: "1",  # GPUs: the CPU
    # VGGT-1B's architecture named on the command line: that of the weights the package ships
    "--model.init_args.backbone.init_args.config": lambda value, ctx: "tiny" if value == "vggt-1b" else value,
    **{f"--data.{root}": lambda value, ctx, root=root: str(ctx.data_roots[root]) for root in ROOTS},  # fixtures
}
# Every Lightning command runs on the CPU in float32 (the paper presets ask for GPUs and bf16).
CPU = {"trainer.accelerator": "cpu", "trainer.devices": 1, "trainer.precision": "32-true"}
# Every fit trains two steps and validates once (by steps: a fixture's epoch may be one batch).
FIT = {"trainer.max_steps": 2, "trainer.val_check_interval": 2, "trainer.check_val_every_n_epoch": None,
       "trainer.limit_val_batches": 1, "trainer.log_every_n_steps": 1}
RESUMED = 4  # `--ckpt_path last` trains on to step 4 (its next validation writes last.ckpt)
EVALUATE = {"test": {"trainer.limit_test_batches": 1}, "validate": {"trainer.limit_val_batches": 1},
            "cache warm": {"trainer.limit_train_batches": 2, "trainer.limit_val_batches": 1}}


def _tracker() -> dict:
    from test_tracking_task import SMALL_TRACKER

    return {**SMALL_TRACKER, "model_resolution": list(SMALL_TRACKER["model_resolution"])}


# Paper presets' sizes that the tiny VGGT or a CPU test cannot take, per preset (the backbone's config and weights
# are replaced for every preset that names VGGT-1B, see tiny_flags).
TINY = {
    # PAGE4D's blocks 10-19 of 24: the tiny VGGT's 4 blocks have none; null scales them to its depth.
    "configs/paper/dynamic-pointodyssey.yaml": {
        "model.init_args.backbone.init_args.patterns": ["aggregator.frame_blocks.[23].*",
                                                        "aggregator.global_blocks.[23].*"],
        "model.init_args.mask_block": None, "model.init_args.bias_blocks": None},
    # CoTracker2's full-size tracker at 384 x 512: the tests' small one; its released weights are not shipped.
    "configs/paper/tracking-kubric.yaml": {"model.init_args.tracker": _tracker,
                                           "model.init_args.tracker_weights": None},
    "configs/paper/tapvid-table8.yaml": {"model.init_args.tracker": _tracker, "model.init_args.support_grid": 2,
                                         "model.init_args.local_grid": 2},
    # LPIPS needs the VGG16 ImageNet weights, which are not shipped.
    "configs/paper/nvs-gso.yaml": {"model.init_args.loss.init_args.perceptual_weight": 0.0},
}


def _eval_intrinsics() -> list[float]:
    """The Bonn and TUM fixtures' camera (their photos are 42 x 28, not the released 640 x 480)."""
    from test_dynamic_eval_data import _K

    K = _K()
    return [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]


# Each dataset read at a small size (train, val and test splits; a command's predict inputs are its own).
SMALL = {
    "Co3dScenes": {"long_side": 56, "num_frames": 2, "min_frames": 2},
    "ColmapScenes": {"long_side": 56, "num_frames": 2},
    "ScanNetPPDslrScenes": {"long_side": 56, "num_frames": 2},
    "ImageFolders": {"size": 56},
    "PointOdysseyScenes": {"long_side": 56, "num_frames": 2, "stride": 1, "num_tracks": 8},
    "DynamicReplicaScenes": {"long_side": 56, "num_frames": 2, "stride": 1, "num_tracks": 8},
    "SintelScenes": {"long_side": 56},
    "BonnScenes": {"long_side": 56, "start": 0, "num_frames": 2, "intrinsics": _eval_intrinsics},
    "TumDynamicScenes": {"long_side": 56, "num_frames": 2, "stride": 1, "intrinsics": _eval_intrinsics},
    "KubricMovifDataset": {"seq_len": 4, "traj_per_sample": 8, "crop_size": [28, 42]},
    "TapVidDataset": {"resize": [56, 56]},
    "ObjectViewsDataset": {"image_size": 56, "num_context": 2, "num_target": 1},
}


def tiny_flags(described: Described) -> dict:
    """The backbone (and a label-free teacher) of VGGT-1B as the tiny VGGT with the shipped weights, and the
    presets' :data:`TINY` sizes."""
    flags = {}
    for module in ("backbone", "teacher"):
        key = f"model.init_args.{module}.init_args"
        node = at(described.config, key)
        if node is None:
            continue
        if node.get("config", "tiny") not in ("tiny", "tiny-p7"):  # the small presets a CPU runs as they are
            flags[f"{key}.config"] = "tiny"
        if str(node.get("weights")).lower() not in ("none", "null", WEIGHTS):
            flags[f"{key}.weights"] = WEIGHTS
    for path in described.configs:
        for key, value in TINY.get(str(path.resolve().relative_to(REPO.resolve())), {}).items():
            flags[key] = value() if callable(value) else value
    return flags


def phase_flags(described: Described) -> dict:
    """tests/test_recipes.py's PHASES (every training phase within two steps) where no preset changed them."""
    from test_recipes import PHASES

    recipe = yaml.safe_load(described.configs[0].read_text())
    return {key: value for key, value in PHASES.get(described.recipe, {}).items()
            if at(recipe, key, "unset") == at(described.config, key, "missing")}


def dataset_nodes(config: dict, splits=("train", "val", "test")):
    """``(split, flag path, node, class)`` of every dataset of ``splits`` and the datasets inside wrappers."""
    for split in splits:
        yield from ((split, where, node, cls) for where, node, cls in
                    _dataset_nodes(at(config, f"data.init_args.{split}"), f"data.init_args.{split}"))


def small_flags(described: Described) -> dict:
    """:data:`SMALL` for each dataset that reads files; with a preset, a data module of one small batch and no
    worker processes (the recipes' own are CPU-sized)."""
    flags = {}
    for _, where, _, cls in dataset_nodes(described.config):
        if getattr(cls, "data_roots", None):
            assert cls.__name__ in SMALL, f"{cls.__name__} has no small sizes in SMALL"
            flags.update({f"{where}.init_args.{key}": value() if callable(value) else value
                          for key, value in SMALL[cls.__name__].items()})
    if len(described.configs) > 1:
        flags.update({"data.init_args.num_workers": 0, "data.init_args.batch_size": 1})
        if at(described.config, "data.init_args.frames") is not None:
            flags.update({"data.init_args.frames": [2, 2], "data.init_args.max_images": 2})
    return flags


# -- fixtures in each dataset's released layout, written by the dataset tests' own writers ---------------------------
def _co3d(folder: Path, args: list[dict]) -> dict:
    import test_co3d
    from vggt_ft.data.synthetic import SceneConfig, render_scene

    scene = render_scene(SceneConfig(num_frames=test_co3d.S, height=test_co3d.H, width=test_co3d.W, num_tracks=0,
                                     seed=7))
    for split in sorted({a.get("split", "train") for a in args}):
        co3d, annotations = test_co3d._write_co3d(folder, scene, split=split)
    return {"root": co3d, "annotation_root": annotations}


def _colmap(folder: Path, args: list[dict]) -> dict:
    import test_colmap
    from vggt_ft.data.synthetic import SceneConfig, render_scene

    scene = render_scene(SceneConfig(num_frames=test_colmap.S, height=test_colmap.H, width=test_colmap.W,
                                     num_tracks=0, seed=5))
    test_colmap._write_scene(folder / "scene_a", scene, binary=False)
    return {"root": folder}


def _scannetpp(folder: Path, args: list[dict]) -> dict:
    import test_scannetpp

    test_scannetpp._write_dataset(folder)
    for split in {a.get("split") for a in args} - {None}:
        (folder / "splits" / f"{split}.txt").write_text(f"{test_scannetpp.SCENE}\n")
    return {"root": folder, "depth_root": folder / "data"}


def _photos(folder: Path, args: list[dict]) -> dict:
    shutil.copytree(need_shared("images", PHOTOS), folder, dirs_exist_ok=True)
    return {"root": folder}


def _dynamic(module_name: str):
    def write(folder: Path, args: list[dict]) -> dict:
        module = __import__(module_name)
        from vggt_ft.data.synthetic import SceneConfig, render_scene

        scene = render_scene(SceneConfig(num_frames=module.T, height=module.H, width=module.W, num_tracks=module.N,
                                         motion="rigid", seed=3))
        for split in sorted({a.get("split", "train") for a in args}):
            module._write(folder, scene, split=split)
        return {"root": folder}
    return write


def _sequences(cls, args: list[dict]) -> list[str]:
    import inspect

    default = inspect.signature(cls).parameters["sequences"].default
    return sorted({s for a in args for s in (a.get("sequences") or default)})


def _sintel(folder: Path, args: list[dict]) -> dict:
    from test_dynamic_eval_data import _write_sintel
    from vggt_ft.data.sintel import SintelScenes

    for seq in _sequences(SintelScenes, args):
        for render_pass in sorted({a.get("render_pass", "final") for a in args}):
            _write_sintel(folder, seq, render_pass=render_pass)
    return {"root": folder}


def _bonn(folder: Path, args: list[dict]) -> dict:
    from test_dynamic_eval_data import _K, _marker_of, _write_tum
    from vggt_ft.data.bonn import BonnScenes

    for seq in _sequences(BonnScenes, args):
        _write_tum(folder / seq, _K(), marker=_marker_of)
    return {"root": folder}


def _tum(folder: Path, args: list[dict]) -> dict:
    from test_dynamic_eval_data import _K, _write_tum
    from vggt_ft.data.tum_dynamic import TumDynamicScenes

    for seq in _sequences(TumDynamicScenes, args):
        _write_tum(folder / seq, _K())
    return {"root": folder}


def _kubric(folder: Path, args: list[dict]) -> dict:
    from test_tracking_data import _write_kubric

    _write_kubric(folder)
    return {"root": folder}


def _tapvid(folder: Path, args: list[dict]) -> dict:
    import pickle

    from test_tracking_data import _tapvid_video

    for kind in sorted({a.get("kind", "davis") for a in args}):
        assert kind == "davis", f"no TAP-Vid {kind} fixture"
        (folder / "tapvid_davis").mkdir(parents=True, exist_ok=True)
        (folder / "tapvid_davis" / "tapvid_davis.pkl").write_bytes(
            pickle.dumps({"bear": _tapvid_video(0), "car": _tapvid_video(1, n=4)}))
    return {"root": folder}


def _objects(folder: Path, args: list[dict]) -> dict:
    from test_nvs_data import _render, _write_object

    views = max(a.get("num_context", 4) + a.get("num_target", 4) for a in args)
    for seed, name in enumerate(("obj_a", "obj_b"), 1):
        _write_object(folder, name, _render(seed, frames=views))
    return {"root": folder}


# Dataset class -> writer(folder, [init_args of each split reading it]) -> {module root: its folder}.
WRITERS = {
    "Co3dScenes": _co3d, "ColmapScenes": _colmap, "ScanNetPPDslrScenes": _scannetpp, "ImageFolders": _photos,
    "PointOdysseyScenes": _dynamic("test_point_odyssey"), "DynamicReplicaScenes": _dynamic("test_dynamic_replica"),
    "SintelScenes": _sintel, "BonnScenes": _bonn, "TumDynamicScenes": _tum,
    "KubricMovifDataset": _kubric, "TapVidDataset": _tapvid, "ObjectViewsDataset": _objects,
}


# -- running them ----------------------------------------------------------------------------------------------------
@dataclass
class Result:
    argv: list[str]
    folder: Path
    code: int
    out: str
    err: str
    served: list = field(default_factory=list)  # scenes of each `vggt-ft view` server

    def report(self) -> str:
        return f"vggt-ft {shlex.join(self.argv)}\n(in {self.folder})\n--- stdout\n{self.out[-3000:]}\n" \
               f"--- stderr\n{self.err[-3000:]}"


def _link_tree(source: Path, target: Path) -> None:
    """``source`` (a file or a folder) at ``target``, hard-linked where possible (outputs are written atomically:
    a consumer replaces a file, it never writes into the producer's)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    def link(src, dst):
        try:
            os.link(src, dst)
        except OSError:
            shutil.copy2(src, dst)
    if source.is_dir():
        shutil.copytree(source, target, copy_function=link, dirs_exist_ok=True)
    else:
        link(source, target)


@dataclass
class Context:
    """What a command's substitutions give: the fixtures of its data roots, the checkpoint of a placeholder."""
    data_roots: dict[str, Path] = field(default_factory=dict)
    checkpoint: str | None = None


class Runner:
    """Runs documented commands once each (a command the same as another runs once for both), producers first."""

    def __init__(self, base: Path) -> None:
        self.base, self.results, self.by_argv, self.fixtures = base, {}, {}, {}

    def folder(self, name: str) -> Path:
        path = self.base / re.sub(r"[^A-Za-z0-9_.-]+", "_", name)
        path.mkdir(parents=True, exist_ok=False)
        return path

    def result(self, where: str) -> Result:
        """The command's result; run (with the commands it reads from) on first use, a failure kept as well."""
        if where not in self.results:
            try:
                self.results[where] = self._run(DESCRIBED[where])
            except Exception as err:  # noqa: BLE001 - raised again for each case that needs it
                self.results[where] = err
        if isinstance(self.results[where], Exception):
            raise self.results[where]
        return self.results[where]

    def _fixture_roots(self, described: Described) -> dict[str, Path]:
        """Every module root the command names, as a fixture of the datasets that read it."""
        named = {flag_name(n) for n, _ in described.flags} & {f"data.{r}" for r in ROOTS}
        groups: dict[tuple[str, str], list[tuple[dict, dict]]] = {}
        for split, _, node, cls in dataset_nodes(described.config):
            roots = getattr(cls, "data_roots", None)
            if not roots or any(at(node, f"init_args.{a}") is not None for a in getattr(cls, "own_folders", ())):
                continue
            sources = {}
            for arg, source in roots.items():
                if source == "root" and split in EVAL_SPLITS and f"data.{EVAL_ROOT}" in named:
                    source = EVAL_ROOT
                sources[source] = arg
            groups.setdefault((cls.__name__, yaml_value(sorted(sources))), []).append(
                (sources, node.get("init_args") or {}))
        found: dict[str, Path] = {}
        for (name, _), entries in groups.items():
            assert name in WRITERS, f"{described.command.where}: no fixture writer for {name} in WRITERS"
            args = [a for _, a in entries]
            key = (name, yaml_value(sorted({s for sources, _ in entries for s in sources})), yaml_value(args))
            if key not in self.fixtures:
                self.fixtures[key] = WRITERS[name](self.folder(f"fixture-{name}-{len(self.fixtures)}"), args)
            written = self.fixtures[key]
            for sources, _ in entries:
                for source in sources:
                    own = "root" if source == EVAL_ROOT else source
                    if own in written:
                        assert found.setdefault(source, written[own]) == written[own], \
                            f"{described.command.where}: two datasets read --data.{source} differently"
        return found

    def run_argv(self, described: Described, ctx: Context) -> list[str]:
        """The command's words with the substitutions applied, and the test's flags after them."""
        argv = self.documented_argv(described, ctx)
        if described.kind not in LIGHTNING + ("cache warm",):
            return argv
        extra = {**CPU, **tiny_flags(described), **small_flags(described)}
        if described.kind == "fit":
            extra.update(FIT)
            extra.update(phase_flags(described))
            if described.flag("ckpt_path") == "last":
                extra["trainer.max_steps"] = RESUMED  # on from the run it resumes, to its next last.ckpt
        extra.update(EVALUATE.get(described.kind, {}))
        return argv + [f"--{key}={yaml_value(value)}" for key, value in extra.items()]

    @staticmethod
    def documented_argv(described: Described, ctx: Context) -> list[str]:
        """The command's words with the substitutions applied (:data:`SUBSTITUTIONS`)."""
        words = [SUBSTITUTIONS[w](w, ctx) if w in SUBSTITUTIONS and not w.startswith("-") else w
                 for w in described.command.words]
        if described.kind == "infer":
            if WEIGHTS == "null" and "facebook/VGGT-1B" in described.command.words:  # random init: of the tiny VGGT
                i = words.index("--weights")
                words[i:i + 2] = ["--config", "tiny"]
            return [*words, "--size", "112"]  # at the size the recipes' predict commands use
        if described.kind not in LIGHTNING + ("cache warm",):
            return words
        head = words[:2] if described.kind == "cache warm" else words[:1]
        positional, flags = split_words(words[len(head):])
        argv = [*head, *positional]
        for name, value in flags:
            substitute = SUBSTITUTIONS.get(f"--{flag_name(name)}")
            if substitute is not None and value is not None:
                value = substitute(value, ctx)
            argv.append(f"--{name}" if value is None else f"--{name}={value}")
        return argv

    def _run(self, described: Described) -> Result:
        where = described.command.where
        folder = self.folder(where)
        ctx = Context()
        for word, path in described.needs:
            made_by = producer(path, described)
            produced = self.result(made_by.command.where)
            assert produced.code == 0, f"{where} needs {path} from {made_by.command.where}, which failed:\n" \
                                       f"{produced.report()}"
            if described.flag("ckpt_path") == "last":  # the earlier run in this folder (resuming a run folder
                before = self._execute(produced.argv, folder)  # moved elsewhere writes last-v1.ckpt beside last.ckpt)
                assert before.code == 0, before.report()
            elif word == path:  # at the documented path in this command's folder
                _link_tree(produced.folder / path, folder / path)
                if path.endswith(".safetensors"):  # an export: its config and task heads beside it go with it
                    stem = Path(path).name.removesuffix(".safetensors")
                    for name in (f"{stem}.config.json", f"{stem}.task.safetensors"):
                        if (produced.folder / path).with_name(name).is_file():
                            _link_tree((produced.folder / path).with_name(name), (folder / path).with_name(name))
            else:  # a placeholder (CKPT, ...): the producer's file
                ctx.checkpoint = str(produced.folder / path)
        self._write_inputs(described, folder)
        ctx.data_roots = self._fixture_roots(described)
        argv = self.run_argv(described, ctx)
        key = (tuple(argv), tuple(described.needs))
        if key in self.by_argv:  # documented twice (or the same once substituted): run once
            return self.by_argv[key]
        if described.kind == "view":
            from test_viewer import free_port

            argv += ["--port", str(free_port())]
        result = self._execute(argv, folder)
        self.by_argv[key] = result
        return result

    @staticmethod
    def _execute(argv: list[str], folder: Path) -> Result:
        out, err, served = io.StringIO(), io.StringIO(), []
        from vggt_ft.viewer import Viewer

        def serve_once(viewer):  # `vggt-ft view` serves until Ctrl-C: here, until its scenes are loaded
            served.append(len(viewer.paths))
            viewer.stop()

        with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            mp.chdir(folder)
            mp.setattr(Viewer, "serve_forever", serve_once)
            try:
                code = main(list(argv))
            except SystemExit as exit_:
                code = exit_.code or 0
            finally:
                import wandb

                wandb.finish()  # as the process's exit would: the next command's logger starts its own run
        return Result(argv, folder, code, out.getvalue(), err.getvalue(), served)

    def _write_inputs(self, described: Described, folder: Path) -> None:
        """The inputs a command names that no other command writes: photo folders, a video, a queries file."""
        for word in described.command.words:
            for name in ("photos/", "DIR"):
                if re.search(rf"(^|[=\[]){name}($|[],])", word):
                    _link_tree(need_shared("images", PHOTOS), folder / name.rstrip("/"))
        if described.kind == "infer":
            _write_priors(described, folder)
        for name, value in described.flags:
            if name == "data.init_args.predict.init_args.paths":
                from test_tracking_predict import H, W, _frames

                writer = cv2.VideoWriter(str(folder / value), cv2.VideoWriter_fourcc(*"mp4v"), 5, (W, H))
                for frame in _frames():
                    writer.write(frame[..., ::-1].copy())
                writer.release()
            if name == "data.init_args.predict.init_args.queries":
                from test_tracking_predict import QUERY_ROWS

                (folder / value).write_text("# t x y\n" + "".join(f"{t} {x} {y}\n" for t, x, y in QUERY_ROWS))


def _write_priors(described: Described, folder: Path) -> None:
    """The prior files an infer command names, for the photos of :data:`PHOTOS` (one camera for all, a TUM
    trajectory along a line, a plane 2 m away as millimetre PNGs at half the photos' size)."""
    photos = sorted(p for p in need_shared("images", PHOTOS).iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    h, w = cv2.imread(str(photos[0])).shape[:2]
    if described.flag("intrinsics"):
        K = [[1.2 * w, 0.0, (w - 1) / 2], [0.0, 1.2 * w, (h - 1) / 2], [0.0, 0.0, 1.0]]
        (folder / described.flag("intrinsics")).write_text(json.dumps(K))
    if described.flag("poses"):
        rows = [f"{p.stem} {0.2 * i} 0 0 0 0 0 1" for i, p in enumerate(photos)]
        (folder / described.flag("poses")).write_text("# name tx ty tz qx qy qz qw\n" + "\n".join(rows) + "\n")
    if described.flag("depth"):
        depth = folder / described.flag("depth")
        depth.mkdir(parents=True, exist_ok=True)
        for p in photos:
            cv2.imwrite(str(depth / f"{p.stem}.png"), np.full((h // 2, w // 2), 2000, np.uint16))


@pytest.fixture(scope="module")
def runner(tmp_path_factory) -> Runner:
    return Runner(tmp_path_factory.mktemp("documented"))


# -- what each command promises --------------------------------------------------------------------------------------
TESTED = {"tracking": ("test/AJ", "test/delta_avg", "test/OA")}  # the README's "TAP-Vid: AJ, delta_avg, OA"
PREDICTED = {"geometry": (".npz", ".ply", ".glb"), "fisheye": (".npz", ".ply"), "dynamic": (".npz", ".ply", ".mp4"),
             "nvs": (".mp4",), "tracking": (".npz", ".mp4")}


def _metrics(run: Path) -> list[dict]:
    files = sorted(run.glob("csv/version_*/metrics.csv"), key=lambda p: int(p.parent.name.split("_")[1]))
    assert files, f"no CSV metrics in {run}"
    return list(csv.DictReader(files[-1].open()))


def check_workspace(folder: Path) -> None:
    """A COLMAP workspace: the photos in images/, a model that reads back with one image per photo."""
    from vggt_ft.data.colmap import read_model

    model = read_model(folder / "sparse" / "0")
    photos = sorted(p.name for p in (folder / "images").iterdir())
    assert photos and sorted(im.name for im in model.images.values()) == photos, photos


def check_promises(described: Described, result: Result) -> None:
    folder, kind = result.folder, described.kind
    if kind == "print_config":
        config = yaml.safe_load(result.out)
        assert config["model"]["class_path"].startswith("vggt_ft.tasks."), result.out[:500]
        return
    run = folder / described.run_dir if described.run_dir else None
    if kind == "fit":
        last = run / "checkpoints" / "last.ckpt"
        assert last.is_file(), f"no {last}"
        import torch

        steps = torch.load(last, map_location="cpu", weights_only=True, mmap=True)["global_step"]
        assert steps == (RESUMED if described.flag("ckpt_path") == "last" else FIT["trainer.max_steps"]), steps
        rows = _metrics(run)
        assert any(r.get("train/loss") for r in rows), "no training loss logged"
        assert described.continues or any(k.startswith("val/") and r[k] for r in rows for k in r), "no validation"
    elif kind == "test":
        logged = {k for r in _metrics(run) for k in r if k.startswith("test/") and r[k]}
        assert logged and set(TESTED.get(described.recipe, ())) <= logged, sorted(logged)
    elif kind == "predict":
        predictions = run / "predictions"
        names = sorted(p.name for p in predictions.rglob("*") if p.is_file())
        paths = described.flag("data.init_args.predict.init_args.paths")
        expected = [Path(paths).stem + s for s in (".npz", ".mp4")] if paths else None
        if expected:
            assert set(expected) <= set(names), names
        for suffix in PREDICTED[described.recipe]:
            assert any(n.endswith(suffix) for n in names), f"no {suffix} in {predictions}: {names}"
    elif kind in ("infer", "export"):
        out = folder / described.flag("out")
        assert out.is_file(), f"no {out}"
        beside = [out.with_suffix(".ply"), out.with_suffix(".glb")] if kind == "infer" else \
            [out.with_name(out.stem + ".config.json")]
        assert all(p.is_file() for p in beside), sorted(p.name for p in out.parent.iterdir())
        if kind == "infer" and described.flag("depth"):  # the priors' unit, as the README says
            predictions = np.load(out)
            assert str(predictions["depth_unit"]) == "metre" and predictions["priors_given"].all(), dict(predictions)
        if described.flag("colmap"):
            check_workspace(folder / described.flag("colmap"))
    elif kind == "colmap":
        check_workspace(folder / described.flag("out"))
    elif kind == "view":
        assert result.served and result.served[0] >= 1, "the viewer showed no scene"
    elif kind == "cache warm":
        cache = folder / at(described.config, "model.init_args.backbone.init_args.cache.dir")
        assert list(cache.rglob("*.safetensors")), f"no cache entries in {cache}"
    elif kind in ("cache info", "cache clean"):
        cache = folder / described.needs[0][1]
        assert result.out.strip() and list(cache.rglob("*.safetensors")), "cache info / a dry run removed entries"


def _marks(command: Command) -> list:
    if command.key in SKIP:
        return [pytest.mark.skip(reason=SKIP[command.key])]
    return [pytest.mark.xfail(reason=BROKEN[command.key], strict=True)] if command.key in BROKEN else []


CASES = [pytest.param(c.where, id=c.where, marks=_marks(c)) for c in COMMANDS]


@pytest.mark.parametrize("where", CASES)
def test_documented_command_runs(where, runner):
    described = DESCRIBED[where]
    if isinstance(described, Exception):
        raise described
    result = runner.result(where)
    assert result.code == 0, result.report()
    check_promises(described, result)
