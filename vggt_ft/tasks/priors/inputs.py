"""A batch's own ground truth as priors, for any task that trains with a :class:`~vggt_ft.tasks.priors.PriorEncoder`
(the priors task; the fisheye task with known lenses): which frames get which prior, and which depth pixels.

In training each prior of each frame is withheld with ``drop_probability`` (MapAnything trains with random subsets
of its inputs) and depth is thinned to ``depth_density`` of its valid pixels (a sparse sensor); evaluation gives
every frame the priors asked for, depth at that density on fixed pixels (:func:`evaluation_depth_pixels`).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from vggt_ft.errors import InputError

# The batch key each prior is taken from (the dataset's own ground truth, as a user's known values would be).
SOURCES = {"intrinsics": "intrinsics", "pose": "extrinsics", "depth": "depth"}


def evaluation_depth_pixels(shape: tuple[int, ...], density: float, generator: torch.Generator | None = None) -> Tensor:
    """``[..., H, W]`` bool: the pixels evaluation gives depth at, ``density`` of them. One pattern per frame size
    (from a generator seeded 0 unless one is given), the same for every scene and frame of a batch, so a scene's
    prior depends on nothing else in its batch."""
    if density >= 1.0:
        return torch.ones(shape, dtype=torch.bool)
    g = generator if generator is not None else torch.Generator().manual_seed(0)
    return (torch.rand(shape[-3:] if len(shape) >= 3 else shape, generator=g) < density).expand(shape)


def batch_priors(batch: dict, given: Sequence[str], drop: bool, drop_probability: float = 0.5,
                 depth_density: float = 1.0, generator: torch.Generator | None = None) -> dict:
    """The priors of ``batch`` (its own cameras and depth) that every frame gets for ``given``, minus those dropped
    when ``drop``; depth thinned to ``depth_density`` of its valid pixels (in evaluation at
    :func:`evaluation_depth_pixels`, or from ``generator``). Keys as :class:`PriorEncoder` reads them."""
    images = batch["images"]
    B, S = images.shape[:2]
    out: dict = {}
    for prior in given:
        if SOURCES[prior] not in batch:
            raise InputError(f"the {prior} prior is read from the batch's {SOURCES[prior]!r}, which this dataset does "
                             f"not give (it gives {sorted(k for k in batch if isinstance(k, str))}): leave {prior} out "
                             "of priors / eval_priors (--model.init_args.eval_priors=[] predicts without any); for "
                             "photos with calibration files give ImageFolders' intrinsics (--data.init_args.predict."
                             "init_args.intrinsics=FILE) or use `vggt-ft infer --intrinsics / --poses / --depth`")
        flag = torch.ones(B, S, dtype=torch.bool, device=images.device)
        if drop:
            keep = torch.rand(B, S, generator=generator, device="cpu") >= drop_probability
            flag = keep.to(images.device)
        out[f"has_{prior}"] = flag
    for key in ("intrinsics", "camera_model", "distortion", "extrinsics"):
        if key in batch:
            out[key] = batch[key]
    if "has_depth" in out:
        valid = batch["valid"].bool() & (batch["depth"] > 0)
        if depth_density < 1.0:
            if drop:
                sample = torch.rand(valid.shape, generator=generator, device="cpu")
                valid = valid & (sample.to(valid.device) < depth_density)
            else:
                # The same pixels for every scene (DDP shards batches differently), and as `vggt-ft infer` gives.
                valid = valid & evaluation_depth_pixels(tuple(valid.shape), depth_density, generator).to(valid.device)
        out["prior_depth"], out["prior_depth_valid"] = batch["depth"], valid
    return out
