"""What a checkpoint from a stranger may decide: values, never code, folders or files to delete.

A Lightning checkpoint written by ``vggt-ft fit`` keeps the recipe's model config (``hyper_parameters``: class
paths and arguments), our record of the task class (``vggt_ft_task``) and the callbacks' state (``callbacks``:
``ModelCheckpoint``'s file paths). Read naively, each of these carries authority: a class path is imported (its
module's code runs), a machine's cache folder is created and written, and a restored ``last_model_path`` is
removed, recursively, at the next save. Here each is reduced to data:

- Classes: a checkpoint's task is matched by name against task classes already imported (the toolkit's own, and
  any the user's recipe or command named, which the recipe's parse imported), never by importing what the file
  says (:func:`registered_task`). Every other class path in its config must name a class already loaded
  (:func:`loaded_class`), and the config is parsed under :class:`refuse_new_imports`, so no module is imported
  while a checkpoint's values are read (jsonargparse imports whatever a ``class_path`` names).
- Machine-specific settings (a class's ``machine_hparams``: the backbone's weights file and cache folder, the
  tracker's weights file) are dropped from the checkpoint's config, and set back to the command's after the merge
  whatever shape the checkpoint gave them in (:func:`restore_machine_settings`): they come from the command and
  recipe. (``vggt-ft export`` has no recipe: it reads the weights file a checkpoint records, if it is a file here.)
- Callback paths: ``ModelCheckpoint``'s restored paths are kept only where they resolve (symlinks and ``..``
  resolved) to a file inside that callback's own folder (:func:`confine_callback_paths`).

This covers the CLI (``fit`` / ``validate`` / ``test`` / ``predict --ckpt_path``, ``export``) and
:func:`vggt_ft.export.load_task`. ``TaskModule.load_from_checkpoint`` is Lightning's (it allow-lists the task class
and instantiator, but builds nested classes as the file says): use ``load_task`` for a checkpoint from a stranger.
"""

from __future__ import annotations

import contextlib
import importlib.abc
import inspect
import os
import sys
import warnings
from typing import Any

from vggt_ft.errors import InputError

# ModelCheckpoint's state entries that name files (Lightning 2.x): restored on resume, and removed when superseded.
CALLBACK_PATH_KEYS = ("best_model_path", "kth_best_model_path", "last_model_path")


class UntrustedCheckpointError(InputError):
    """A checkpoint asks for something only the user's command or recipe may choose (code to import)."""


def loaded_class(class_path: Any) -> type | None:
    """The class a dotted ``class_path`` (``module.Qualname``) names among the modules already imported, else
    ``None``. Never imports: reads ``sys.modules`` only."""
    if not isinstance(class_path, str) or "." not in class_path:
        return None
    parts = class_path.split(".")
    for split in range(len(parts) - 1, 0, -1):  # the longest imported module prefix, then attributes (nested classes)
        module = sys.modules.get(".".join(parts[:split]))
        if module is None:
            continue
        obj: Any = module
        for name in parts[split:]:
            # Static lookup: getattr would run a module's __getattr__, which may import (numpy's and torch's do).
            obj = inspect.getattr_static(obj, name, None)
            if obj is None:
                return None
        return obj if isinstance(obj, type) else None
    return None


def _subclasses(cls: type) -> list[type]:
    out, todo = [], [cls]
    while todo:
        for sub in todo.pop().__subclasses__():
            if sub not in out:
                out.append(sub)
                todo.append(sub)
    return out


def registered_task(name: Any) -> type | None:
    """The task class a checkpoint names (``module.Qualname``, the public path such as
    ``vggt_ft.tasks.geometry.GeometryTask``, or a bare class name), among :class:`~vggt_ft.tasks.base.TaskModule`
    subclasses already imported: the toolkit's tasks, and those a recipe or command named. Never imports."""
    from vggt_ft.lightning_cli import import_tasks
    from vggt_ft.tasks.base import TaskModule

    if not isinstance(name, str) or not name:
        return None
    import_tasks()  # the toolkit's own modules, named by us, not by the file
    tasks = [TaskModule, *_subclasses(TaskModule)]
    for cls in tasks:
        if f"{cls.__module__}.{cls.__qualname__}" == name:
            return cls
    cls = loaded_class(name)
    if cls in tasks:
        return cls
    if "." not in name:
        named = [c for c in tasks if c.__name__ == name]
        if len(named) == 1:
            return named[0]
    return None


class RefusedImport(ImportError):
    """An import refused by :func:`refuse_new_imports`. An ``ImportError``, so a library probing for an optional
    module (``try: import attrs``) carries on as if it were absent."""


class _RefuseImports(importlib.abc.MetaPathFinder):
    def __init__(self, source: str) -> None:
        self.source = source
        self.refused: list[str] = []

    def find_spec(self, fullname, path=None, target=None):
        # Consulted only for modules not imported yet: everything already loaded resolves without this finder.
        self.refused.append(fullname)
        raise RefusedImport(f"{self.source}: refused to import {fullname!r} while reading its recipe config: a "
                            "checkpoint never chooses code to import", name=fullname)


