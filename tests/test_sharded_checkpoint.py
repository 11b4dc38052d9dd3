"""Sharded checkpoint folders (``vggt_ft.sharded_checkpoint``), read without a process group: shards put back
together along dim 0 into one Lightning checkpoint dict, the optimiser keyed by index as torch.optim keys it, and
every broken folder one error naming it. (Written by 2 FSDP2 ranks: tests/test_fsdp.py.)"""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import save_file

from vggt_ft.checkpointing import AtomicCheckpointIO, CheckpointError, load_checkpoint_file
from vggt_ft.sharded_checkpoint import FORMAT, LAYOUT_KEY, META, remove_sharded, replaceable, shard_name


def _folder(tmp_path, world: int = 2, tamper=None):
    """A checkpoint of a [5, 3] weight sharded over ``world`` ranks (torch.chunk's split: 3 + 2 rows), a buffer
    on rank 0, and AdamW state for the weight, written as FSDP2Strategy writes it."""
    weight = torch.arange(15.0).reshape(5, 3)
    moment = weight * 0.1
    buffer = torch.tensor([7.0])
    layout = {"state_dict/w": {"shape": [5, 3], "sharded": True, "dtype": "torch.float32"},
              "state_dict/b": {"shape": [1], "sharded": False, "dtype": "torch.float32"},
              "optimizer/0/w/exp_avg": {"shape": [5, 3], "sharded": True, "dtype": "torch.float32"},
              "optimizer/0/w/step": {"shape": [], "sharded": False, "dtype": "torch.float32"}}
    folder = tmp_path / "last.ckpt"
    folder.mkdir()
    for rank, (w, m) in enumerate(zip(torch.chunk(weight, world), torch.chunk(moment, world))):
        tensors = {"state_dict/w": w.contiguous(), "optimizer/0/w/exp_avg": m.contiguous()}
        if rank == 0:
            tensors |= {"state_dict/b": buffer, "optimizer/0/w/step": torch.tensor(3.0)}
        if tamper:
            tensors = tamper(rank, tensors)
        save_file(tensors, str(folder / shard_name(rank, world)))
    meta = {"global_step": 3, "epoch": 0, LAYOUT_KEY: {
        "format": FORMAT, "world_size": world, "tensors": layout, "state_dict": ["w", "b"],
        "optimizers": [{"param_groups": [{"lr": 0.1, "params": ["w"]}], "numbers": {}}]}}
    torch.save(meta, folder / META)
    return folder, weight, moment


def test_a_sharded_folder_puts_together_into_one_checkpoint(tmp_path):
    folder, weight, moment = _folder(tmp_path)
    checkpoint = load_checkpoint_file(folder)
    assert checkpoint["global_step"] == 3 and LAYOUT_KEY not in checkpoint
    assert torch.equal(checkpoint["state_dict"]["w"], weight) and torch.equal(checkpoint["state_dict"]["b"],
                                                                             torch.tensor([7.0]))
    optimizer = checkpoint["optimizer_states"][0]
    assert optimizer["param_groups"] == [{"lr": 0.1, "params": [0]}]
    assert torch.equal(optimizer["state"][0]["exp_avg"], moment) and float(optimizer["state"][0]["step"]) == 3
    # Loadable by torch.optim as it stands.
    param = torch.nn.Parameter(torch.zeros(5, 3))
    adam = torch.optim.AdamW([param], lr=0.1)
    adam.load_state_dict({"state": {0: {**optimizer["state"][0], "exp_avg_sq": torch.zeros(5, 3)}},
                          "param_groups": [{**adam.param_groups[0], "params": [0]}]})
    # The ranks that receive rank 0's values in a resume read shapes only.
    shapes = load_checkpoint_file(folder, values=False)
    assert shapes["state_dict"]["w"].device.type == "meta" and shapes["state_dict"]["w"].shape == (5, 3)


