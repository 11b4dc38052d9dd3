"""CoTracker2's TAP-Vid evaluation protocol: every query tracked alone, with support points.

CoTracker2's published TAP-Vid numbers come from its ``EvaluationPredictor`` with ``single_point=True``
(co-tracker at the CoTracker2 release, ``cotracker/models/evaluation_predictor.py`` and
``cotracker/evaluation/evaluate.py``). For one query ``(t, x, y)``:

- the video is resized to the tracker's resolution (bilinear, corners aligned) and the query scaled by
  ``(W' - 1) / (W - 1)``, ``(H' - 1) / (H - 1)``;
- the clip is cut to start at the query's frame ``t`` (the query becomes frame 0);
- support points are added, all queried on that first frame: a ``local_grid x local_grid`` grid over a
  ``local_extent``-pixel square centred on the query, then a ``support_grid x support_grid`` grid over the whole
  frame (:func:`cotracker_grid`), in that order after the query;
- the tracker runs on this one query and its support points; the query's track fills frames ``t..T-1``.

:class:`~.task.TrackingTask` runs this with ``eval_protocol: single_point``; this module holds the point layout.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["EVAL_PROTOCOLS", "cotracker_grid", "support_queries"]

EVAL_PROTOCOLS = ("joint", "single_point")


def cotracker_grid(size: int, extent_hw: tuple[float, float], center_xy: tuple[float, float] | None = None,
                   device=None) -> Tensor:
    """``[size * size, 2]`` points ``(x, y)`` of CoTracker's ``get_points_on_a_grid``, row-major (y outer).

    The grid spans the ``extent_hw`` ``(H, W)`` rectangle centred on ``center_xy`` (default: the rectangle's
    own centre ``(W / 2, H / 2)``), inset on every side by a margin of ``W / 64`` (the width sets the margin
    of both axes, as in CoTracker). ``size == 1``: the centre alone. Units are those of ``extent_hw``.
    CoTracker's ``size == 1`` returns the extent's centre even when a centre is given; here the given centre
    is used (the published protocol has sizes 5 and 8, where the two agree).
    """
    if size < 1:
        raise ValueError(f"grid size: expected >= 1, got {size}")
    H, W = float(extent_hw[0]), float(extent_hw[1])
    cx, cy = (W / 2, H / 2) if center_xy is None else (float(center_xy[0]), float(center_xy[1]))
    if size == 1:
        return torch.tensor([[cx, cy]], device=device)
    margin = W / 64
    # Ends summed in CoTracker's order (in double precision): trackers amplify a last-bit difference.
    ys = torch.linspace(margin - H / 2 + cy, H / 2 + cy - margin, size, device=device)
    xs = torch.linspace(margin - W / 2 + cx, W / 2 + cx - margin, size, device=device)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([gx, gy], dim=-1).reshape(-1, 2)


def support_queries(query_xy: Tensor, image_hw: tuple[int, int], support_grid: int, local_grid: int,
                    local_extent: float) -> Tensor:
    """``[1 + local_grid**2 + support_grid**2, 3]`` queries ``(0, x, y)`` pixels of an ``image_hw`` frame: the
    query ``query_xy`` ``[2]`` first, then its local grid, then the global grid (a size of 0 leaves a grid out).

    All are queried on frame 0: the clip given to the tracker starts at the query's frame.
    """
    parts = [query_xy.reshape(1, 2)]
    centre = (float(query_xy[0]), float(query_xy[1]))
    if local_grid > 0:
        parts.append(cotracker_grid(local_grid, (local_extent, local_extent), centre, device=query_xy.device))
    if support_grid > 0:
        parts.append(cotracker_grid(support_grid, image_hw, device=query_xy.device))
    xy = torch.cat([p.to(query_xy.dtype) for p in parts])
    return torch.cat([torch.zeros_like(xy[:, :1]), xy], dim=1)
