"""The LightningCLI behind ``vggt-ft fit|validate|test|predict``.

Recipes are LightningCLI configs: ``model`` (a :class:`~vggt_ft.tasks.base.TaskModule` subclass with its
``backbone``), ``data`` (a LightningDataModule) and ``trainer``. Unknown keys, wrong types and missing files
are parse errors that name the key path and exit with status 2 (jsonargparse's behaviour).

What the framework needs is set here, not in each recipe (:data:`TRAINER_DEFAULTS`): ``SceneDataModule`` shards
batches itself (``use_distributed_sampler: false``), loggers are Weights & Biases (offline by default) and CSV, and
every output folder left unset derives from the one run folder ``trainer.default_root_dir`` (loggers write there,
``ModelCheckpoint`` to ``<run>/checkpoints``, prediction writers to ``<run>/predictions``).

Before anything is built (model, logger, a step), :meth:`VGGTLightningCLI.before_instantiate_classes` checks what
the run will read and write: the trainer's numbers, ``--ckpt_path`` (readable, a checkpoint of this recipe's task),
every output folder (writable) and the data's folders (the data module's ``--data.root`` and the like copied into
every split's datasets, :func:`fill_data_roots`). A run that fails before it trains removes the output folders it
created if they are still empty.
"""

from __future__ import annotations

import difflib
import importlib
import inspect
import os
import pickle
import re
import sys
import warnings
from pathlib import Path
from typing import Any

from lightning.pytorch import LightningDataModule
from jsonargparse import ArgumentError
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI

import vggt_ft.sharding  # noqa: F401  (registers --trainer.strategy=fsdp2)
from vggt_ft.checkpoint_trust import (checkpoint_model_config, machine_settings, refuse_new_imports, registered_task,
                                     restore_machine_settings)
from vggt_ft.checkpointing import (CheckpointError, check_task_matches, load_checkpoint_file, resolve_class,
                                   task_class_path)
from vggt_ft.errors import InputError, OutputError, VggtFtError
from vggt_ft.tasks.base import TaskModule

# Imported so that recipes may name their classes briefly (``class_path: GeometryTask``).
TASK_PACKAGES = ("vggt_ft.tasks.geometry", "vggt_ft.tasks.nvs", "vggt_ft.tasks.tracking", "vggt_ft.tasks.fisheye",
                 "vggt_ft.tasks.dynamic", "vggt_ft.tasks.priors")

TRAINER_DEFAULTS: dict[str, Any] = {
    "use_distributed_sampler": False,  # SceneDataModule shards every split across ranks itself
    "check_val_every_n_epoch": None,   # recipes validate every val_check_interval steps, across epochs
    "log_every_n_steps": 10,
    "logger": [{"class_path": "vggt_ft.loggers.WandbLogger"}, {"class_path": "vggt_ft.loggers.CSVLogger"}],
}
# Where an output folder left unset goes, below the run folder: (init_args key, subfolder).
OUTPUT_DIRS = {"logger": [("save_dir", "")], "callbacks": [("dirpath", "checkpoints"), ("output_dir", "predictions"),
                                                            ("out_dir", "predictions")]}
CHECKPOINT_ALIASES = ("last", "best", "hpc", "registry")


def import_tasks() -> None:
    for name in TASK_PACKAGES:
        importlib.import_module(name)


PACKAGE_DIR = str(Path(__file__).resolve().parent)


def _raised_by_us(err: BaseException) -> bool:
    tb = err.__traceback__
    last = None
    while tb is not None:
        last, tb = tb, tb.tb_next
    return last is not None and os.path.realpath(last.tb_frame.f_code.co_filename).startswith(PACKAGE_DIR)