@contextlib.contextmanager
def refuse_new_imports(source: str):
    """No module may be imported inside this block (one already imported may be used): for reading a checkpoint's
    config, whose class paths jsonargparse would otherwise import. (The class paths themselves are checked first,
    by :func:`checkpoint_model_config`; this is the backstop for any other way a value could name a module.)

    Yields the list of module names refused so far."""
    finder = _RefuseImports(source)
    sys.meta_path.insert(0, finder)
    try:
        yield finder.refused
    finally:
        sys.meta_path.remove(finder)


def _accepts(cls: type) -> tuple[set[str], bool]:
    """The init argument names of ``cls`` (following ``**kwargs`` up its bases, as jsonargparse does), and
    whether it takes any name at all (``**kwargs`` reaching ``object`` or a plain function)."""
    names: set[str] = set()
    for base in cls.__mro__:
        init = base.__dict__.get("__init__")
        if init is None:
            continue
        if base is object:
            return names, False
        try:
            params = inspect.signature(init).parameters.values()
        except (TypeError, ValueError):
            return names, True
        names |= {p.name for p in params if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)} - {"self"}
        if not any(p.kind is p.VAR_KEYWORD for p in params):
            return names, False
    return names, False


def _check_arguments(cls: type, args: dict, field: str, source: str) -> None:
    names, open_ended = _accepts(cls)
    unknown = sorted(k for k in args if k not in names)
    if unknown and not open_ended:
        raise InputError(f"{source}: {field} sets {', '.join(repr(k) for k in unknown)}, which "
                         f"{cls.__qualname__} of this vggt-ft version does not take (the checkpoint was written by "
                         f"another version?); it takes {', '.join(sorted(names))}")


def _clean_node(node: Any, field: str, source: str) -> Any:
    """A copy of one config value with every ``class_path`` checked (loaded, never imported) and each class's
    ``machine_hparams`` dropped from its ``init_args``."""
    if isinstance(node, list):
        return [_clean_node(v, f"{field}[{i}]", source) for i, v in enumerate(node)]
    if not isinstance(node, dict):
        return node
    node = {k: _clean_node(v, f"{field}.{k}", source) for k, v in node.items()}
    class_path = node.get("class_path")
    if class_path is None:
        return node
    if not isinstance(class_path, str):
        raise InputError(f"{source}: {field}.class_path must be a string, got {type(class_path).__name__}")
    cls = loaded_class(class_path)
    if cls is None and "." in class_path:
        raise UntrustedCheckpointError(
            f"{source}: {field}.class_path is {class_path!r}, which is not a class vggt-ft has loaded; a checkpoint "
            "never chooses code to import: name the class in your recipe or on the command line")
    init_args = node.get("init_args")
    if cls is not None and isinstance(init_args, dict):
        _check_arguments(cls, init_args, f"{field}.init_args", source)
        node["init_args"] = {k: v for k, v in init_args.items() if k not in getattr(cls, "machine_hparams", ())}
    return node


def checkpoint_model_config(checkpoint: dict, source: str, drop: tuple[str, ...] = ()) -> tuple[type | None, dict]:
    """The task class and model config (``hyper_parameters`` without ``_class_path`` / ``_instantiator``) a
    checkpoint keeps, as data: its task a :func:`registered_task`, every nested class path already loaded, unknown
    arguments refused, and machine-specific settings (each class's ``machine_hparams``) and ``drop`` left out.

    ``(None, {...})`` for a checkpoint whose config names no task class (plain Lightning's ``save_hyperparameters``).
    """
    hparams = checkpoint.get("hyper_parameters")
    if not isinstance(hparams, dict):
        return None, {}
    hparams = dict(hparams)
    instantiator = hparams.pop("_instantiator", None)
    if instantiator is not None and instantiator not in ("lightning.pytorch.cli.instantiate_module",
                                                         "pytorch_lightning.cli.instantiate_module"):
        raise UntrustedCheckpointError(f"{source}: hyper_parameters._instantiator names {instantiator!r}; a "
                                       "checkpoint never chooses code to run")
    class_path = hparams.pop("_class_path", None)
    task = None
    if class_path is not None:
        task = registered_task(class_path)
        if task is None:
            raise UntrustedCheckpointError(
                f"{source} was written by the task {class_path!r}, which is not a task of this vggt-ft installation "
                "nor one your recipe names; a checkpoint never chooses code to import: give the recipe of its task")
    hparams = {k: v for k, v in hparams.items()
               if k not in drop and k not in getattr(task, "machine_hparams", ())}
    if task is not None:
        _check_arguments(task, hparams, "hyper_parameters", source)
    return task, {k: _clean_node(v, f"hyper_parameters.{k}", source) for k, v in hparams.items()}


