"""Data roots: the folders a dataset reads, given once on the data module instead of once per split and field.

A dataset class declares which of its init args are folders the data module may fill, and from which of its
roots: ``data_roots = {"root": "root"}`` (ScanNet++, PointOdyssey, ...), ``{"co3d_dir": "root", "annotation_dir":
"annotation_root"}`` (Co3D). ``vggt-ft`` copies ``SceneDataModule``'s roots (``--data.root DIR``,
``--data.annotation_root DIR``, ...) into every dataset of every split (wrapped ones, such as
``FisheyeViews``'s ``dataset`` and ``SceneMixture``'s ``datasets``, included) that declares them and leaves them
unset, before anything is built (:func:`vggt_ft.lightning_cli.fill_data_roots`). ``own_folders`` names init args
that give the folders outright (``ColmapScenes``'s ``roots`` list): a dataset config that sets one is left as it
is.
"""

from __future__ import annotations

import os
from pathlib import Path

from vggt_ft.errors import InputError

# SceneDataModule's folder arguments: what each is, and whether a dataset declaring it needs it (False: the dataset
# has a default, e.g. ScanNet++'s rendered depth inside its root).
MODULE_ROOTS: dict[str, tuple[str, bool]] = {
    "root": ("the dataset folder", True),
    "annotation_root": ("the annotation folder (Co3D's <category>_<split>.jgz files)", True),
    "depth_root": ("rendered depth kept outside the dataset folder (ScanNet++'s render_root)", False),
}
# The val and test datasets take ``val_root`` in place of ``root`` when it is given (another dataset to validate on,
# e.g. GSO for object renders trained on another set).
EVAL_ROOT, EVAL_SPLITS = "val_root", ("val", "test")


def require_root(value: str | os.PathLike | None, dataset: str, arg: str, module_root: str = "root") -> Path:
    """``value`` as a path; unset, an error saying which flag gives it (datasets built from a recipe get it from
    the data module)."""
    if value is None:
        raise InputError(f"{dataset}: {arg} is not set: give the folder with --data.{module_root} DIR (vggt-ft fills "
                         f"every split's {arg} from it), or set this dataset's {arg}")
    return Path(value)
