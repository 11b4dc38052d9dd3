"""Every paper preset trains one step at the size it is for: each documented ``vggt-ft fit ... configs/paper/X.yaml``
command, as tests/test_documented_commands.py runs it (the same fixtures in each dataset's released layout, read
small; CPU float32), but with the VGGT-1B config kept and random VGGT-1B weights from one shared file instead of the
tiny VGGT, the preset's own trainable policy, optimiser and heads, in a process of its own.

What the CPU still cannot take is listed per preset in :data:`FULL_SIZE` (the tracker's input resolution, LPIPS's
weights, CoTracker2's released weights). No checkpoint is written (a 1B model with AdamW state is ~15 GB on disk) and
no validation runs: the case checks a finite training loss at step 0 and the backbone's parameter count. Peak memory
and step time of the same commands: ``python benchmarks/presets_full_size.py`` (the numbers in each preset's header).
"""

from __future__ import annotations

import csv
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO
from test_documented_commands import (CPU, DESCRIBED, Context, Described, Runner, at, phase_flags, small_flags,
                                      yaml_value)

pytestmark = pytest.mark.slow

# Per preset, what a CPU test still replaces (the backbone stays VGGT-1B; see the module docstring).
FULL_SIZE = {
    # CoTracker2 at its full width and depth, random (its released weights are not shipped), run at 56 x 56 instead
    # of 384 x 512 (VGGT at 378 x 518 would be ~1000 tokens a frame: minutes a step on a CPU; 56 is the least its
    # 4-level correlation pyramid takes), on clips of 6 frames (the Kubric fixture's; it needs more than half its
    # window of 8).
    "configs/paper/tracking-kubric.yaml": {"model.init_args.tracker_weights": None,
                                           "model.init_args.tracker.model_resolution": [56, 56],
                                           "data.init_args.train.init_args.seq_len": 6},
    # LPIPS needs the VGG16 ImageNet weights, which are not shipped.
    "configs/paper/nvs-gso.yaml": {"model.init_args.loss.init_args.perceptual_weight": 0.0},
}
# One training step, logged; nothing written but the CSV log.
ONE_STEP = {"trainer.max_steps": 1, "trainer.limit_val_batches": 0, "trainer.num_sanity_val_steps": 0,
            "trainer.val_check_interval": None, "trainer.check_val_every_n_epoch": None,
            "trainer.log_every_n_steps": 1, "trainer.enable_checkpointing": False, "trainer.callbacks": [],
            "trainer.logger": [{"class_path": "lightning.pytorch.loggers.CSVLogger",
                                "init_args": {"save_dir": ".", "name": "csv"}}]}
VGGT_1B_PARAMETERS = 900_000_000  # the aggregator alone has ~0.9 B; every preset's backbone holds it
# The subprocess reports its own peak resident memory (kB on Linux) as its last stderr line.
_PEAK = ("import resource, sys; from vggt_ft.cli import main; code = main(sys.argv[1:]); "
         "print('peak_rss_kb', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr); sys.exit(code)")


def preset_fits() -> dict[str, Described]:
    """The documented fit command of each paper preset: the first of its own header, else the first elsewhere."""
    fits: dict[str, list[Described]] = {}
    for described in DESCRIBED.values():
        if isinstance(described, Described) and described.kind == "fit" and not described.continues:
            for path in described.configs:
                name = str(path.relative_to(REPO.resolve()))
                if name.startswith("configs/paper/"):
                    fits.setdefault(name, []).append(described)
    return {name: min(found, key=lambda d: not d.command.where.startswith(name + ":"))
            for name, found in sorted(fits.items())}


PRESETS = preset_fits()


