"""What a run prints (issue 26): no third-party noise, plain progress lines when stdout is not a terminal, a progress
bar without ``Epoch N/-2``, the backbone line naming a ``--ckpt_path`` checkpoint, and step numbers that agree
between checkpoint names and the CSV log."""

from __future__ import annotations

import csv
import re
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from test_hostile_inputs import cli
from test_recipes import fast_overrides
from vggt_ft.cli import main
from vggt_ft.progress import PlainProgress, StepProgressBar, main_metrics

STEPS = 4
NOISE = ("LeafSpec", "litlogger", "seamless cloud logging", "anonymous setting", "/-2", "UserWarning",
         "FutureWarning")


@pytest.fixture(scope="module")
def nvs_run(tmp_path_factory):
    """``vggt-ft fit nvs`` for 4 tiny steps in a subprocess whose stdout is a pipe (not a terminal), with the
    recipe's kind of loggers (wandb offline, CSV), a learning-rate monitor and checkpoints named by step."""
    root = tmp_path_factory.mktemp("progress")
    run = root / "run"
    small = {"image_size": 28, "num_scenes": 4}
    overrides = fast_overrides(root, steps=STEPS, extra={
        "trainer.val_check_interval": 2, "trainer.enable_progress_bar": True,
        "trainer.logger": [{"class_path": "vggt_ft.loggers.WandbLogger", "init_args": {"save_dir": str(run)}},
                           {"class_path": "vggt_ft.loggers.CSVLogger", "init_args": {"save_dir": str(run)}}],
        "trainer.callbacks": [{"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                               "init_args": {"dirpath": str(run / "checkpoints"), "filename": "{step}",
                                             "save_last": True}},
                              {"class_path": "lightning.pytorch.callbacks.LearningRateMonitor",
                               "init_args": {"logging_interval": "step"}}],
        "data.init_args.batch_size": 2, "data.init_args.train.init_args": small,
        "data.init_args.val.init_args": {**small, "num_scenes": 2}})
    result = cli(["fit", "nvs", overrides], cwd=root)
    assert result.returncode == 0, (result.stdout + result.stderr)[-3000:]
    return run, result


def test_a_run_prints_no_third_party_noise(nvs_run):
    _, result = nvs_run
    out = result.stdout + result.stderr
    for noise in NOISE:
        assert noise not in out, f"{noise!r} in the output:\n{out[-3000:]}"
    # Our own warnings are one line each (NVS metrics without LPIPS where torchvision is missing), no source line.
    for line in out.splitlines():
        assert not re.match(r"\s+self\.\w+ = ", line), f"a warning's source line: {line!r}"
    assert "weights random init" in result.stdout, "a fit from scratch says its backbone is random init"


def test_plain_progress_lines_when_stdout_is_not_a_terminal(nvs_run):
    _, result = nvs_run
    lines = result.stdout.splitlines()
    assert f"training {STEPS} steps: a line every 1 step" in lines
    steps = [int(m.group(1)) for line in lines
             if (m := re.fullmatch(rf"step (\d+)/{STEPS}  epoch \d+  train_loss [-\d.e+]+  [\d.e+-]+ steps/s", line))]
    assert steps == list(range(1, STEPS + 1)), result.stdout[-3000:]
    validations = [line for line in lines if line.startswith("validation at step ")]
    assert [v.split(":")[0] for v in validations] == ["validation at step 2", "validation at step 4"]
    assert all(re.search(r"val/loss [\d.]+ .*val/psnr [\d.]+", v) for v in validations), validations
    assert not any("val/loss/" in v or "val/num_" in v for v in validations), "loss terms and counts are not main"
    assert any(re.fullmatch(rf"trained {STEPS} steps in \d+:\d\d:\d\d \(to step {STEPS}\)", x) for x in lines)


