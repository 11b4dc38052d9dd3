"""``SceneDataModule``: train / val / test / predict datasets from the recipe, batched for scene tasks.

Training batches come from :class:`~vggt_ft.data.batching.FrameBudgetBatchSampler` when ``frames`` is a range
(a variable number of frames per batch under ``max_images``), else in fixed ``batch_size`` batches. The module
shards every split across ranks itself: ``trainer.use_distributed_sampler`` must be false (``vggt-ft`` sets it). Evaluation
batches have a fixed size (and ``eval_frames`` frames per scene when given), so metrics are comparable.
"""

from __future__ import annotations

import lightning as L
from jsonargparse.typing import PositiveInt
from torch.utils.data import DataLoader, Dataset, Subset
from torch.utils.data import default_collate

from vggt_ft.errors import InputError

from .batching import FrameBudgetBatchSampler, ResumableDataLoader


class DataError(InputError):
    """A sample that could not be loaded, named by split, dataset and index (the cause names the file)."""


class _NamedSamples(Dataset):
    """``dataset`` whose loading errors name the split, the dataset and the sample index."""

    def __init__(self, dataset: Dataset, split: str) -> None:
        self.dataset, self.split = dataset, split

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, item):
        try:
            return self.dataset[item]
        except DataError:
            raise
        except Exception as err:  # noqa: BLE001 - re-raised with where it happened
            inner = self.dataset
            while isinstance(inner, (Subset, _WithFrames, _PlainIndices)):
                inner = inner.dataset
            raise DataError(f"{self.split} dataset {type(inner).__name__}, sample {item}: "
                            f"{type(err).__name__}: {err}") from err


def takes_frame_count(dataset: Dataset | type) -> bool:
    """Whether ``dataset[(index, num_frames)]`` works: datasets declare it with ``takes_frame_count = True``
    (a dataset class may be given: the CLI checks before building anything)."""
    return bool(getattr(dataset, "takes_frame_count", False))


def _name(dataset: Dataset | type) -> str:
    return dataset.__name__ if isinstance(dataset, type) else type(dataset).__name__


class _WithFrames(Dataset):
    """Items ``(index, num_frames)`` of ``dataset`` for a fixed ``num_frames``."""

    def __init__(self, dataset: Dataset, num_frames: int) -> None:
        self.dataset, self.num_frames = dataset, int(num_frames)

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int):
        return self.dataset[(index, self.num_frames)]


def check_args(train: Dataset | None, val: Dataset | None = None, test: Dataset | None = None, *,
               frames, max_images: int, batch_size: int, eval_frames: int | None, num_workers: int) -> None:
    """The data module's arguments, checked when it is built, and by the CLI from the recipe before anything is
    built (``train`` / ``val`` / ``test`` may then be dataset classes)."""
    where = "data.init_args"
    for name, value in (("max_images", max_images), ("batch_size", batch_size)):
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{where}.{name} must be an integer >= 1, got {value!r}")
    if not isinstance(num_workers, int) or num_workers < 0:
        raise ValueError(f"{where}.num_workers must be an integer >= 0, got {num_workers!r}")
    if frames is not None:
        if len(frames) != 2 or not 1 <= int(frames[0]) <= int(frames[1]):
            raise ValueError(f"{where}.frames must be [min, max] with 1 <= min <= max (or null), got {list(frames)}")
        if max_images < int(frames[0]):
            raise ValueError(f"{where}.max_images={max_images} is below the smallest frame count frames[0]="
                             f"{frames[0]}: a batch could not hold one scene")
        if train is not None and not takes_frame_count(train):
            raise ValueError(f"{where}.frames={list(frames)}, but the train dataset {_name(train)} takes no "
                             "frame count (its samples have a fixed size): set `frames: null` and `batch_size`")
    if eval_frames is not None:
        for split, dataset in (("val", val), ("test", test)):
            if dataset is not None and not takes_frame_count(dataset):
                raise ValueError(f"{where}.eval_frames={eval_frames}, but the {split} dataset "
                                 f"{_name(dataset)} takes no frame count: set `eval_frames: null`")


