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
from pathlib import Path

from vggt_ft.backbone.weights import read_state_dict
from vggt_ft.checkpointing import CheckpointError, load_checkpoint_file, loading_source, resolve_class
from vggt_ft.io import save_safetensors_atomic, write_text_atomic


def load_task(checkpoint: str | Path, map_location: str = "cpu"):
    """The task module a ``vggt-ft fit`` checkpoint was written by, rebuilt from the recipe config inside it.

    Both reads are ``weights_only=True``: a checkpoint is data, never code.
    """
    from vggt_ft.lightning_cli import import_tasks
    from vggt_ft.tasks.base import TaskModule

    checkpoint = Path(checkpoint)
    # Memory-mapped: this only peeks at the config, so a full fine-tuning checkpoint is not read twice.
    hparams = load_checkpoint_file(checkpoint, mmap=True).get("hyper_parameters") or {}
    if not isinstance(hparams, dict) or "_class_path" not in hparams:
        raise ValueError(f"{checkpoint} holds no recipe config (it was not written by `vggt-ft fit`): load it with "
                         "YourTask.load_from_checkpoint(path, backbone=...) and call vggt_ft.export.export_task")
    import_tasks()
    # The recipe's own task class: TaskModule.load_from_checkpoint would build the bare base class, which has
    # none of a task's own modules (NVS's ray embedding and RGB head) and refuses their tensors.
    cls = resolve_class(hparams["_class_path"])
    if cls is None or not issubclass(cls, TaskModule):
        raise CheckpointError(f"{checkpoint} was written by the task {hparams['_class_path']!r}, which is not a "
                              "vggt-ft task of this installation")
    token = loading_source.set(str(checkpoint))
    try:
        return cls.load_from_checkpoint(checkpoint, map_location=map_location, weights_only=True)
    except RuntimeError as err:
        if "state_dict" not in str(err):
            raise
        lines = [line.strip() for line in str(err).strip().splitlines() if line.strip()]
        raise CheckpointError(f"{checkpoint} does not fit its task: " + "; ".join(lines[:3])[:1500]) from None
    finally:
        loading_source.reset(token)


def export_checkpoint(checkpoint: str | Path, out: str | Path) -> dict[str, Path]:
    """Write the VGGT of a ``vggt-ft fit`` checkpoint to ``out`` (.safetensors); returns the files by kind."""
    return export_task(load_task(checkpoint), out, source=str(checkpoint))


def export_task(task, out: str | Path, source: str = "") -> dict[str, Path]:
    """Write ``task``'s VGGT to ``out`` (.safetensors), task-only heads and the config beside it."""
    out = Path(out)
    if out.suffix != ".safetensors":
        raise ValueError(f"--out must end in .safetensors, got {out}")
    backbone = task.backbone
    tensors = backbone.reference_state_dict()
    if backbone.weights_path is not None:
        tensors = {**read_state_dict(backbone.weights_path), **tensors}
    metadata = {"format": "pt", "source_checkpoint": source, "base_weights": str(backbone.weights or "")}
    written = {"vggt": save_safetensors_atomic(out, tensors, metadata)}
    written["config"] = write_text_atomic(out.with_name(out.stem + ".config.json"),
                                          json.dumps(dataclasses.asdict(backbone.config), indent=2))
    task_tensors = task.task_state_dict()
    if task_tensors:
        written["task"] = save_safetensors_atomic(out.with_name(out.stem + ".task.safetensors"), task_tensors,
                                                  {"format": "pt", "task": type(task).__qualname__})
    return written