def full_size_flags(described: Described, weights: Path) -> dict:
    """The backbone (and a label-free teacher) from the random VGGT-1B ``weights``, and :data:`FULL_SIZE`."""
    flags = {}
    for module in ("backbone", "teacher"):  # a label-free teacher is VGGT-1B as well
        key = f"model.init_args.{module}.init_args"
        node = at(described.config, key)
        if isinstance(node, dict):
            assert node.get("config") == "vggt-1b", f"{described.command.where}: {module} is not VGGT-1B"
            flags[f"{key}.weights"] = str(weights)
    for path in described.configs:
        flags.update(FULL_SIZE.get(str(path.relative_to(REPO.resolve())), {}))
    return flags


def full_size_argv(runner: Runner, described: Described, weights: Path) -> list[str]:
    """The documented command's words with the documented-commands substitutions, then this file's flags."""
    ctx = Context()
    ctx.data_roots = runner._fixture_roots(described)
    argv = runner.documented_argv(described, ctx)
    extra = {**CPU, **small_flags(described), **phase_flags(described), **full_size_flags(described, weights),
             **ONE_STEP}
    return argv + [f"--{key}={yaml_value(value)}" for key, value in extra.items()]


def run_full_size(argv: list[str], folder: Path) -> tuple[subprocess.CompletedProcess, float | None]:
    """``vggt-ft ARGV`` in a process of its own in ``folder``: the process and its peak memory in GB."""
    done = subprocess.run([sys.executable, "-c", _PEAK, *argv], cwd=folder, capture_output=True, text=True)
    peak = re.findall(r"^peak_rss_kb (\d+)$", done.stderr, re.M)
    return done, (int(peak[-1]) * 1024 / 1e9 if peak else None)


_WRITE_RANDOM_VGGT_1B = """
import sys, torch
from safetensors.torch import save_file
from vggt_ft.backbone.config import VGGTConfig
from vggt_ft.backbone.model import VGGT
torch.manual_seed(0)
state = {k: v.to(torch.bfloat16) for k, v in VGGT(VGGTConfig.resolve("vggt-1b")).state_dict().items()}
save_file(state, sys.argv[1])
"""


def write_random_vggt_1b(path: Path) -> Path:
    """Random VGGT-1B weights (all heads, seed 0) as one bfloat16 safetensors file (~2.5 GB; loading casts), written
    by a process of its own: the 7 GB it takes are not kept by this one while the presets run."""
    subprocess.run([sys.executable, "-c", _WRITE_RANDOM_VGGT_1B, str(path)], check=True)
    return path


@pytest.fixture(scope="module")
def vggt_1b(tmp_path_factory) -> Path:
    return write_random_vggt_1b(tmp_path_factory.mktemp("vggt-1b") / "model.safetensors")


@pytest.fixture(scope="module")
def runner(tmp_path_factory) -> Runner:
    return Runner(tmp_path_factory.mktemp("full-size"))


def test_every_paper_preset_has_a_documented_fit():
    presets = {str(p.relative_to(REPO)) for p in (REPO / "configs" / "paper").glob("*.yaml")}
    assert presets == set(PRESETS), sorted(presets ^ set(PRESETS))


@pytest.mark.parametrize("preset", list(PRESETS))
def test_paper_preset_trains_a_step_at_vggt_1b_size(preset, runner, vggt_1b):
    described = PRESETS[preset]
    folder = runner.folder(f"{preset}-{described.command.where}")
    done, peak = run_full_size(full_size_argv(runner, described, vggt_1b), folder)
    report = f"{described.command.where}:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    assert done.returncode == 0, report
    trained = re.search(r"vggt-ft backbone: ([\d,]+) of ([\d,]+) parameters train", done.stdout + done.stderr)
    assert trained and int(trained.group(2).replace(",", "")) > VGGT_1B_PARAMETERS, report
    logs = sorted(folder.glob("csv/version_*/metrics.csv"))
    assert logs, report
    losses = [float(r["train/loss"]) for r in csv.DictReader(logs[-1].open()) if r.get("train/loss")]
    assert losses and all(math.isfinite(v) for v in losses), (losses, report)
    print(f"{preset}: one step at VGGT-1B size, peak {peak:.1f} GB")
