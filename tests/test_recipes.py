"""Every recipe parses, prints its config and fits a few steps on CPU; bad recipes fail naming the key.

Parametrized over ``recipes/*.yaml``, so a new recipe is covered by adding the file.
"""

from __future__ import annotations

import csv
import inspect

import pytest
import yaml

from conftest import REPO
from vggt_ft.checkpointing import resolve_class
from vggt_ft.cli import RECIPES_DIR, builtin_recipes, expand_recipes, main, resolve_recipe
from vggt_ft.tasks.base import TaskModule

RECIPES = sorted((REPO / "recipes").glob("*.yaml"))
# Recipes whose training changes phase after some steps, the change brought within a test's few steps so that
# every phase runs: tracking trains its features alone first (feature_warmup_steps), then the tracker.
PHASES = {"tracking": {"model.init_args.feature_warmup_steps": 1,
                       "model.init_args.lr_scheduler.init_args.restarts": [1]}}


# Per recipe: evaluation settings (its task's ``evaluation_hparams``) given to `vggt-ft validate --ckpt_path`, each
# unlike what its checkpoint holds.
EVALUATION = {
    "dynamic": {"auc_thresholds": [5, 30], "video_depth_align": "scale_shift", "log_images_every_n_epochs": 2},
    "fisheye": {"auc_thresholds": [5, 30], "log_images_every_n_epochs": 2},
    "geometry": {"auc_thresholds": [5, 30], "log_images_every_n_epochs": 2},
    "priors": {"eval_priors": ["intrinsics"], "auc_thresholds": [5, 30], "log_images_every_n_epochs": 2},
    "nvs": {"target_chunk_size": 1, "max_logged_scenes": 1, "log_images_every_n_epochs": 2},
    "tracking": {"eval_iters": 2, "visibility_threshold": 0.7, "eval_protocol": "single_point", "support_grid": 3,
                 "max_frames_per_chunk": 4, "num_example_frames": 2, "log_images_every_n_epochs": 2},
}


def phase_flags(recipe) -> list[str]:
    """:data:`PHASES` of ``recipe`` as command-line flags."""
    return [f"--{key}={value}" for key, value in PHASES.get(recipe.stem, {}).items()]