def _class_nodes(node: Any, path: tuple = ()):
    """``(path, node)`` for every class node (``class_path`` and ``init_args``) of a parsed jsonargparse config,
    at any depth, ``node`` itself included."""
    from jsonargparse import Namespace

    if isinstance(node, Namespace):
        children = vars(node)  # the direct children (keys() lists every nested key, dotted)
        if isinstance(children.get("class_path"), str) and isinstance(children.get("init_args"), Namespace):
            yield path, node
        for key, value in children.items():
            yield from _class_nodes(value, (*path, key))
    elif isinstance(node, list):
        for i, item in enumerate(node):
            yield from _class_nodes(item, (*path, i))


def _machine_keys(node) -> tuple[str, ...]:
    cls = loaded_class(node.get("class_path"))
    return tuple(getattr(cls, "machine_hparams", ())) if cls is not None else ()


def machine_settings(config: Any) -> dict[tuple, Any]:
    """``{(node path..., key): value}`` of every machine-specific init argument (a class's ``machine_hparams``) in
    a parsed config (a jsonargparse ``Namespace``, e.g. the recipe's ``model``)."""
    return {(*path, key): node.init_args.get(key) for path, node in _class_nodes(config)
            for key in _machine_keys(node) if key in node.init_args}


def restore_machine_settings(config: Any, settings: dict[tuple, Any]) -> None:
    """Set every machine-specific init argument of ``config`` (parsed, after a checkpoint's values were merged in,
    in whatever shape it gave them: short class names, flat dicts, ``dict_kwargs``) back to ``settings`` (from
    :func:`machine_settings` of the command's config), or to ``None`` where the command had none."""
    for path, node in _class_nodes(config):
        extra = vars(node).get("dict_kwargs")  # passed to the class as they are, when it is built
        for key in _machine_keys(node):
            if isinstance(extra, dict):
                extra.pop(key, None)
            if key in node.init_args:
                node.init_args[key] = settings.get((*path, key))


def _inside(path: str, folder: str) -> bool:
    """A checkpoint inside ``folder``: a file, or a sharded checkpoint folder holding only its own files."""
    from vggt_ft.sharded_checkpoint import only_its_own_files

    real, root = os.path.realpath(path), os.path.realpath(folder)
    if real == root or os.path.commonpath([real, root]) != root:
        return False
    return not os.path.isdir(real) or only_its_own_files(real)


def rebase_moved_folder(state: dict, folder: str) -> None:
    """A ``ModelCheckpoint`` state written in another folder (``state["dirpath"]``), resumed from a checkpoint inside
    ``folder``: the run folder was moved or copied. Its paths are renamed into ``folder`` (same file names) and its
    ``dirpath`` set to ``folder``, so Lightning restores them: else it restores none, and writes ``last-v1.ckpt``
    beside the moved ``last.ckpt``, which every ``--ckpt_path <run>/checkpoints/last.ckpt`` would then load.
    Only call it when the checkpoint being resumed lies inside ``folder`` (the folder is the resumed run's own)."""
    old = state.get("dirpath")
    if not isinstance(old, str) or not old or os.path.realpath(old) == os.path.realpath(folder):
        return

    def moved(path):
        if not isinstance(path, str) or not path or os.path.dirname(path) != old.rstrip("/\\"):
            return path
        return os.path.join(folder, os.path.basename(path))

    for name in CALLBACK_PATH_KEYS:
        state[name] = moved(state.get(name))
    best = state.get("best_k_models")
    if isinstance(best, dict):
        state["best_k_models"] = {moved(p): v for p, v in best.items()}
    state["dirpath"] = folder


def confine_callback_paths(checkpoint: dict, callbacks: list, source: str) -> list[str]:
    """Drop every ``ModelCheckpoint`` path in ``checkpoint["callbacks"]`` that is not a file inside the folder of
    the callback that will restore it (Lightning removes a superseded ``last_model_path`` / k-th best
    recursively, checking only the path's text); a state no callback of this run restores loses its paths too.
    Returns the paths dropped (each also warned about)."""
    states = checkpoint.get("callbacks")
    if not isinstance(states, dict):
        return []
    folders = {getattr(cb, "state_key", None): getattr(cb, "dirpath", None) for cb in callbacks}
    dropped = []
    for key, state in states.items():
        if not isinstance(state, dict):
            continue
        folder = folders.get(key)
        if folder and _inside(source, str(folder)):
            rebase_moved_folder(state, str(folder))
        for name in CALLBACK_PATH_KEYS:
            path = state.get(name)
            if isinstance(path, str) and path and not (folder and _inside(path, str(folder))):
                state[name] = ""
                dropped.append(path)
        best = state.get("best_k_models")
        if isinstance(best, dict):
            keep = {p: v for p, v in best.items() if isinstance(p, str) and folder and _inside(p, str(folder))}
            dropped += [str(p) for p in best if p not in keep]
            state["best_k_models"] = keep
    for path in dropped:
        warnings.warn(f"{source}: its callback state names {path}, which is not a checkpoint inside this run's "
                      "checkpoint folder: dropped (a run only ever replaces or removes files of its own folders)")
    return dropped
