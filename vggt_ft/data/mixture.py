"""``SceneMixture``: several scene datasets as one, e.g. deforming and static scenes for non-rigid adaptation."""

from __future__ import annotations

import bisect

from torch.utils.data import Dataset

__all__ = ["SceneMixture"]


class SceneMixture(Dataset):
    """The scenes of ``datasets`` one after the other (``torch.utils.data.ConcatDataset`` that also passes
    ``(index, num_frames)`` items and ``set_epoch`` on, and says whether it takes a frame count: when all do)."""

    def __init__(self, datasets: list[Dataset]) -> None:
        if not datasets:
            raise ValueError("SceneMixture needs at least one dataset")
        self.datasets = list(datasets)
        self.ends: list[int] = []
        total = 0
        for dataset in self.datasets:
            total += len(dataset)
            self.ends.append(total)

    @property
    def takes_frame_count(self) -> bool:
        return all(getattr(d, "takes_frame_count", False) for d in self.datasets)

    def set_epoch(self, epoch: int) -> None:
        for dataset in self.datasets:
            if hasattr(dataset, "set_epoch"):
                dataset.set_epoch(epoch)

    def __len__(self) -> int:
        return self.ends[-1]

    def __getitem__(self, item):
        index, rest = (item[0], tuple(item[1:])) if isinstance(item, (tuple, list)) else (item, ())
        if not 0 <= index < len(self):
            raise IndexError(f"scene index {index} out of range for {len(self)} scenes")
        which = bisect.bisect_right(self.ends, index)
        local = index - (self.ends[which - 1] if which else 0)
        return self.datasets[which][(local, *rest) if rest else local]