def fast_overrides(tmp_path, steps: int = 2, extra: dict | None = None):
    """A YAML layered over a recipe: a few steps, one validation batch, CSV logs under ``tmp_path``."""
    trainer = {"max_steps": steps, "val_check_interval": steps, "check_val_every_n_epoch": None,
               "limit_val_batches": 1, "log_every_n_steps": 1, "enable_progress_bar": False,
               "default_root_dir": str(tmp_path / "run"),
               "logger": [{"class_path": "lightning.pytorch.loggers.CSVLogger",
                           "init_args": {"save_dir": str(tmp_path / "run"), "name": "csv"}}],
               "callbacks": [{"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                              "init_args": {"dirpath": str(tmp_path / "run" / "checkpoints"), "save_last": True}}]}
    config = {"trainer": trainer}
    for key, value in (extra or {}).items():
        node = config
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    tmp_path.mkdir(parents=True, exist_ok=True)
    path = tmp_path / "fast.yaml"
    path.write_text(yaml.safe_dump(config))
    return str(path)


def test_recipes_exist_and_resolve_by_name():
    assert RECIPES, "no recipes found"
    assert set(builtin_recipes()) == {p.stem for p in RECIPES}
    for recipe in RECIPES:
        assert resolve_recipe(recipe.stem).samefile(recipe)
        assert resolve_recipe(str(recipe)) == recipe


def test_positional_recipes_become_configs_in_order(tmp_path):
    extra = tmp_path / "more.yaml"
    extra.write_text("trainer: {max_steps: 1}\n")
    argv = expand_recipes(["fit", "geometry", str(extra), "--trainer.max_steps=3"])
    assert argv == ["fit", "--config", str(RECIPES_DIR / "geometry.yaml"), "--config", str(extra),
                    "--trainer.max_steps=3"]


@pytest.mark.parametrize("stem", sorted(PHASES))
def test_phase_overrides_change_what_their_recipe_sets(stem):
    recipe = yaml.safe_load((REPO / "recipes" / f"{stem}.yaml").read_text())
    for key, value in PHASES[stem].items():
        node = recipe
        for part in key.split("."):
            assert part in node, f"recipes/{stem}.yaml sets no {key}: the test override would change nothing"
            node = node[part]
        assert node != value


@pytest.mark.parametrize("recipe", RECIPES, ids=lambda p: p.stem)
def test_recipe_prints_its_config(recipe, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["fit", str(recipe), "--print_config"])
    assert exit_info.value.code in (0, None)
    config = yaml.safe_load(capsys.readouterr().out)
    assert config["model"]["class_path"].startswith("vggt_ft.tasks.")
    assert config["model"]["init_args"]["backbone"]["class_path"] == "vggt_ft.backbone.VGGTBackbone"


@pytest.mark.parametrize("recipe", RECIPES, ids=lambda p: p.stem)
def test_recipe_fits_a_few_steps_on_cpu(recipe, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["fit", str(recipe), fast_overrides(tmp_path, extra=PHASES.get(recipe.stem))]) == 0
    run = tmp_path / "run"
    assert (run / "checkpoints" / "last.ckpt").is_file()
    assert not list((run / "checkpoints").glob(".*.tmp")), "a temporary checkpoint file was left behind"
    (metrics,) = run.glob("csv/version_*/metrics.csv")
    rows = list(csv.DictReader(metrics.open()))
    assert any(r.get("train/loss") for r in rows), "no training loss was logged"
    assert any(k.startswith("val/") and r[k] for r in rows for k in r), "no validation metric was logged"
    assert list((run / "images").rglob("*.png")), "no example images were logged"
    # Every task's checkpoint exports (its task found among the toolkit's, never imported from what the file says).
    assert main(["export", str(run / "checkpoints" / "last.ckpt"), "--out", str(tmp_path / "m.safetensors")]) == 0
    assert (tmp_path / "m.safetensors").is_file() and (tmp_path / "m.config.json").is_file()


@pytest.mark.parametrize("recipe", RECIPES, ids=lambda p: p.stem)
def test_evaluation_settings_come_from_the_command_not_the_checkpoint(recipe, tmp_path, monkeypatch):
    """`vggt-ft validate / test --ckpt_path`: what was trained comes from the checkpoint's kept hyper-parameters,
    how to evaluate (the task's ``evaluation_hparams``) from the command (else e.g. the Table 8 preset's protocol or
    a user's AUC thresholds would be overridden by the checkpoint's)."""
    task_class = resolve_class(yaml.safe_load(recipe.read_text())["model"]["class_path"])
    evaluation = EVALUATION[recipe.stem]
    parameters = {name for cls in task_class.__mro__ if issubclass(cls, TaskModule)
                  for name in inspect.signature(cls.__init__).parameters}
    assert set(task_class.evaluation_hparams) <= parameters, "an evaluation_hparams name that is no init argument"
    assert evaluation and set(evaluation) <= set(task_class.evaluation_hparams)
    monkeypatch.chdir(tmp_path)
    built = []
    monkeypatch.setattr(TaskModule, "on_validation_start", lambda self: built.append(self), raising=False)
    fast = fast_overrides(tmp_path, steps=1, extra=PHASES.get(recipe.stem))
    assert main(["fit", str(recipe), fast]) == 0
    trained = dict(built[-1].hparams)
    assert all(trained.get(name) != value for name, value in evaluation.items()), "the test needs other values"
    flags = [f"--model.init_args.{name}={value}" for name, value in evaluation.items()]
    assert main(["validate", str(recipe), fast, "--ckpt_path", str(tmp_path / "run" / "checkpoints" / "last.ckpt"),
                 "--model.init_args.max_nonfinite_steps=7", *flags]) == 0
    evaluated = built[-1].hparams
    assert {name: evaluated[name] for name in evaluation} == evaluation  # the command's
    assert evaluated["max_nonfinite_steps"] == trained["max_nonfinite_steps"] != 7  # trained: the checkpoint's


@pytest.mark.parametrize("flag,needle", [
    ("--model.init_args.no_such_option=1", "no_such_option"),
    ("--trainer.max_steps=many", "max_steps"),
    ("--model.init_args.backbone.init_args.trainable=sideways", "trainable"),
])
def test_bad_recipe_values_exit_2_naming_the_key(flag, needle, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["fit", "geometry", flag])
    assert exit_info.value.code == 2
    assert needle in capsys.readouterr().err


def test_unknown_key_in_a_recipe_file_is_named(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("model:\n  init_args:\n    backbone:\n      init_args:\n        heds: [camera]\n")
    with pytest.raises(SystemExit) as exit_info:
        main(["fit", "geometry", str(bad)])
    assert exit_info.value.code == 2
    assert "heds" in capsys.readouterr().err


def test_missing_recipe_exits_2(capsys):
    assert main(["fit", "no-such-recipe"]) == 2
    assert "no-such-recipe" in capsys.readouterr().err
    assert main(["fit", "missing/file.yaml"]) == 2


PRESETS = sorted(p for p in (REPO / "configs").rglob("*.yaml") if p.parent.name != "backbone")


def _usage(preset):
    """The recipe a preset documents itself with: its first ``vggt-ft fit <recipe> ...`` comment line."""
    for line in preset.read_text().splitlines():
        words = line.lstrip("# ").split()
        if words[:2] == ["vggt-ft", "fit"] and len(words) > 2:
            return words[2]
    raise AssertionError(f"{preset} has no '# vggt-ft fit <recipe> ...' usage line")


@pytest.mark.parametrize("preset", PRESETS, ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_presets_layer_over_their_recipe(preset, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["fit", _usage(preset), str(preset), "--print_config"])
    assert exit_info.value.code in (0, None)
    assert yaml.safe_load(capsys.readouterr().out)["model"]["class_path"].startswith("vggt_ft.tasks.")


@pytest.mark.parametrize("recipe", RECIPES, ids=lambda p: p.stem)
def test_recipe_runs_as_shipped_with_its_loggers_and_callbacks(recipe, tmp_path, monkeypatch):
    """From an empty folder, by name, with the recipe's own loggers (wandb offline, CSV) and callbacks: two
    validations, example images, the best and the last checkpoint, all under the recipe's one run folder."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("WANDB_MODE", "offline")
    import wandb

    wandb.finish()  # an earlier in-process run would otherwise be reused (one process runs one CLI command)
    root = yaml.safe_load(recipe.read_text())["trainer"]["default_root_dir"]
    assert main(["fit", recipe.stem, "--trainer.max_steps=4", "--trainer.val_check_interval=2",
                 "--trainer.limit_val_batches=1", "--trainer.log_every_n_steps=1",
                 "--trainer.enable_progress_bar=false", *phase_flags(recipe)]) == 0
    wandb.finish()  # as the process's exit would: flushes the offline run file
    assert sorted(p.name for p in tmp_path.iterdir()) == ["runs"], "the run wrote outside its run folder"
    run = tmp_path / root
    assert (run / "checkpoints" / "last.ckpt").is_file()
    assert list((run / "checkpoints").glob("best-*.ckpt")), "the best checkpoint was not kept"
    (metrics,) = run.glob("csv/version_*/metrics.csv")
    rows = list(csv.DictReader(metrics.open()))
    val_steps = {r["step"] for r in rows for k in r if k.startswith("val/") and not k.startswith("val/loss") and r[k]}
    assert len(val_steps) >= 2, f"expected two validations, got steps {val_steps}"
    assert any(r.get("train/loss") for r in rows)
    assert len({p.name for p in (run / "images").rglob("*.png")}) >= 2, "example images of both validations"
    (wandb_run,) = run.glob("wandb/offline-run-*")
    assert list(wandb_run.glob("*.wandb")), "the wandb run holds no data"
    assert (run / "config.yaml").is_file()


@pytest.mark.parametrize("recipe", RECIPES, ids=lambda p: p.stem)
def test_recipe_runs_without_any_logger(recipe, tmp_path, monkeypatch, capsys):
    """`--trainer.logger=false` on a recipe as shipped: its callbacks that only log (LearningRateMonitor) are left
    out with a note, instead of Lightning's traceback."""
    monkeypatch.chdir(tmp_path)
    assert main(["fit", str(recipe), "--trainer.logger=false", "--trainer.max_steps=1",
                 "--trainer.val_check_interval=1", "--trainer.limit_val_batches=1", "--trainer.enable_progress_bar=false",
                 f"--trainer.default_root_dir={tmp_path / 'run'}", *phase_flags(recipe)]) == 0
    assert "LearningRateMonitor (it logs to a logger) is left out" in capsys.readouterr().err
    assert (tmp_path / "run" / "checkpoints" / "last.ckpt").is_file()


@pytest.mark.parametrize("spelling", ["null", "None", "none", ""])
def test_weights_null_on_the_command_line_is_random_init(spelling, tmp_path, monkeypatch):
    """jsonargparse hands `--...weights=null` over as the string "None": not a file name, random init."""
    monkeypatch.chdir(tmp_path)
    assert main(["fit", "geometry", fast_overrides(tmp_path, steps=1),
                 f"--model.init_args.backbone.init_args.weights={spelling}"]) == 0


@pytest.mark.parametrize("spelling", ["null", "None"])
def test_config_null_on_the_command_line_is_the_weights_architecture(spelling, tmp_path, monkeypatch):
    """`--...config=null` (the string "None" by then) takes the architecture the weights came with: the shipped
    tiny-synthetic's tiny into the nvs recipe, whose own config is tiny-p7."""
    import torch

    monkeypatch.chdir(tmp_path)
    assert main(["fit", "nvs", fast_overrides(tmp_path, steps=1),
                 f"--model.init_args.backbone.init_args.config={spelling}",
                 "--model.init_args.backbone.init_args.weights=tiny-synthetic"]) == 0
    state = torch.load(tmp_path / "run" / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert state["state_dict"]["backbone.model.aggregator.patch_embed.patch_embed.proj.weight"].shape[-1] == 14
