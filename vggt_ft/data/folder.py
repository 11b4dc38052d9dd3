"""``ImageFolders``: scenes given as folders of images, for ``vggt-ft predict`` on your own photos."""

from __future__ import annotations

from pathlib import Path

from torch.utils.data import Dataset

from vggt_ft.backbone.images import load_and_preprocess_images


class ImageFolders(Dataset):
    """One scene per folder: ``{"images": [S, 3, H, W] in [0, 1], "name": folder name}``.

    Args:
        folders: folders of images (sorted by file name; frame 0 is the first).
        mode, size: preprocessing as :func:`~vggt_ft.backbone.images.load_and_preprocess_images` (``crop``: width
            ``size``; ``pad``: longest side ``size``), multiples of 14.
    """

    def __init__(self, folders: list[str], mode: str = "crop", size: int = 518) -> None:
        self.folders = [Path(f) for f in folders]
        for folder in self.folders:
            if not folder.is_dir():
                raise FileNotFoundError(f"image folder not found: {folder}")
        self.mode, self.size = mode, int(size)

    def __len__(self) -> int:
        return len(self.folders)

    def __getitem__(self, index: int) -> dict:
        folder = self.folders[index]
        images = load_and_preprocess_images(folder, mode=self.mode, target_size=self.size)
        return {"images": images, "name": folder.name}
