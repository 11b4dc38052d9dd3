"""``vggt-ft export``: a fine-tuning checkpoint -> a plain VGGT checkpoint with the reference's names.

The output holds the backbone's VGGT (LoRA merged) on top of the weights file it started from, so the result
of fine-tuning ``facebook/VGGT-1B`` is a complete VGGT-1B checkpoint again, loadable with
``VGGT.from_pretrained(out)`` and with the reference's ``model.load_state_dict``. A backbone trained from
random init exports the heads it has (load it with the matching ``enable_*`` flags). The task's own heads
(e.g. an RGB head for novel view synthesis) go to ``<out stem>.task.safetensors`` beside it, and the
architecture to ``<out stem>.config.json``.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

from jsonargparse import ArgumentError

from vggt_ft.backbone.module import NULL_VALUES
from vggt_ft.backbone.weights import WEIGHT_FILES, config_path_beside, read_state_dict, shipped_weights
from vggt_ft.checkpoint_trust import checkpoint_model_config, refuse_new_imports, restore_machine_settings
from vggt_ft.checkpointing import (SLIM_KEY, CheckpointError, check_state_dict_fits, load_checkpoint_file,
                                   loading_source, task_class_path)
from vggt_ft.errors import OutputError
from vggt_ft.io import save_safetensors_atomic, write_text_atomic


def load_task(checkpoint: str | Path, map_location: str = "cpu", weights: str | None = None):
    """The task module a ``vggt-ft fit`` checkpoint was written by, rebuilt from the recipe config inside it.

    The file is read with ``weights_only=True`` and its config as data (:mod:`vggt_ft.checkpoint_trust`): its task
    must be one this installation has, no module is imported while its config is read, and its machine's cache
    folder and tracker weights are not used. ``weights``: the backbone's weights (default: the file the checkpoint
    was trained from, if it exists here; a checkpoint that leaves out frozen tensors checks it by SHA-256).
    """
    from jsonargparse import ArgumentParser as JsonArgumentParser

    from vggt_ft.lightning_cli import import_tasks
    from vggt_ft.tasks.base import TaskModule

    checkpoint = Path(checkpoint)
    # Memory-mapped: the tensors are read once, when the state dict is loaded into the task.
    state = load_checkpoint_file(checkpoint, mmap=True, map_location=map_location)
    hparams = state.get("hyper_parameters")
    if not isinstance(hparams, dict) or "_class_path" not in hparams:
        raise CheckpointError(f"{checkpoint} holds no recipe config (it was not written by `vggt-ft fit`): load it "
                              "with YourTask.load_from_checkpoint(path, backbone=...) and call "
                              "vggt_ft.export.export_task")
    import_tasks()  # the toolkit's tasks, imported by our choice before imports are refused
    with refuse_new_imports(str(checkpoint)):
        cls, config = checkpoint_model_config(state, str(checkpoint))
    if cls is None or not issubclass(cls, TaskModule):
        raise CheckpointError(f"{checkpoint} was written by {hparams['_class_path']!r}, not a vggt-ft task")
    # The weights file is the one thing of the training machine export needs (the frozen tensors a slim checkpoint
    # leaves out come from it, checked by SHA-256): the command's, else the recorded one if it is a file here (a
    # checkpoint never makes us fetch from the Hub).
    backbone = hparams.get("backbone") if isinstance(hparams.get("backbone"), dict) else {}
    # Whichever shape jsonargparse was given the backbone in: init_args, dict_kwargs, or flat.
    recorded = None
    for where in (backbone.get("init_args"), backbone.get("dict_kwargs"), backbone):
        if isinstance(where, dict) and isinstance(where.get("weights"), str):
            recorded = where["weights"]
            break
    if weights is None and isinstance(recorded, str) and recorded.strip().lower() not in NULL_VALUES:
        if not Path(recorded).exists() and recorded not in shipped_weights():
            raise CheckpointError(f"{checkpoint} was trained from the backbone weights {recorded!r}, which is not a "
                                  "file or folder here: give them with --weights (a file, a folder, or a Hub id)")
        weights = recorded
    # Lightning's instantiate_module, split: the parser (built from the task's signature: our code, which imports
    # what jsonargparse needs) exists before the checkpoint's values are parsed with no import allowed; building
    # the task afterwards may import what its own code needs (safetensors, torchvision), never what the file names.
    parser = JsonArgumentParser(exit_on_error=False)
    parser.add_subclass_arguments(cls, "module", fail_untyped=False)
    token = loading_source.set(str(checkpoint))
    try:
        with refuse_new_imports(str(checkpoint)):
            parsed = parser.parse_object({"module": {"class_path": task_class_path(cls), "dict_kwargs": config}})
        # Whatever shape the checkpoint gave them in: no cache, no tracker weights file, the chosen weights.
        restore_machine_settings(parsed.module, {("init_args", "backbone", "weights"): weights})
        task = parser.instantiate_classes(parsed).module
        task.on_load_checkpoint(state)
        check_state_dict_fits(state["state_dict"], task, str(checkpoint))
        task.load_state_dict(state["state_dict"], strict=True)
    except ArgumentError as err:
        raise CheckpointError(f"{checkpoint}: the recipe config it keeps does not build its task "
                              f"{cls.__qualname__}: {' '.join(str(err).split())[:600]}") from None
    finally:
        loading_source.reset(token)
    return task


def export_checkpoint(checkpoint: str | Path, out: str | Path, overwrite: bool = False,
                      weights: str | None = None) -> dict[str, Path]:
    """Write the VGGT of a ``vggt-ft fit`` checkpoint to ``out`` (.safetensors); returns the files by kind."""
    return export_task(load_task(checkpoint, weights=weights), out, source=str(checkpoint), overwrite=overwrite)


def recorded_inputs(checkpoint: str | Path) -> list[Path]:
    """The files a checkpoint says it was built from (backbone weights and config file, tracker weights) that
    exist here, for refusing an ``--out`` over one of them before the checkpoint is loaded."""
    state = load_checkpoint_file(checkpoint, mmap=True)
    hparams = state.get("hyper_parameters") if isinstance(state.get("hyper_parameters"), dict) else {}
    backbone = hparams.get("backbone") if isinstance(hparams.get("backbone"), dict) else {}
    init_args = backbone.get("init_args") if isinstance(backbone.get("init_args"), dict) else {}
    slim = state.get(SLIM_KEY) if isinstance(state.get(SLIM_KEY), dict) else {}
    named = [init_args.get("weights"), init_args.get("config"), hparams.get("tracker_weights"), slim.get("path")]
    found = []
    for value in named:
        if isinstance(value, str) and value and os.path.exists(value):
            found.append(Path(value))
            if os.path.isdir(value):
                found += [Path(value) / name for name in WEIGHT_FILES]
    return found


def export_paths(out: str | Path) -> dict[str, Path]:
    """The files ``vggt-ft export --out OUT`` may write, by kind."""
    out = Path(out)
    return {"vggt": out, "config": config_path_beside(out),
            "task": out.with_name(out.stem + ".task.safetensors")}


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


def check_outputs(outputs: list[Path], inputs: list[Path], overwrite: bool = False) -> None:
    """Refuse an output that is one of the run's inputs (whatever ``overwrite`` says), or that exists already
    (unless ``overwrite``), before anything is written."""
    for path in outputs:
        for source in inputs:
            if os.path.exists(path) and _same_file(path, source):
                raise OutputError(f"refused to write {path}: it is an input of this export ({source}); choose "
                                  "another --out")
    for path in outputs:
        if path.exists() and not overwrite:
            raise OutputError(f"refused to overwrite {path}, which exists; choose another --out, or pass --overwrite")
        if path.is_dir():
            raise OutputError(f"refused to write {path}: it is a folder")


def export_task(task, out: str | Path, source: str = "", overwrite: bool = False) -> dict[str, Path]:
    """Write ``task``'s VGGT to ``out`` (.safetensors), task-only heads and the config beside it.

    Never writes over an input (``source``, the backbone's weights file, a tracker's weights file), and over an
    existing file only with ``overwrite``; checked before anything is written."""
    out = Path(out)
    if out.suffix != ".safetensors":
        raise ValueError(f"--out must end in .safetensors, got {out}")
    backbone = task.backbone
    inputs = [Path(p) for p in (source, backbone.weights_path, getattr(task, "tracker_weights", None)) if p]
    task_tensors = task.task_state_dict()
    paths = export_paths(out)
    check_outputs([paths["vggt"], paths["config"], *([paths["task"]] if task_tensors else [])], inputs, overwrite)
    tensors = backbone.reference_state_dict()
    if backbone.weights_path is not None:
        tensors = {**read_state_dict(backbone.weights_path), **tensors}
    metadata = {"format": "pt", "source_checkpoint": source, "base_weights": str(backbone.weights or "")}
    written = {"vggt": save_safetensors_atomic(out, tensors, metadata)}
    written["config"] = write_text_atomic(paths["config"], json.dumps(dataclasses.asdict(backbone.config), indent=2))
    if task_tensors:
        written["task"] = save_safetensors_atomic(paths["task"], task_tensors,
                                                  {**task.export_metadata(), "format": "pt",
                                                   "task": type(task).__qualname__})
    return written
