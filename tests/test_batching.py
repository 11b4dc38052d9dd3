"""Variable-frame batching under an image budget, across ranks and across a resume."""

from __future__ import annotations

import pytest
import torch
from torch.utils.data import Dataset

from vggt_ft.data import FrameBudgetBatchSampler, ResumableDataLoader, SceneDataModule


@pytest.mark.parametrize("frames,max_images", [((2, 24), 48), ((1, 1), 4), ((3, 5), 10)])
def test_batches_respect_the_image_budget_and_share_a_frame_count(frames, max_images):
    sampler = FrameBudgetBatchSampler(100, max_images, frames, seed=1)
    batches = list(sampler)
    assert len(batches) == len(sampler)
    counts = set()
    for batch in batches:
        sizes = {n for _, n in batch}
        assert len(sizes) == 1
        (n,) = sizes
        assert frames[0] <= n <= frames[1]
        assert len(batch) == max(1, max_images // n)
        assert len(batch) * n <= max(max_images, n)
        counts.add(n)
        assert all(0 <= i < 100 for i, _ in batch)
    if frames[0] < frames[1]:
        assert len(counts) > 1, "the frame count should vary between batches"


def test_epochs_differ_and_are_reproducible():
    a = FrameBudgetBatchSampler(50, 12, (2, 6), seed=3)
    b = FrameBudgetBatchSampler(50, 12, (2, 6), seed=3)
    first = list(a)
    assert first == list(b)
    a.set_epoch(1)
    assert list(a) != first


@pytest.mark.parametrize("world", [2, 3])
def test_ranks_agree_on_the_number_of_batches_and_split_the_global_list(world):
    samplers = [FrameBudgetBatchSampler(37, 12, (2, 6), seed=5, num_replicas=world, rank=r) for r in range(world)]
    lengths = {len(s) for s in samplers}
    assert len(lengths) == 1
    per_rank = [list(s) for s in samplers]
    assert {len(b) for b in per_rank} == lengths
    global_batches = samplers[0].global_batches()
    for r, batches in enumerate(per_rank):
        assert batches == global_batches[r::world][: len(batches)]


def test_bad_sampler_arguments_are_named():
    with pytest.raises(ValueError, match="frames"):
        FrameBudgetBatchSampler(10, 12, (5, 2))
    with pytest.raises(ValueError, match="max_images"):
        FrameBudgetBatchSampler(10, 2, (4, 8))
    with pytest.raises(ValueError, match="rank"):
        FrameBudgetBatchSampler(10, 12, (2, 4), num_replicas=2, rank=2)


class _Echo(Dataset):
    takes_frame_count = True  # items are (index, num_frames)

    def __len__(self):
        return 20

    def __getitem__(self, item):
        index, frames = item
        return {"index": torch.tensor(index), "frames": torch.tensor(frames)}


def test_resumable_loader_skips_what_an_interrupted_epoch_consumed():
    def loader():
        return ResumableDataLoader(_Echo(), batch_sampler=FrameBudgetBatchSampler(20, 6, (1, 3), seed=0))

    full = [b["index"].tolist() for b in loader()]
    interrupted = loader()
    it = iter(interrupted)
    seen = [next(it)["index"].tolist() for _ in range(3)]
    state = interrupted.state_dict()
    assert state == {"consumed": 3}
    resumed = loader()
    resumed.load_state_dict(state)
    rest = [b["index"].tolist() for b in resumed]
    assert seen + rest == full
    assert [b["index"].tolist() for b in resumed] == full, "the skip applies to the resumed epoch only"


def test_datamodule_needs_the_split_it_is_asked_for():
    dm = SceneDataModule(train=_Echo())
    with pytest.raises(ValueError, match="data.init_args.val"):
        dm.val_dataloader()


def test_eval_loaders_limit_scenes_fix_frames_and_shard_without_repeats():
    class Ranked:  # what the data module reads of the trainer
        def __init__(self, world, rank):
            self.world_size, self.global_rank = world, rank

    dm = SceneDataModule(train=_Echo(), val=_Echo(), eval_frames=3, limit_val_scenes=7, batch_size=2)
    seen = [int(i) for b in dm.val_dataloader() for i in b["index"]]
    assert seen == list(range(7))
    assert all(int(f) == 3 for b in dm.val_dataloader() for f in b["frames"])
    shards = []
    for rank in range(3):
        dm.trainer = Ranked(3, rank)
        shards.append([int(i) for b in dm.val_dataloader() for i in b["index"]])
    assert sorted(sum(shards, [])) == list(range(7)), "each scene once over all ranks"


def test_predict_batches_hold_one_scene_each():
    dm = SceneDataModule(predict=_Echo(), eval_frames=2, batch_size=4)
    assert all(b["index"].shape == (1,) for b in dm.predict_dataloader())


def test_scene_mixture_passes_frame_counts_and_epochs_on():
    from vggt_ft.data import SceneConfig, SceneMixture, SyntheticScenes

    small = SceneConfig(num_frames=2, height=28, width=28, num_objects=1, num_tracks=0)
    a = SyntheticScenes(2, small, seed=0)
    b = SyntheticScenes(3, SceneConfig(**{**small.__dict__, "motion": "deform"}), seed=10)
    mix = SceneMixture([a, b])
    assert len(mix) == 5 and mix.takes_frame_count
    assert torch.equal(mix[1]["images"], a[1]["images"])
    assert torch.equal(mix[(3, 3)]["images"], b[(1, 3)]["images"])
    with pytest.raises(IndexError, match="out of range"):
        mix[5]
    with pytest.raises(ValueError, match="at least one"):
        SceneMixture([])


class _EpochEcho(Dataset):
    """Items that say which epoch the dataset was told of when they were drawn."""

    takes_frame_count = True

    def __init__(self) -> None:
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return 6

    def __getitem__(self, item):
        index, _ = item if isinstance(item, tuple) else (item, 1)
        return {"index": torch.tensor(index), "epoch": torch.tensor(self.epoch)}


@pytest.mark.parametrize("num_workers", [0, 1])
@pytest.mark.parametrize("frames", [None, (1, 2)])
def test_datasets_that_draw_per_epoch_hear_of_each_epoch_in_their_workers_too(num_workers, frames):
    import lightning as L

    seen = []

    class Probe(L.LightningModule):
        def __init__(self) -> None:
            super().__init__()
            self.w = torch.nn.Parameter(torch.zeros(()))

        def training_step(self, batch, _):
            seen.append((self.current_epoch, set(batch["epoch"].tolist()), batch["index"].tolist()))
            return self.w * 0.0 + self.w ** 2

        def configure_optimizers(self):
            return torch.optim.SGD(self.parameters(), lr=0.1)

    dm = SceneDataModule(train=_EpochEcho(), frames=frames, max_images=2, batch_size=2, num_workers=num_workers)
    trainer = L.Trainer(max_epochs=3, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, accelerator="cpu", devices=1, use_distributed_sampler=False)
    trainer.fit(Probe(), datamodule=dm)
    assert {epoch for epoch, _, _ in seen} == {0, 1, 2}
    assert all(drawn == {epoch} for epoch, drawn, _ in seen), seen
    # The batch sampler hears of the epoch too: each epoch its own order (Lightning sets only plain samplers').
    orders = [[i for e, _, idx in seen if e == epoch for i in idx] for epoch in range(3)]
    assert len({tuple(o) for o in orders}) == 3, orders