@pytest.mark.parametrize("damage, needle", [
    ("missing shard", "rank-00001-of-00002.safetensors is missing"),
    ("extra shard", "rank-00002-of-00002.safetensors is not one of them"),
    ("short shard", "state_dict/w puts together as [4, 3]"),
    ("stray tensor", "a shard holds state_dict/evil"),
    ("lacking shard", "rank-00001-of-00002.safetensors lacks its shard of optimizer/0/w/exp_avg"),
    ("not ours", "not a vggt-ft sharded checkpoint"),
    ("huge world", "world_size 10000000000; expected a number of ranks in 1..99999"),
    ("unlisted name", "lists state_dict/ghost without its layout"),
])
def test_a_broken_sharded_folder_is_one_error_naming_it(tmp_path, damage, needle):
    tamper = {
        "short shard": lambda r, t: {**t, "state_dict/w": t["state_dict/w"][:-1].contiguous()} if r == 1 else t,
        "stray tensor": lambda r, t: {**t, "state_dict/evil": torch.ones(1)},
        "lacking shard": lambda r, t: {k: v for k, v in t.items() if k != "optimizer/0/w/exp_avg"} if r == 1 else t,
    }.get(damage)
    folder, _, _ = _folder(tmp_path, tamper=tamper)
    if damage == "missing shard":
        (folder / shard_name(1, 2)).unlink()
    elif damage == "extra shard":
        (folder / shard_name(2, 2)).write_bytes((folder / shard_name(1, 2)).read_bytes())
    elif damage == "not ours":
        torch.save({"global_step": 1}, folder / META)
    elif damage in ("huge world", "unlisted name"):
        meta = torch.load(folder / META, weights_only=True)
        if damage == "huge world":
            meta[LAYOUT_KEY]["world_size"] = 10**10
        else:
            meta[LAYOUT_KEY]["state_dict"].append("ghost")
        torch.save(meta, folder / META)
    with pytest.raises(CheckpointError) as error:
        load_checkpoint_file(folder)
    assert str(folder) in str(error.value) and needle in str(error.value), str(error.value)


def test_only_a_folder_of_its_own_files_is_replaced_or_removed(tmp_path):
    folder, _, _ = _folder(tmp_path)
    assert replaceable(folder) and replaceable(tmp_path / "absent.ckpt")
    (folder / "notes.txt").write_text("mine")
    assert not replaceable(folder) and not remove_sharded(folder)
    with pytest.warns(UserWarning, match="kept"):
        AtomicCheckpointIO().remove_checkpoint(folder)
    assert (folder / "notes.txt").exists()
    (folder / "notes.txt").unlink()
    AtomicCheckpointIO().remove_checkpoint(folder)  # a superseded sharded checkpoint: removed
    assert not folder.exists()
    plain = tmp_path / "plain"
    plain.mkdir()
    with pytest.raises(CheckpointError, match="a folder, not a checkpoint"):
        load_checkpoint_file(plain)


def test_a_file_checkpoint_replaces_a_sharded_folder_of_that_name_and_never_another_folder(tmp_path):
    """A run resumed from a sharded checkpoint without sharding writes ``last.ckpt`` as a file: it replaces the
    folder once complete (nothing of either left beside it); a folder of anything else is refused and kept."""
    from vggt_ft.errors import OutputError

    folder, _, _ = _folder(tmp_path)
    AtomicCheckpointIO().save_checkpoint({"global_step": 6, "state_dict": {}}, folder)
    assert folder.is_file() and load_checkpoint_file(folder)["global_step"] == 6
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.ckpt"]
    mine = tmp_path / "mine.ckpt"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    with pytest.raises(OutputError, match=r"mine\.ckpt: a folder that is not a sharded checkpoint"):
        AtomicCheckpointIO().save_checkpoint({"global_step": 6}, mine)
    assert (mine / "notes.txt").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.ckpt", "mine.ckpt"]
