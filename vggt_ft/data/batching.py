"""Batches of scenes with a variable number of frames under a fixed image budget, resumable mid-epoch.

The reference trainer's ``max_img_per_gpu`` idea: each batch draws a frame count ``S`` from a range and holds
``max(1, max_images // S)`` scenes of ``S`` frames, so short and long sequences cost about the same memory.
Datasets receive ``(scene_index, num_frames)`` tuples.

Under DDP every rank builds the same global list of batches from ``seed + epoch`` and takes every
``num_replicas``-th one, and every rank yields exactly ``len(sampler)`` batches, so ranks never disagree on
how many steps an epoch has.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import torch
from torch.utils.data import DataLoader, Sampler


class FrameBudgetBatchSampler(Sampler[list[tuple[int, int]]]):
    """Yields lists of ``(scene_index, num_frames)``; all items of a batch share ``num_frames``.

    Args:
        num_scenes: dataset length.
        max_images: images per batch (per rank): ``batch size = max(1, max_images // num_frames)``.
        frames: inclusive ``(min, max)`` frame counts, drawn uniformly per batch.
        shuffle: draw scenes in a random order (else in order); the frame count is always drawn.
        seed: the sampler's private seed; the epoch is added, so every epoch differs and is reproducible.
        num_batches: batches per epoch over all ranks (default: about one pass over the scenes at the mean
            frame count). Scenes are taken from a stream of permutations, so any number works.
        num_replicas, rank: for distributed training (defaults: no distribution).
    """

    def __init__(self, num_scenes: int, max_images: int, frames: tuple[int, int] = (2, 24), *,
                 shuffle: bool = True, seed: int = 0, num_batches: int | None = None,
                 num_replicas: int = 1, rank: int = 0) -> None:
        lo, hi = int(frames[0]), int(frames[1])
        if num_scenes < 1:
            raise ValueError(f"num_scenes must be >= 1, got {num_scenes}")
        if not 1 <= lo <= hi:
            raise ValueError(f"frames must be (min, max) with 1 <= min <= max, got {tuple(frames)}")
        if max_images < lo:
            raise ValueError(f"max_images={max_images} is below the smallest frame count {lo}: a batch could not "
                             "hold one scene")
        if not 0 <= rank < num_replicas:
            raise ValueError(f"rank {rank} out of range for {num_replicas} replicas")
        self.num_scenes, self.max_images, self.frames = int(num_scenes), int(max_images), (lo, hi)
        self.shuffle, self.seed = shuffle, int(seed)
        self.num_replicas, self.rank = int(num_replicas), int(rank)
        if num_batches is None:
            mean_bs = sum(max(1, max_images // s) for s in range(lo, hi + 1)) / (hi - lo + 1)
            num_batches = max(1, round(num_scenes / mean_bs))
        self.num_batches = int(num_batches)
        if self.num_batches < num_replicas:
            raise ValueError(f"num_batches={self.num_batches} is fewer than the {num_replicas} ranks")
        self.epoch = 0
        self.skip = 0  # batches of this epoch already consumed (set by ResumableDataLoader on resume)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.num_batches // self.num_replicas

    def global_batches(self) -> list[list[tuple[int, int]]]:
        """Every rank's batches of the current epoch, in order (deterministic in ``seed`` and ``epoch``)."""
        gen = torch.Generator().manual_seed(self.seed + 1_000_003 * self.epoch)
        lo, hi = self.frames
        stream: list[int] = []
        batches = []
        for _ in range(len(self) * self.num_replicas):
            num_frames = int(torch.randint(lo, hi + 1, (1,), generator=gen))
            size = max(1, self.max_images // num_frames)
            while len(stream) < size:
                order = torch.randperm(self.num_scenes, generator=gen) if self.shuffle else torch.arange(self.num_scenes)
                stream.extend(order.tolist())
            batches.append([(i, num_frames) for i in stream[:size]])
            del stream[:size]
        return batches

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        mine = self.global_batches()[self.rank::self.num_replicas]
        skip, self.skip = self.skip, 0
        yield from mine[skip:]


class ResumableDataLoader(DataLoader):
    """A DataLoader whose position within the epoch is saved in Lightning checkpoints.

    Lightning stores ``state_dict()`` of stateful loaders; on ``fit --ckpt_path`` the restored count tells the
    batch sampler to skip the batches the interrupted run already trained on, so resuming is exact.
    ``current_epoch``: returns the training epoch (Lightning's ``trainer.current_epoch``), given to the batch
    sampler's and ``epoch_dataset``'s ``set_epoch`` when each epoch's iteration starts.
    """

    def __init__(self, *args, current_epoch: Callable[[], int | None] | None = None, epoch_dataset=None,
                 **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._consumed = 0
        self._resume_from = 0
        self._current_epoch = current_epoch
        self._epoch_dataset = epoch_dataset

    def __iter__(self):
        # Lightning sets the epoch of a loader's `sampler` and of `batch_sampler.sampler`, never of a batch sampler
        # itself: without this every epoch would replay epoch 0's batches. The body runs at the first batch, after
        # Lightning has moved to the new epoch (a resumed run restores the epoch before its first batch too). A
        # dataset that draws per epoch (lenses, frames, crops) hears of it here, in the main process, before the
        # workers copy it (so they must not persist across epochs).
        epoch = self._current_epoch() if self._current_epoch is not None else None
        if epoch is not None:
            if hasattr(self.batch_sampler, "set_epoch"):
                self.batch_sampler.set_epoch(epoch)
            if hasattr(self._epoch_dataset, "set_epoch"):
                self._epoch_dataset.set_epoch(epoch)
        skip, self._resume_from = self._resume_from, 0
        if skip and hasattr(self.batch_sampler, "skip"):
            self.batch_sampler.skip = skip
        self._consumed = skip
        for batch in super().__iter__():
            self._consumed += 1
            yield batch

    def state_dict(self) -> dict:
        return {"consumed": self._consumed}

    def load_state_dict(self, state_dict: dict) -> None:
        self._resume_from = int(state_dict.get("consumed", 0))