def test_checkpoint_step_and_csv_steps_agree(nvs_run):
    run, _ = nvs_run
    named = {int(m.group(1)) for p in (run / "checkpoints").glob("*.ckpt") if (m := re.search(r"step=(\d+)", p.name))}
    assert named == {STEPS}, sorted(p.name for p in (run / "checkpoints").iterdir())
    (metrics,) = run.glob("csv/version_*/metrics.csv")
    rows = list(csv.DictReader(metrics.open()))
    assert int(rows[-1]["step"]) == STEPS, rows[-1]

    def steps(key: str) -> list[int]:
        return sorted(int(r["step"]) for r in rows if r.get(key))

    # The N-th step's loss and learning rate, and the validation after it, are all rows of step N.
    assert steps("train/loss") == list(range(1, STEPS + 1))
    lr = next(k for k in rows[0] if k.startswith("lr-"))
    assert steps(lr) == list(range(1, STEPS + 1))
    assert steps("val/psnr") == [2, STEPS]


def test_predict_says_its_weights_come_from_the_checkpoint(nvs_run, tmp_path, monkeypatch, capsys):
    run, _ = nvs_run
    monkeypatch.chdir(tmp_path)
    images = tmp_path / "scene"
    images.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(images / f"view_{i}.png"), rng.integers(0, 255, (40, 60, 3), dtype=np.uint8))
    ckpt = run / "checkpoints" / "last.ckpt"
    assert main(["predict", "nvs", f"--ckpt_path={ckpt}", "--trainer.logger=false",
                 f"--trainer.default_root_dir={tmp_path / 'out'}",
                 "--data.init_args.predict=vggt_ft.tasks.nvs.NVSPredictImages",
                 f"--data.init_args.predict.init_args.images={images}",
                 "--data.init_args.predict.init_args.image_size=28",
                 "--data.init_args.predict.init_args.orbit_frames=2"]) == 0
    out = capsys.readouterr().out
    (line,) = [x for x in out.splitlines() if x.startswith("vggt-ft backbone:")]
    assert "random init" not in line and f"weights from the checkpoint {ckpt}" in line, line


# -- the pieces, without a run -------------------------------------------------------------------------------------
def _bar(max_steps: int, max_epochs: int | None) -> StepProgressBar:
    bar = StepProgressBar()
    bar._trainer = SimpleNamespace(max_steps=max_steps, max_epochs=max_epochs, num_training_batches=64)
    return bar


def test_the_bar_of_a_step_bounded_run_counts_its_steps():
    bar = _bar(500, -1)  # Lightning's max_epochs when only max_steps is set
    assert bar._get_train_description(7).strip() == "Epoch 7, steps"
    assert bar.total_train_batches == 500
    unbounded = _bar(-1, -1)
    assert unbounded._get_train_description(7).strip() == "Epoch 7"
    assert unbounded.total_train_batches == 64
    assert _bar(500, 3)._get_train_description(1).strip() == "Epoch 1/2"  # Lightning's, with an epoch bound


def test_plain_progress_aims_at_about_twenty_lines(capsys):
    trainer = SimpleNamespace(max_steps=500, max_epochs=-1, global_step=0, log_every_n_steps=10)
    progress = PlainProgress()
    progress.on_train_start(trainer, None)
    assert progress.interval == 25
    assert capsys.readouterr().out == "training 500 steps: a line every 25 steps\n"
    resumed = PlainProgress(every_n_steps=7)
    resumed.on_train_start(SimpleNamespace(**{**vars(trainer), "global_step": 300}), None)
    assert resumed.interval == 7
    assert capsys.readouterr().out == "training from step 300 to 500: a line every 7 steps\n"
    with pytest.raises(ValueError, match="every_n_steps"):
        PlainProgress(every_n_steps=0)


def test_main_metrics_leave_out_loss_terms_and_counts():
    metrics = {"val/loss": 0.5, "val/loss/mse": 0.5, "val/num_scenes": 4.0, "val/psnr": 20.0, "train/loss": 1.0}
    assert main_metrics(metrics) == {"val/loss": 0.5, "val/psnr": 20.0}