def user_error(err: BaseException) -> BaseException | None:
    """The error a user should read, if ``err`` is (or wraps) one raised by vggt-ft's own checks: a
    :class:`~vggt_ft.errors.VggtFtError` wherever it was raised, or a ``ValueError`` / ``OSError`` / ``KeyError`` /
    refused pickle raised in our code (the older checks, not yet moved to the base class). jsonargparse wraps
    errors raised while building recipe classes in its own, burying the message.

    Only explicit causes and unsuppressed contexts are followed: an error raised ``from None`` hides the
    lower-level one it replaced (e.g. an allow-list's ``KeyError``) on purpose.
    """
    from vggt_ft.data.module import DataError

    seen = set()
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        if isinstance(err, DataError) and not _raised_by_us(err):
            # Re-raised by a DataLoader worker: torch puts the worker's traceback in the message; keep its last line.
            lines = [line for line in str(err).strip().splitlines() if line.strip()]
            return DataError(lines[-1].split("DataError: ", 1)[-1] if lines else str(err))
        if isinstance(err, VggtFtError) or (
                isinstance(err, (ValueError, OSError, KeyError, pickle.UnpicklingError)) and _raised_by_us(err)):
            return err
        err = err.__cause__ or (None if err.__suppress_context__ else err.__context__)
    return None


# -- preflight checks ---------------------------------------------------------------------------------------------
def _get(node: Any, key: str, default: Any = None) -> Any:
    if node is None:
        return default
    if isinstance(node, dict):
        return node.get(key, default)
    return getattr(node, key, default)


def _set(node: Any, key: str, value: Any) -> None:
    if isinstance(node, dict):
        node[key] = value
    else:
        setattr(node, key, value)