class SceneDataModule(L.LightningDataModule):
    """Args:
        train, val, test, predict: datasets (``class_path`` in recipes); any may be left out.
        max_images: images per training batch per device, when ``frames`` is a range.
        frames: ``[min, max]`` frames per training scene, drawn per batch; ``None``: the datasets' own frame count
            and ``batch_size`` scenes per batch.
        batch_size: scenes per batch when ``frames`` is ``None``, and for evaluation.
        eval_frames: frames per evaluation scene (``None``: the dataset's own).
        num_batches: training batches per epoch over all devices (default: about one pass over the scenes).
        limit_val_scenes: evaluate on the first this-many validation scenes only.
        num_workers: DataLoader workers.
        seed: the batch sampler's seed (frame counts and scene order), independent of the global seed.
        root, annotation_root, depth_root: folders ``vggt-ft`` copies, before anything is built, into the init args
            of every split's dataset that declares them (``data_roots``, :mod:`vggt_ft.data.roots`) and leaves them
            unset: ``--data.root /data/scannetpp`` instead of one flag per split and field. ``root``: the dataset
            folder; ``annotation_root``: Co3D's annotations; ``depth_root``: ScanNet++'s rendered depth when it is not
            in ``<root>/data``.
        val_root: the val and test datasets' ``root`` when they read another folder than training (e.g. GSO renders
            to validate on, object renders of another set to train on); default ``root``.
            These four are for the CLI: the module keeps them (``roots``) but builds nothing from them (datasets
            built in Python are given their folders directly).
    """

    def __init__(self, train: Dataset | None = None, val: Dataset | None = None, test: Dataset | None = None,
                 predict: Dataset | None = None, max_images: PositiveInt = 48,
                 frames: tuple[PositiveInt, PositiveInt] | None = (2, 24), batch_size: PositiveInt = 1,
                 eval_frames: PositiveInt | None = None, num_batches: PositiveInt | None = None,
                 limit_val_scenes: PositiveInt | None = None, num_workers: int = 0, seed: int = 0,
                 root: str | None = None, annotation_root: str | None = None, depth_root: str | None = None,
                 val_root: str | None = None) -> None:
        super().__init__()
        check_args(train, val, test, frames=frames, max_images=max_images, batch_size=batch_size,
                   eval_frames=eval_frames, num_workers=num_workers)
        self.train_set, self.val_set, self.test_set, self.predict_set = train, val, test, predict
        self.max_images, self.frames, self.batch_size = int(max_images), frames, int(batch_size)
        self.eval_frames, self.num_batches = eval_frames, num_batches
        self.limit_val_scenes = limit_val_scenes
        self.num_workers, self.seed = int(num_workers), int(seed)
        self.roots = {"root": root, "annotation_root": annotation_root, "depth_root": depth_root, "val_root": val_root}

    def _require(self, dataset: Dataset | None, split: str) -> Dataset:
        if dataset is None:
            raise ValueError(f"this run needs a {split} dataset: set data.init_args.{split} in the recipe")
        return dataset

    def setup(self, stage: str) -> None:
        trainer = self.trainer
        if trainer is not None and trainer.world_size > 1 and getattr(
                trainer._accelerator_connector, "use_distributed_sampler", False):
            # Lightning would add a DistributedSampler on top of this module's own sharding.
            raise ValueError("SceneDataModule shards every split across ranks itself: build the Trainer with "
                             "use_distributed_sampler=False (vggt-ft sets it)")

    def _current_epoch(self) -> int | None:
        return self.trainer.current_epoch if self.trainer is not None else None

    def _rank(self) -> tuple[int, int]:
        trainer = self.trainer
        return (trainer.world_size, trainer.global_rank) if trainer is not None else (1, 0)

    def train_dataloader(self) -> DataLoader:
        dataset = self._require(self.train_set, "train")
        world, rank = self._rank()
        # Workers copy the dataset when an epoch starts; persistent ones would keep epoch 0's copy of a dataset that
        # draws per epoch (``set_epoch``).
        per_epoch = hasattr(dataset, "set_epoch")
        common = dict(num_workers=self.num_workers, collate_fn=collate_scenes,
                      persistent_workers=self.num_workers > 0 and not per_epoch,
                      current_epoch=self._current_epoch, epoch_dataset=dataset)
        if self.frames is None:
            # One "frame" per item and a budget of batch_size: fixed-size batches of plain indices.
            sampler = FrameBudgetBatchSampler(len(dataset), self.batch_size, (1, 1), seed=self.seed,
                                              num_batches=self.num_batches, num_replicas=world, rank=rank)
            return ResumableDataLoader(_PlainIndices(_NamedSamples(dataset, "train")), batch_sampler=sampler, **common)
        sampler = FrameBudgetBatchSampler(len(dataset), self.max_images, tuple(self.frames), seed=self.seed,
                                          num_batches=self.num_batches, num_replicas=world, rank=rank)
        return ResumableDataLoader(_NamedSamples(dataset, "train"), batch_sampler=sampler, **common)

    def _eval_loader(self, dataset: Dataset, split: str, batch_size: int | None = None,
                     limit: int | None = None) -> DataLoader:
        if self.eval_frames is not None:
            dataset = _WithFrames(dataset, self.eval_frames)
        count = len(dataset) if limit is None else min(limit, len(dataset))
        world, rank = self._rank()
        # Each rank evaluates every world-th scene, none twice, so metrics do not depend on the number of ranks.
        # (Recipes set trainer.use_distributed_sampler=false for the training sampler; eval shards here too.)
        if world > 1 or count < len(dataset):
            dataset = Subset(dataset, range(rank, count, world))
        return DataLoader(_NamedSamples(dataset, split), batch_size=batch_size or self.batch_size, shuffle=False,
                          num_workers=self.num_workers, collate_fn=collate_scenes)

    def val_dataloader(self) -> DataLoader:
        return self._eval_loader(self._require(self.val_set, "val"), "val", limit=self.limit_val_scenes)

    def test_dataloader(self) -> DataLoader:
        return self._eval_loader(self._require(self.test_set, "test"), "test")

    def predict_dataloader(self) -> DataLoader:
        # One scene per batch: user scenes (folders of photos) differ in frame count and size.
        return self._eval_loader(self._require(self.predict_set, "predict"), "predict", batch_size=1)


class _PlainIndices(Dataset):
    """Maps the sampler's ``(index, num_frames)`` items back to plain indices (datasets of fixed length)."""

    def __init__(self, dataset: Dataset) -> None:
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, item):
        return self.dataset[item[0] if isinstance(item, tuple) else item]


def collate_scenes(items: list[dict]) -> dict:
    """PyTorch's ``default_collate``, except that a per-frame list of str (``frame_names``) stays one list per
    scene, ``[B][S]`` as the tensors are indexed, instead of ``S`` tuples of ``B`` names."""
    first = items[0] if items else None
    lists = set() if not isinstance(first, dict) else {
        k for k, v in first.items() if isinstance(v, list) and v and all(isinstance(x, str) for x in v)}
    if not lists:
        return default_collate(items)
    batch = default_collate([{k: v for k, v in item.items() if k not in lists} for item in items])
    batch.update({k: [list(item[k]) for item in items] for k in lists})
    return batch
