"""FSDP2 (``--trainer.strategy=fsdp2``, :mod:`vggt_ft.sharding`) under 2 CPU processes (gloo): it trains as DDP does,
each rank holding half of the parameters and optimiser moments, and its checkpoint is one file that exports and
loads like any other, and from which an interrupted run resumes to the uninterrupted run's weights.

Parametrized over ``recipes/*.yaml``: every task trains under it; the geometry recipe is compared with DDP.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import lightning.pytorch as L
import pytest
import torch

from test_ddp import _run
from test_recipes import PHASES, RECIPES, fast_overrides

GEOMETRY = next(r for r in RECIPES if r.stem == "geometry")


class ShardProbe(L.Callback):
    """Writes, per rank, the parameter and AdamW moment elements it holds (local shards) against the totals."""

    def on_train_end(self, trainer, module):
        def local(t):
            return t.to_local().numel() if hasattr(t, "to_local") else t.numel()

        moments = [v for state in trainer.optimizers[0].state.values() for k, v in state.items()
                   if k in ("exp_avg", "exp_avg_sq")]
        report = {"params_local": sum(local(p) for p in module.parameters()),
                  "params_total": sum(p.numel() for p in module.parameters()),
                  "moments_local": sum(local(v) for v in moments), "moments_total": sum(v.numel() for v in moments)}
        folder = Path(trainer.default_root_dir)
        (folder / f"shards-rank{trainer.global_rank}.json").write_text(json.dumps(report))


def _train_losses(run: Path) -> list[float]:
    rows = [r for f in sorted(run.glob("csv/version_*/metrics.csv")) for r in csv.DictReader(f.open())]
    return [float(r["train/loss"]) for r in rows if r.get("train/loss")]


def _fit(recipe: Path, folder: Path, strategy: str, cwd: Path, extra: dict | None = None):
    overrides = fast_overrides(folder, steps=3, extra={**PHASES.get(recipe.stem, {}), **(extra or {})})
    return _run(["fit", str(recipe), overrides, f"--trainer.strategy={strategy}", "--trainer.devices=2",
                 "--trainer.accelerator=cpu"], cwd=cwd)


def test_fsdp2_trains_as_ddp_does_with_half_the_state_per_rank_and_one_checkpoint_file(tmp_path):
    probe = {"trainer.callbacks": [
        {"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
         "init_args": {"dirpath": str(tmp_path / "fsdp" / "run" / "checkpoints"), "save_last": True}},
        {"class_path": "test_fsdp.ShardProbe"}]}
    fsdp = _fit(GEOMETRY, tmp_path / "fsdp", "fsdp2", tmp_path, probe)
    assert fsdp.returncode == 0, fsdp.stderr[-3000:]
    ddp = _fit(GEOMETRY, tmp_path / "ddp", "ddp", tmp_path)
    assert ddp.returncode == 0, ddp.stderr[-3000:]

    # Same data per rank, gradients averaged alike: the losses of every step and the weights after them agree
    # to float rounding (reduce-scatter and all-reduce sum in other orders).
    sharded, replicated = _train_losses(tmp_path / "fsdp" / "run"), _train_losses(tmp_path / "ddp" / "run")
    assert len(sharded) == len(replicated) == 3
    torch.testing.assert_close(torch.tensor(sharded), torch.tensor(replicated), rtol=1e-5, atol=1e-6)
    checkpoint = tmp_path / "fsdp" / "run" / "checkpoints" / "last.ckpt"
    assert checkpoint.is_file(), "FSDP2's checkpoint is one file (gathered on rank 0), not a folder of shards"
    a = torch.load(checkpoint, map_location="cpu", weights_only=False)["state_dict"]
    b = torch.load(tmp_path / "ddp" / "run" / "checkpoints" / "last.ckpt", map_location="cpu",
                   weights_only=False)["state_dict"]
    assert a.keys() == b.keys() and len(a) > 100
    for key in a:
        assert not hasattr(a[key], "to_local"), f"{key} was saved as a shard"
        torch.testing.assert_close(a[key], b[key], rtol=1e-4, atol=1e-6, msg=key)

    # Each rank holds about half of every parameter and AdamW moment (shards are padded to equal sizes).
    for rank in (0, 1):
        held = json.loads((tmp_path / "fsdp" / "run" / f"shards-rank{rank}.json").read_text())
        for kind in ("params", "moments"):
            share = held[f"{kind}_local"] / held[f"{kind}_total"]
            assert 0.45 < share < 0.55, (rank, kind, held)

    # The gathered checkpoint exports to reference-named weights as DDP's does (slim checkpoints included: the
    # tensors a checkpoint leaves out come from the weights it names).
    from safetensors.torch import load_file

    exports = {}
    for run in ("fsdp", "ddp"):
        out = tmp_path / "export" / f"{run}.safetensors"
        exported = _run(["export", str(tmp_path / run / "run" / "checkpoints" / "last.ckpt"), "--out", str(out)],
                        cwd=tmp_path)
        assert exported.returncode == 0, exported.stderr[-3000:]
        exports[run] = load_file(str(out))
    assert exports["fsdp"].keys() == exports["ddp"].keys() and len(exports["fsdp"]) > 100
    for key, value in exports["fsdp"].items():
        torch.testing.assert_close(value, exports["ddp"][key], rtol=1e-4, atol=1e-6, msg=key)


@pytest.mark.parametrize("recipe", [r for r in RECIPES if r.stem != "geometry"], ids=lambda p: p.stem)
def test_recipe_trains_under_fsdp2(recipe, tmp_path):
    done = _fit(recipe, tmp_path / "fsdp", "fsdp2", tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    losses = _train_losses(tmp_path / "fsdp" / "run")
    assert len(losses) == 3 and all(torch.isfinite(torch.tensor(losses))), losses
    assert (tmp_path / "fsdp" / "run" / "checkpoints" / "last.ckpt").is_file()


class RecordRestored(L.Callback):
    """At the start of training (after a resume has restored everything), writes the task's state dict and its
    optimiser's state (torch.optim's own layout) to ``out``: plain tensors, a run without FSDP."""

    def __init__(self, out: str) -> None:
        self.out = out

    def on_train_start(self, trainer, module):
        torch.save({"global_step": trainer.global_step, "state_dict": module.state_dict(),
                    "optimizer": trainer.optimizers[0].state_dict()}, self.out)


def _fsdp_resume_run(tmp_path: Path, name: str, crash_at: int | None = None, resume: bool = False,
                     sharded: bool = False):
    """test_training's resume run (the geometry recipe, its frozen aggregator: slim checkpoints; 9 steps, a
    checkpoint every 3) under FSDP2 on 2 ranks; ``sharded``: ``FSDP2Strategy(sharded_checkpoints=True)``."""
    from test_training import resume_run_argv

    strategy = {"class_path": "vggt_ft.sharding.FSDP2Strategy", "init_args": {"sharded_checkpoints": sharded}}
    argv = resume_run_argv(tmp_path / name, crash_at, resume, num_scenes=8, extra={"trainer.strategy": strategy})
    return _run([*argv, "--trainer.devices=2", "--trainer.accelerator=cpu"], cwd=tmp_path)


def _assert_same_state(a: dict, b: dict) -> None:
    assert a["global_step"] == b["global_step"] == 9
    assert a["state_dict"].keys() == b["state_dict"].keys()
    for key, value in a["state_dict"].items():
        torch.testing.assert_close(value, b["state_dict"][key], rtol=1e-5, atol=1e-7, msg=key)
    moments = list(zip(a["optimizer_states"][0]["state"].values(), b["optimizer_states"][0]["state"].values()))
    assert moments and len(moments) == len(a["optimizer_states"][0]["state"])
    for sa, sb in moments:
        torch.testing.assert_close(sa["exp_avg"], sb["exp_avg"], rtol=1e-5, atol=1e-8)
        torch.testing.assert_close(sa["exp_avg_sq"], sb["exp_avg_sq"], rtol=1e-5, atol=1e-10)


@pytest.mark.parametrize("sharded", [False, True], ids=["gathered", "sharded"])
def test_fsdp2_run_interrupted_and_resumed_ends_with_the_same_weights(tmp_path, sharded):
    """`fit --ckpt_path` under FSDP2 restores the checkpoint into the shards, optimiser moments included: a run
    killed at step 5 and resumed from its step-3 checkpoint ends where the uninterrupted run does. The recipe's
    checkpoints are slim (the frozen aggregator's tensors left out): Lightning's own FSDP loader refused them ("The
    model contains a key ... that does not exist in the loaded checkpoint").

    ``sharded``: checkpoints are folders, one safetensors shard per rank (each about half of every sharded tensor)
    and ``meta.ckpt``; put back together they equal the gathered run's checkpoint, and ``vggt-ft export`` reads
    them as it reads a file."""
    from safetensors import safe_open

    from vggt_ft.checkpointing import SLIM_KEY, load_checkpoint_file

    straight = _fsdp_resume_run(tmp_path, "straight", sharded=sharded)
    assert straight.returncode == 0, straight.stderr[-3000:]
    crashed = _fsdp_resume_run(tmp_path, "crashed", crash_at=5, sharded=sharded)
    assert crashed.returncode != 0 and "simulated crash" in crashed.stderr, crashed.stderr[-3000:]
    last = tmp_path / "crashed" / "checkpoints" / "last.ckpt"
    interrupted = load_checkpoint_file(last)
    assert interrupted["global_step"] == 3 and interrupted.get(SLIM_KEY), "expected a slim step-3 checkpoint"
    resumed = _fsdp_resume_run(tmp_path, "crashed", resume=True, sharded=sharded)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    a = load_checkpoint_file(tmp_path / "straight" / "checkpoints" / "last.ckpt")
    _assert_same_state(a, load_checkpoint_file(last))
    if not sharded:
        return
    folder = tmp_path / "straight" / "checkpoints" / "last.ckpt"
    assert folder.is_dir() and sorted(p.name for p in folder.iterdir()) == [
        "meta.ckpt", "rank-00000-of-00002.safetensors", "rank-00001-of-00002.safetensors"]
    assert not [p for p in folder.parent.iterdir() if p.name.startswith(".")], "a staging folder was left"
    meta = torch.load(folder / "meta.ckpt", weights_only=True)
    layout = meta["vggt_ft_sharded"]["tensors"]
    total = sum(torch.Size(info["shape"]).numel() for info in layout.values() if info["sharded"])
    for rank in (0, 1):
        with safe_open(str(folder / f"rank-0000{rank}-of-00002.safetensors"), framework="pt") as shard:
            held = sum(shard.get_slice(k).get_shape()[0] * torch.Size(layout[k]["shape"][1:]).numel()
                       for k in shard.keys() if layout[k]["sharded"])
        assert 0.45 < held / total < 0.55, (rank, held, total)
    # The same training, gathered into one file: the sharded checkpoint puts together to it.
    gathered = _fsdp_resume_run(tmp_path, "gathered", sharded=False)
    assert gathered.returncode == 0, gathered.stderr[-3000:]
    _assert_same_state(load_checkpoint_file(tmp_path / "gathered" / "checkpoints" / "last.ckpt"), a)
    out = tmp_path / "export" / "sharded.safetensors"
    exported = _run(["export", str(folder), "--out", str(out)], cwd=tmp_path)
    assert exported.returncode == 0, exported.stderr[-3000:]
    assert out.is_file()


def test_a_two_rank_sharded_checkpoint_resumes_in_one_process_without_fsdp(tmp_path):
    """A world size other than the one that wrote it: the step-3 sharded folder of a 2-rank FSDP2 run resumes in one
    process with the default strategy (training moved to one device), every tensor it holds and every AdamW moment
    restored as the shards hold them put together, and the run goes on to its last step."""
    from test_training import resume_run_argv
    from vggt_ft.checkpointing import load_checkpoint_file

    crashed = _fsdp_resume_run(tmp_path, "crashed", crash_at=5, sharded=True)
    assert crashed.returncode != 0 and "simulated crash" in crashed.stderr, crashed.stderr[-3000:]
    folder = tmp_path / "crashed" / "checkpoints" / "last.ckpt"
    assert folder.is_dir()
    saved = load_checkpoint_file(folder)
    assert saved["global_step"] == 3
    record = tmp_path / "restored.pt"
    argv = resume_run_argv(tmp_path / "crashed", resume=True, num_scenes=8,
                           callbacks=[{"class_path": "test_fsdp.RecordRestored", "init_args": {"out": str(record)}}])
    resumed = _run([*argv, "--trainer.devices=1", "--trainer.accelerator=cpu"], cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    restored = torch.load(record, weights_only=True)
    assert restored["global_step"] == 3
    for key, value in saved["state_dict"].items():
        torch.testing.assert_close(restored["state_dict"][key], value, rtol=0, atol=0, msg=key)
    want, got = saved["optimizer_states"][0]["state"], restored["optimizer"]["state"]
    assert want and want.keys() == got.keys()
    for index, moments in want.items():
        for name in ("exp_avg", "exp_avg_sq"):
            torch.testing.assert_close(got[index][name], moments[name], rtol=0, atol=0, msg=f"{index} {name}")
    assert load_checkpoint_file(tmp_path / "crashed" / "checkpoints" / "last.ckpt")["global_step"] == 9


class SaveOverForeignFolder(L.Callback):
    """At the end of training, ``trainer.save_checkpoint`` (every rank) onto a folder holding a file of the
    user's (``ModelCheckpoint`` itself versions its names around a path it did not write)."""

    def on_train_end(self, trainer, module):
        folder = Path(trainer.default_root_dir) / "mine.ckpt"
        if trainer.is_global_zero:
            folder.mkdir(parents=True)
            (folder / "notes.txt").write_text("mine")
        trainer.strategy.barrier()
        trainer.save_checkpoint(folder)


def test_a_sharded_checkpoint_is_never_written_over_a_folder_of_other_files(tmp_path):
    """A save onto a folder holding a file of the user's: every rank stops with the error naming it (none is left
    waiting for rank 0), and the folder is as it was."""
    run = tmp_path / "run"
    callbacks = [{"class_path": "test_fsdp.SaveOverForeignFolder"}]
    overrides = fast_overrides(run, steps=2, extra={**PHASES.get(GEOMETRY.stem, {}), "trainer.callbacks": callbacks})
    done = _run(["fit", str(GEOMETRY), overrides, "--trainer.strategy=vggt_ft.sharding.FSDP2Strategy",
                 "--trainer.strategy.sharded_checkpoints=true", "--trainer.devices=2", "--trainer.accelerator=cpu"],
                cwd=tmp_path)
    assert done.returncode != 0 and "not written over it" in done.stderr, done.stderr[-3000:]
    foreign = run / "run" / "mine.ckpt"
    assert f"{foreign}: a folder that is not a sharded checkpoint" in done.stderr, done.stderr[-3000:]
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]


def test_fsdp2_strategy_refuses_what_it_does_not_do():
    from vggt_ft.sharding import FSDP2Strategy

    with pytest.raises(ValueError, match="unpickles.*sharded_checkpoints=True"):
        FSDP2Strategy(save_distributed_checkpoint=True)
    with pytest.raises(ValueError, match="tensor parallelism"):
        FSDP2Strategy(tensor_parallel_size=2)