def check_writable_dir(path: str | os.PathLike, what: str) -> None:
    """``path`` is, or can be made, a writable folder; nothing is created here."""
    path = Path(path).expanduser().absolute()
    probe = path
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        raise NotADirectoryError(f"{what} {path}: {probe} is a file, not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise PermissionError(f"{what} {path}: {probe} is not writable")


def check_new_run(trainer: Any, ckpt_path: Any, overwrite: bool = False) -> None:
    """``vggt-ft fit`` into a run folder whose checkpoint folder holds an earlier run's checkpoints, not resuming
    it: refused (Lightning would write ``last-v1.ckpt`` beside the earlier ``last.ckpt``, and every ``--ckpt_path
    <run>/checkpoints/last.ckpt`` would load the earlier run), or with ``overwrite`` those ``*.ckpt`` files (and
    sharded checkpoint folders) are removed first; any other folder of that name is an error. Only the first
    process of a node checks (DDP starts the others once the run is under way)."""
    if ckpt_path not in (None, "") or int(os.environ.get("LOCAL_RANK", 0)) or int(os.environ.get("NODE_RANK", 0)):
        return
    folders = {Path(_get(init_args, key)).expanduser().absolute() for _, init_args, key, _ in _output_slots(trainer)
               if key == "dirpath" and isinstance(_get(init_args, key), (str, os.PathLike))
               and "://" not in str(_get(init_args, key))}
    earlier = [path for folder in sorted(folders) for path in sorted(folder.glob("*.ckpt"))]
    if not earlier:
        return
    if overwrite:
        from vggt_ft.sharded_checkpoint import only_its_own_files, remove_sharded

        foreign = [p for p in earlier if p.is_dir() and not p.is_symlink() and not only_its_own_files(p)]
        if foreign:
            raise OutputError(f"{foreign[0]}: a folder that is not a checkpoint of this toolkit; --overwrite removes "
                              "checkpoints only (files, and sharded checkpoint folders of their own files)")
        for path in earlier:
            if path.is_dir() and not path.is_symlink():
                remove_sharded(path)
            else:
                path.unlink()
        print(f"vggt-ft fit: --overwrite: removed the earlier run's {len(earlier)} checkpoint(s) in "
              f"{earlier[0].parent}", file=sys.stderr)
        return
    names = ", ".join(p.name for p in earlier[:4]) + (", ..." if len(earlier) > 4 else "")
    raise OutputError(f"{earlier[0].parent} holds the checkpoints of an earlier run ({names}): resume it with "
                      "--ckpt_path last, give this run another --trainer.default_root_dir, or pass --overwrite to "
                      "start over (removes those checkpoints)")


def new_folders(folders: list[str]) -> list[Path]:
    """For each of ``folders`` that does not exist yet, its outermost missing folder: what this run creates."""
    out = []
    for folder in folders:
        path = Path(folder).expanduser().absolute()
        if path.exists():
            continue
        while not path.parent.exists():
            path = path.parent
        if path not in out:
            out.append(path)
    return out


def remove_empty_folders(tops: list[Path]) -> None:
    """The folders in ``tops`` (which this run created) and below them removed where they hold no file: a run that
    stops before it trains leaves no empty run folder behind (a folder holding anything stays)."""
    for top in tops:
        if not top.is_dir() or top.is_symlink():
            continue
        for folder, _, _ in os.walk(top, topdown=False):  # children first
            try:
                os.rmdir(folder)
            except OSError:
                pass  # not empty: it holds what the run wrote


def check_trainer(trainer: Any) -> None:
    """Trainer numbers Lightning would only reject mid-setup (or silently misuse)."""
    def integer(key: str, low: int, allow_none: bool = True) -> None:
        value = _get(trainer, key)
        if value is None and allow_none:
            return
        if not isinstance(value, int) or isinstance(value, bool) or value < low:
            raise ValueError(f"trainer.{key} must be an integer >= {low}{' (-1: no limit)' if low == -1 else ''}, "
                             f"got {value!r}")

    integer("max_steps", -1, allow_none=False)
    integer("max_epochs", -1)
    integer("min_steps", 0)
    integer("log_every_n_steps", 0)
    integer("accumulate_grad_batches", 1)
    interval = _get(trainer, "val_check_interval")
    if isinstance(interval, (int, float)) and not isinstance(interval, bool):
        if interval <= 0:
            raise ValueError(f"trainer.val_check_interval must be > 0 (steps, or a fraction of an epoch), got "
                             f"{interval!r}")
        if isinstance(interval, float) and _get(trainer, "check_val_every_n_epoch") is None:
            # A fraction of an epoch needs epochs to count in; the framework's default (None) is for step counts.
            _set(trainer, "check_val_every_n_epoch", 1)
    # Anything else (a duration string, timedelta or dict) is Lightning's to check.


# Callbacks that only log to the trainer's loggers, and refuse to start without one.
LOGGING_CALLBACKS = ("LearningRateMonitor",)


def drop_logging_callbacks_without_logger(trainer: Any) -> None:
    """``trainer.logger: false`` (no logger at all): leave out the recipe's callbacks that only log to loggers
    (``LearningRateMonitor`` would stop the run), saying so, instead of Lightning's traceback."""
    logger = _get(trainer, "logger")
    if not (logger is False or (isinstance(logger, (list, tuple)) and not logger)):
        return
    callbacks = _items(_get(trainer, "callbacks"))
    dropped = [c for c in callbacks if str(_get(c, "class_path", "")).rsplit(".", 1)[-1] in LOGGING_CALLBACKS]
    if dropped:
        _set(trainer, "callbacks", [c for c in callbacks if c not in dropped])
        names = ", ".join(sorted({str(_get(c, "class_path")).rsplit(".", 1)[-1] for c in dropped}))
        print(f"vggt-ft: trainer.logger is false, so {names} (it logs to a logger) is left out", file=sys.stderr)


def _items(value: Any) -> list:
    """A logger / callbacks setting as a list (one class may be given alone)."""
    if value is None or isinstance(value, bool):
        return []
    return list(value) if isinstance(value, (list, tuple)) else [value]


def _join(root: str, sub: str) -> str:
    if not sub:
        return root
    return root.rstrip("/") + "/" + sub if "://" in root else str(Path(root) / sub)


def _run_folder(trainer: Any) -> str:
    root = str(_get(trainer, "default_root_dir") or os.getcwd())
    return root if "://" in root else os.path.expanduser(root)


def _output_slots(trainer: Any):
    """``(what, init_args, key, subfolder)`` for every output-folder argument of the trainer's loggers and callbacks
    that the class has (the one walk :func:`derive_output_dirs` and :func:`output_dirs` share)."""
    for field, keys in OUTPUT_DIRS.items():
        for i, item in enumerate(_items(_get(trainer, field))):
            init_args = _get(item, "init_args")
            if init_args is None:
                continue
            for key, sub in keys:
                if key in init_args if isinstance(init_args, dict) else hasattr(init_args, key):
                    yield f"trainer.{field}[{i}] ({_get(item, 'class_path', '?')}) {key}", init_args, key, sub


def derive_output_dirs(trainer: Any) -> None:
    """Fill every logger / callback output folder left unset from ``trainer.default_root_dir``.

    Only classes whose folder may be ``None`` take part (``vggt_ft.loggers``, ``ModelCheckpoint``, our prediction
    writers); Lightning's own CSV / TensorBoard loggers require a ``save_dir`` of their own.
    """
    root = _run_folder(trainer)
    for _, init_args, key, sub in _output_slots(trainer):
        if _get(init_args, key) is None:
            _set(init_args, key, _join(root, sub))


def output_dirs(trainer: Any) -> list[tuple[str, str]]:
    """``(what, folder)`` for every local folder the run writes to."""
    out = [("trainer.default_root_dir", _run_folder(trainer))]
    for what, init_args, key, _ in _output_slots(trainer):
        value = _get(init_args, key)
        if isinstance(value, (str, os.PathLike)) and "://" not in str(value):
            out.append((what, os.path.expanduser(str(value))))
    return [(what, folder) for what, folder in out if "://" not in folder]


def _dataset_class(node: Any) -> type | None:
    """The class of a recipe's dataset node; for a wrapper (a dataset whose ``takes_frame_count`` is a property
    that asks the dataset it wraps, such as ``FisheyeViews``), the wrapped dataset's class."""
    cls = resolve_class(_get(node, "class_path"))
    while cls is not None and isinstance(inspect.getattr_static(cls, "takes_frame_count", None), property):
        node = _get(_get(node, "init_args"), "dataset")
        cls = resolve_class(_get(node, "class_path"))
    return cls


def check_data(data: Any) -> None:
    """A ``SceneDataModule``'s numbers and frame protocol, from the recipe, before the model is built (jsonargparse
    builds the model first)."""
    from vggt_ft.data.module import SceneDataModule, check_args

    cls = resolve_class(_get(data, "class_path"))
    init = _get(data, "init_args")
    if cls is None or not issubclass(cls, SceneDataModule) or init is None:
        return
    splits = {s: _dataset_class(_get(init, s)) for s in ("train", "val", "test")}
    check_args(splits["train"], splits["val"], splits["test"], frames=_get(init, "frames", (2, 24)),
               max_images=_get(init, "max_images", 48), batch_size=_get(init, "batch_size", 1),
               eval_frames=_get(init, "eval_frames"), num_workers=_get(init, "num_workers", 0))


SPLITS = ("train", "val", "test", "predict")


def _init_items(init: Any) -> list[tuple[str, Any]]:
    if isinstance(init, dict):
        return list(init.items())
    return list(vars(init).items()) if init is not None and hasattr(init, "__dict__") else []


def _dataset_nodes(node: Any, where: str):
    """``(key, node, class)`` for a recipe's dataset node and every class node inside its init args (a wrapper's
    ``dataset``, a ``SceneMixture``'s ``datasets``), outermost first."""
    if node is None or _get(node, "class_path") is None:
        return
    yield where, node, resolve_class(_get(node, "class_path"))
    for key, value in _init_items(_get(node, "init_args")):
        for i, item in enumerate(value if isinstance(value, (list, tuple)) else [value]):
            inner = f"{where}.init_args.{key}" + (f"[{i}]" if isinstance(value, (list, tuple)) else "")
            yield from _dataset_nodes(item, inner)


def _check_folder(value: Any, what: str) -> None:
    if "://" in str(value):
        return
    path = Path(str(value))
    if not path.exists():
        raise InputError(f"{what} {value}: the folder does not exist")
    if not path.is_dir():
        raise InputError(f"{what} {value}: not a folder (a file)")


def fill_data_roots(data: Any) -> None:
    """``SceneDataModule``'s roots (``--data.root DIR``, ...) copied into every split's datasets that declare them
    (``data_roots``, :mod:`vggt_ft.data.roots`) and leave them unset, before anything is built; then every root is
    checked: a given folder that does not exist, a dataset's required folder still unset and a module root no dataset
    of the run takes (a data preset left out: the recipe's synthetic data would train silently) are errors here,
    before the model (and its weights from the Hub) is built."""
    from vggt_ft.data.module import SceneDataModule
    from vggt_ft.data.roots import EVAL_ROOT, EVAL_SPLITS, MODULE_ROOTS

    cls = resolve_class(_get(data, "class_path"))
    init = _get(data, "init_args")
    if cls is None or not issubclass(cls, SceneDataModule) or init is None:
        return
    given = {name: _get(init, name) for name in (*MODULE_ROOTS, EVAL_ROOT)}
    for name, value in given.items():
        if value is not None:
            _check_folder(value, f"--data.{name}")
    taken, readers = set(), []
    for split in SPLITS:
        for where, node, dataset in _dataset_nodes(_get(init, split), f"data.init_args.{split}"):
            roots = getattr(dataset, "data_roots", None) or {}
            args = _get(node, "init_args")
            if not roots:
                continue
            readers.append(f"{split}: {dataset.__name__}")
            if args is None:
                args = {}
                _set(node, "init_args", args)
            if any(_get(args, own) is not None for own in getattr(dataset, "own_folders", ())):
                taken.update(roots.values())  # it names its folders itself (e.g. ColmapScenes roots)
                continue
            for arg, source in roots.items():
                if source == "root" and split in EVAL_SPLITS and given[EVAL_ROOT] is not None:
                    source = EVAL_ROOT
                taken.add(source)
                value = _get(args, arg)
                if value is None and given[source] is not None:
                    _set(args, arg, given[source])
                elif value is None and MODULE_ROOTS.get(source, MODULE_ROOTS["root"])[1]:
                    raise InputError(f"{where}.init_args.{arg} ({dataset.__name__}) is not set: give the folder with "
                                     f"--data.{source} DIR")
                elif value is not None and value != given[source]:
                    _check_folder(value, f"{where}.init_args.{arg}")
    unused = [name for name, value in given.items() if value is not None and name not in taken]
    if unused:
        datasets = ", ".join(readers) or "none of this run's datasets reads a folder"
        raise InputError(f"--data.{unused[0]} {given[unused[0]]}: no dataset of this run takes it ({datasets}); "
                         "add the data preset that reads it (configs/data/*.yaml)")


def check_ckpt_path(ckpt_path: str | None, model_class_path: str | None) -> dict | None:
    """A ``--ckpt_path`` file must be a readable checkpoint of this recipe's task (read memory-mapped, with
    ``weights_only=True``); returns it, or ``None`` for an alias (``last``, ``best``) or a remote URL."""
    if ckpt_path in (None, "") or str(ckpt_path) in CHECKPOINT_ALIASES or "://" in str(ckpt_path) \
            or str(ckpt_path).startswith("registry"):
        return None
    checkpoint = load_checkpoint_file(ckpt_path, mmap=True)
    cls = resolve_class(model_class_path)
    if cls is not None:
        check_task_matches(checkpoint, cls, str(ckpt_path))
    return checkpoint


class VGGTArgumentParser(LightningArgumentParser):
    """LightningCLI's parser, reporting a bad command line as ``vggt-ft <command>: error: ...`` first, with the
    nearest option for an unknown one, instead of a screenful of usage before the one line that matters."""

    command = "fit"  # the vggt-ft command being parsed, set by build_lightning

    def error(self, message: str, ex: Exception | None = None):
        if not self.exit_on_error:
            return super().error(message, ex)
        parser = getattr(ex, "subcommand_parser", None) or self
        command = self.command
        text = " ".join(str(message).split())
        hint = ""
        unknown = re.search(r"unrecognized arguments: (--[\w.-]+)", text)
        if unknown:
            options = [o for o in getattr(parser, "_option_string_actions", {}) if o.startswith("--")]
            close = difflib.get_close_matches(unknown.group(1), options, n=1, cutoff=0.6)
            hint = f"; did you mean {close[0]}?" if close else ""
        elif re.search(r"NestedArg\(key='[^']*', val='None'\)", text):
            # jsonargparse hands `null` on to an init arg two classes deep as the string 'None'
            hint = ("\n(a null given to a flag inside a class's init_args reaches the parser as the string 'None': set "
                    "it in a YAML layered on the recipe, or give the whole class in one flag, e.g. "
                    "--data.init_args.test='{class_path: ..., init_args: {resize: null}}')")
        sys.stderr.write(f"vggt-ft {command}: error: {text[:2000]}{hint}\n(vggt-ft {command} RECIPE --help lists every "
                         "option)\n")
        sys.exit(2)


class VGGTLightningCLI(LightningCLI):
    """LightningCLI with the framework's trainer defaults, derived output folders and preflight checks."""

    def __init__(self, *args, recipes: list[str] | None = None, overwrite: bool = False, **kwargs) -> None:
        self.recipes = list(recipes or [])
        self.overwrite = overwrite
        self.new_folders: list[Path] = []  # output folders this run creates (set before anything is built)
        kwargs.setdefault("trainer_defaults", TRAINER_DEFAULTS)
        kwargs.setdefault("parser_class", VGGTArgumentParser)
        # No prefix matching: `--trainer.max_step=2` is a typo to report, not `max_steps`.
        kwargs.setdefault("parser_kwargs", {"allow_abbrev": False, **{command: {"allow_abbrev": False}
                                                                      for command in self.subcommands()}})
        try:
            super().__init__(*args, **kwargs)
        except BaseException:
            remove_empty_folders(self.new_folders)  # a loggers' or Lightning's makedirs before the failure
            raise

    def before_instantiate_classes(self) -> None:
        config = self.config[self.subcommand] if self.subcommand else self.config
        trainer = _get(config, "trainer")
        check_trainer(trainer)
        drop_logging_callbacks_without_logger(trainer)
        derive_output_dirs(trainer)
        folders = output_dirs(trainer)
        self.new_folders = new_folders([folder for _, folder in folders])
        for what, folder in folders:
            check_writable_dir(folder, what)
        fill_data_roots(_get(config, "data"))
        check_data(_get(config, "data"))
        if self.subcommand == "fit":  # last: --overwrite removes files, only once everything else is known good
            check_new_run(trainer, _get(config, "ckpt_path"), self.overwrite)

    def _parse_ckpt_path(self) -> None:
        """Lightning's: the model config is updated from the hyper-parameters a ``--ckpt_path`` checkpoint holds (so
        the task is rebuilt as it was trained). Here the file is checked first (readable, safe, of this recipe's
        task: otherwise Lightning would swap in the checkpoint's task and run it on this recipe's data) and read
        once, memory-mapped, and its config is data (:mod:`vggt_ft.checkpoint_trust`): its classes are ones already
        loaded, nothing is imported while it is parsed, and what is the machine's (weights file, cache folder) or the
        command's (the task's ``evaluation_hparams``: how it is evaluated, not what was trained, e.g. tracking's
        TAP-Vid protocol) is left out of the update, so ``vggt-ft test ... configs/paper/tapvid-table8.yaml
        --ckpt_path ...`` evaluates in the preset's protocol, with the recipe's weights and cache."""
        subcommand = self.config.get("subcommand")
        if not subcommand:
            return
        config = self.config[subcommand]
        ckpt_path = config.get("ckpt_path")
        if str(ckpt_path) == "best" and subcommand != "fit":
            raise ValueError(f"--ckpt_path best means the best checkpoint of a fit in this same process; for "
                             f"`vggt-ft {subcommand}` give its file (e.g. <run>/checkpoints/best-*.ckpt) or `last`")
        checkpoint = check_ckpt_path(ckpt_path, _get(config.get("model"), "class_path"))
        if checkpoint is None:
            return
        hparams = checkpoint.get("hyper_parameters")
        recorded = hparams.get("_class_path") if isinstance(hparams, dict) else None
        recipe_task = resolve_class(_get(config.get("model"), "class_path"))  # the recipe's: the user's choice
        mine = machine_settings(config.get("model"))
        parsers = [self.parser, *self.parser._subcommands_action._name_parser_map.values()] \
            if getattr(self.parser, "_subcommands_action", None) else [self.parser]
        exits = [p.exit_on_error for p in parsers]
        try:
            for p in parsers:
                p.exit_on_error = False  # a config that does not fit is the checkpoint's error, said in one line
            with refuse_new_imports(str(ckpt_path)):
                drop = getattr(registered_task(recorded) or recipe_task, "evaluation_hparams", ())
                task, hparams = checkpoint_model_config(checkpoint, str(ckpt_path), drop=drop)
                if not hparams and task is None:
                    return
                if task is not None:
                    hparams = {"class_path": task_class_path(task), "dict_kwargs": hparams}
                self.config = self.parser.parse_object({subcommand: {"model": hparams}}, self.config)
            # Whatever shape the checkpoint gave them in, the machine's paths are the command's.
            restore_machine_settings(self.config[subcommand].get("model"), mine)
        except ArgumentError as err:
            raise CheckpointError(f"{ckpt_path}: the recipe config it keeps does not fit this recipe or this vggt-ft "
                                  f"version: {' '.join(str(err).split())[:600]}") from None
        finally:
            for p, value in zip(parsers, exits):
                p.exit_on_error = value

    def instantiate_classes(self) -> None:
        from vggt_ft.console import weights_from_checkpoint

        config = self.config[self.subcommand] if self.subcommand else self.config
        with weights_from_checkpoint(_get(config, "ckpt_path")):  # the backbone's line names it, not "random init"
            super().instantiate_classes()
        self.model.recipe = self.recipes

    def instantiate_trainer(self, **kwargs: Any):
        """Lightning's, with :func:`vggt_ft.progress.default_callbacks` (progress display, step numbering) added to
        the recipe's callbacks."""
        from vggt_ft.progress import default_callbacks

        trainer = self._get(self.config_init, "trainer", default={})
        extra = default_callbacks(trainer)
        if extra and "callbacks" not in kwargs:
            kwargs["callbacks"] = [*_items(_get(trainer, "callbacks")), *extra]
        return super().instantiate_trainer(**kwargs)


def recipe_paths(argv: list[str]) -> list[str]:
    return [argv[i + 1] for i, a in enumerate(argv[:-1]) if a == "--config"]


def build_lightning(argv: list[str], command: str | None = None, **kwargs) -> "VGGTLightningCLI | None":
    """LightningCLI on ``argv`` (``[subcommand, --config, recipe.yaml, ...]``), seeded as every command is (so
    random-init weights agree between commands); ``kwargs`` go to it (``run=False``: build only). ``None`` after
    printing a user error as ``vggt-ft {command}: error: ...`` (``command``: default ``argv[0]``)."""
    import_tasks()
    # The arguments are passed explicitly (recipes expanded), and LightningCLI warns when sys.argv holds others too.
    # sys.argv itself must stay: Lightning's DDP launcher starts the other ranks by re-running it.
    warnings.filterwarnings("ignore", message="LightningCLI's args parameter is intended to run from within Python")
    from vggt_ft.console import quiet_noise

    quiet_noise()  # Lightning's LeafSpec deprecation and litlogger tip left out; our own warnings as one line
    VGGTArgumentParser.command = command or argv[0]
    try:
        return VGGTLightningCLI(TaskModule, LightningDataModule, subclass_mode_model=True, subclass_mode_data=True,
                                args=argv, seed_everything_default=0, recipes=recipe_paths(argv), **kwargs)
    except Exception as err:  # noqa: BLE001 - re-raised unless it is one of ours
        cause = user_error(err)
        if cause is None or os.environ.get("VGGT_FT_TRACEBACK"):
            raise
        print(f"vggt-ft {command or argv[0]}: error: {cause}\n(set VGGT_FT_TRACEBACK=1 for the traceback)",
              file=sys.stderr)
        return None


def run_lightning(argv: list[str], overwrite: bool = False) -> int:
    """Run LightningCLI on ``argv`` (``[subcommand, --config, recipe.yaml, ...]``); 2 on a user error.
    ``overwrite``: ``fit`` may start over in a run folder holding an earlier run's checkpoints."""
    return 0 if build_lightning(argv, save_config_kwargs={"overwrite": True}, overwrite=overwrite) is not None else 2
