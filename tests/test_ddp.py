"""Every recipe trains and validates under 2-process DDP on CPU (gloo), and its synced validation metrics equal
the single-process values on the same weights and data.

Parametrized over ``recipes/*.yaml``: a new recipe is covered by adding the file.
"""

from __future__ import annotations

import csv
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO
from test_recipes import PHASES, RECIPES, fast_overrides

# Per-scene means summed in another order across ranks: float64 means agree to ~1e-12, float32 to ~1e-6.
REL_TOL = 1e-6


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    # A cluster's or launcher's variables would make Lightning pick their environment instead of spawning 2 ranks.
    launcher = ("SLURM_", "MASTER_", "TORCHELASTIC_", "PMI_", "OMPI_")
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(launcher) and k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "NODE_RANK", "GROUP_RANK")}
    env.update({"PYTHONPATH": str(REPO / "tests"), "WANDB_MODE": "offline", "HF_HUB_OFFLINE": "1",
                "OMP_NUM_THREADS": "1"})
    return subprocess.run([sys.executable, "-m", "vggt_ft.cli", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=900)


def _last_val_metrics(run: Path) -> dict[str, float]:
    rows = [r for f in sorted(run.glob("csv/version_*/metrics.csv")) for r in csv.DictReader(f.open())]
    metrics: dict[str, float] = {}
    for row in rows:
        for key, value in row.items():
            if key.startswith("val/") and value not in ("", None):
                metrics[key] = float(value)
    return metrics


@pytest.mark.parametrize("recipe", RECIPES, ids=lambda p: p.stem)
def test_recipe_trains_and_validates_under_ddp_with_synced_metrics(recipe, tmp_path):
    # All validation scenes (no batch limit), so both runs see the same data.
    overrides = fast_overrides(tmp_path / "ddp", steps=2,
                               extra={"trainer.limit_val_batches": 1.0, **PHASES.get(recipe.stem, {})})
    ddp = _run(["fit", str(recipe), overrides, "--trainer.strategy=ddp", "--trainer.devices=2",
                "--trainer.accelerator=cpu"], cwd=tmp_path)
    assert ddp.returncode == 0, ddp.stderr[-3000:]
    assert "distributed_backend=gloo" in ddp.stderr + ddp.stdout
    checkpoint = tmp_path / "ddp" / "run" / "checkpoints" / "last.ckpt"
    assert checkpoint.is_file()
    distributed = _last_val_metrics(tmp_path / "ddp" / "run")

    single_overrides = fast_overrides(tmp_path / "single", steps=2, extra={"trainer.limit_val_batches": 1.0})
    single = _run(["validate", str(recipe), single_overrides, f"--ckpt_path={checkpoint}",
                   "--trainer.devices=1"], cwd=tmp_path)
    assert single.returncode == 0, single.stderr[-3000:]
    alone = _last_val_metrics(tmp_path / "single" / "run")

    metric_keys = {k for k in alone if not k.startswith("val/loss")}  # batch-mean losses depend on the sharding
    assert metric_keys, f"no validation metric logged: {sorted(alone)}"
    assert metric_keys <= set(distributed), f"DDP did not log {sorted(metric_keys - set(distributed))}"
    for key in sorted(metric_keys):
        a, b = alone[key], distributed[key]
        if key.endswith(("num_scenes", "num_images", "count")):
            assert a == b, f"{key}: {b} under DDP vs {a} alone"
        else:
            assert math.isclose(a, b, rel_tol=REL_TOL, abs_tol=1e-9), f"{key}: {b} under DDP vs {a} alone"
