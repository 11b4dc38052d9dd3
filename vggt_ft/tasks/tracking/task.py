"""``TrackingTask``: CoTracker2 on VGGT's tracking features, fine-tuned end to end (the paper's Table 8).

Batches are tracking samples (:mod:`vggt_ft.tasks.tracking.data`), batched: ``video [B, T, 3, H, W]`` in [0, 1],
``tracks [B, T, N, 2]`` pixels, ``visibility`` / ``valid [B, T, N]`` bool, ``queries [B, N, 3]`` ``(t, x, y)``
and ``name``. Prediction batches need only ``video`` and ``queries`` (:class:`~.render.VideoQueries`).

The tracker runs at its ``model_resolution`` (its position embedding is built for it): other videos are resized
to it and the tracks scaled back, with CoTracker's evaluation convention (``x' = x (W' - 1) / (W - 1)``, bilinear
with corners aligned). Losses are computed at the model resolution (Kubric crops are already 384x512), metrics at
the video's own (TAP-Vid: 256x256, the protocol's grid).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vggt_ft.backbone.module import NULL_VALUES, VGGTBackbone
from vggt_ft.loggers import log_images
from vggt_ft.tasks.base import TaskModule

from .cotracker import (
    VIS_INIT_LOGIT, CoTracker2Tracker, CoTrackerConfig, WindowPredictions, load_cotracker2_weights,
)
from .features import VGGTTrackingFeatures
from .losses import correspondence_loss, cotracker2_losses
from .metrics import DEFAULT_VISIBILITY_THRESHOLD, TapVidMetrics
from .protocol import EVAL_PROTOCOLS, support_queries
from .render import compare_tracks


class TrackingTask(TaskModule):
    """Args:
        backbone: a :class:`VGGTBackbone` built with ``heads: [track_features]`` (its trainable policy applies;
            the paper fine-tunes everything).
        tracker: the CoTracker2 architecture (:class:`CoTrackerConfig` fields; ``None``: the released model).
        tracker_weights: a released CoTracker2 checkpoint (``cotracker2.pth``): everything but its ``fnet``
            loads, strictly; ``None``: random init.
        train_iters, eval_iters: tracker updates per window in training / evaluation and prediction (CoTracker2:
            4 and 6).
        query_mode: TAP-Vid evaluation mode of the metrics, ``"first"`` or ``"strided"``. It must match how the
            evaluation dataset built its queries: samples carry their dataset's ``query_mode`` and validation /
            test batches whose mode differs are an error (samples without the key are not checked). In
            ``"strided"`` mode, where TAP-Vid also scores the frames before each query, validation and test run
            CoTracker's ``backward_tracking`` (``CoTrackerPredictor._compute_backward_tracks``): the tracker also
            runs on the time-reversed clip with queries at ``T - 1 - t``, and its re-reversed predictions are
            used on the frames before each query's frame.
        visibility_threshold: predicted visibility probabilities above it count as visible in the TAP-Vid metrics
            and in the logged and predicted overlays (default 0.9, CoTracker2's TAP-Vid evaluator; see
            :class:`TapVidMetrics`). Setting the attribute later sets the metrics' too.
        eval_protocol: how validation and test run the queries through the tracker (orthogonal to
            ``query_mode``, which says which frames are scored). ``"joint"``: all of a video's queries together,
            in one tracker call. ``"single_point"``: CoTracker2's published protocol
            (:meth:`track_single_point`): each query alone on the clip cut at its frame, with ``local_grid``
            and ``support_grid`` support points. Losses are computed on the joint pass either way.
        support_grid, local_grid: sizes of the ``single_point`` support grids (CoTracker2: 5 and 8, i.e. 25
            points over the frame and 64 around the query); 0 leaves one out.
        local_extent: side of the local grid's square, pixels at the model resolution (CoTracker2: 50).
        single_point_batch: ``single_point`` queries sharing a query frame run as this many independent batch
            rows of one tracker call (speed only; 1 is CoTracker's one call per query).
        gamma: iteration weighting of the coordinate loss.
        vis_weight: weight of the visibility loss (CoTracker2: 10).
        vggt_size, max_frames_per_chunk: see :class:`VGGTTrackingFeatures`.
        feature_norm: standardise VGGT's features per channel and frame before the tracker
            (:class:`VGGTTrackingFeatures`'s ``normalize``): what a backbone trained from scratch needs to give
            CoTracker2's correlations any signal; off for released weights, whose features have their own scale.
        correspondence_weight: weight of an auxiliary loss on the feature maps (:func:`.losses.correspondence_loss`:
            each track's feature at its query matched against every cell of the frames where it is visible, the
            true cell as the target); 0 (default): CoTracker2's losses alone, as the paper trains. For a backbone
            trained from scratch (the embedded recipe): its untrained features are mostly a function of position,
            and CoTracker2's losses alone then teach the tracker to hold points still. Memory: ``B T N h w``
            logits (1 x 24 x 768 tracks x 96 x 128 cells: 0.9 GB in float32).
        correspondence_temperature: temperature of that loss's cosine similarities.
        feature_warmup_steps: train the features alone, with that loss, for this many optimiser steps first (the
            tracker does not run), then CoTracker2's losses (plus ``correspondence_weight``
            times the feature loss). 0 (default): none. A tracker trained from the first step on features that do
            not yet tell points apart learns to hold them still, and does not unlearn it in CPU minutes.
        zero_init_updates: without ``tracker_weights``, start the update head's coordinate outputs at zero, so
            that an untrained tracker predicts "points do not move". With PyTorch's default init the first
            updates move points by tens of pixels, and training from scratch first spends its steps undoing that.
        num_example_frames: frames shown in the logged example image.
        **kwargs: :class:`TaskModule`'s optimiser, schedule, clipping and logging options.

    Padded tracks (``valid`` False on every frame; the datasets add them when a sample has too few tracks) are
    left out of the tracker: CoTracker2's attention mask admits every track queried by a window's end, so a padded
    query ``(0, 0, 0)`` would be a phantom point at the image corner that real tracks attend to, and no in-range
    query frame excludes a track from every window (``t = T`` is refused by the tracker). Their predictions are
    their query position, invisible.

    Test and validation metrics are logged as ``<stage>/AJ``, ``<stage>/delta_avg`` (the paper's
    delta_avg^vis) and ``<stage>/OA``, with the per-threshold values beside them.
    """

    evaluation_hparams = TaskModule.evaluation_hparams + (
        "eval_iters", "query_mode", "visibility_threshold", "eval_protocol", "support_grid", "local_grid",
        "local_extent", "single_point_batch", "max_frames_per_chunk", "num_example_frames")
    machine_hparams = TaskModule.machine_hparams + ("tracker_weights",)

    def __init__(self, backbone: VGGTBackbone, tracker: CoTrackerConfig | dict | None = None,
                 tracker_weights: str | None = None, train_iters: int = 4, eval_iters: int = 6,
                 query_mode: str = "first", visibility_threshold: float = DEFAULT_VISIBILITY_THRESHOLD,
                 eval_protocol: str = "joint", support_grid: int = 5, local_grid: int = 8,
                 local_extent: float = 50.0, single_point_batch: int = 16,
                 gamma: float = 0.8, vis_weight: float = 10.0,
                 vggt_size: tuple[int, int] | None = None, max_frames_per_chunk: int | None = None,
                 feature_norm: bool = False, correspondence_weight: float = 0.0,
                 correspondence_temperature: float = 0.05, feature_warmup_steps: int = 0,
                 zero_init_updates: bool = True, num_example_frames: int = 4,
                 **kwargs) -> None:
        super().__init__(backbone, **kwargs)
        if isinstance(tracker, CoTrackerConfig):
            config = tracker
        else:
            config = CoTrackerConfig.from_dict(dict(tracker or {}), source="model.init_args.tracker")
        if train_iters < 1 or eval_iters < 1:
            raise ValueError(f"train_iters and eval_iters must be >= 1, got {train_iters}, {eval_iters}")
        self.tracker_config = config
        self.tracker = CoTracker2Tracker(config)
        no_weights = tracker_weights is None or str(tracker_weights).strip().lower() in NULL_VALUES
        self.tracker_weights = None if no_weights else tracker_weights
        if self.tracker_weights:
            load_cotracker2_weights(self.tracker, self.tracker_weights)
        elif zero_init_updates:
            head = self.tracker.updateformer.flow_head  # outputs (dx, dy, feature update); zero the first two
            with torch.no_grad():
                head.weight[:2].zero_()
                head.bias[:2].zero_()
        # The backbone is registered once, as ``backbone`` (TaskModule's); the features module only borrows it.
        self.features = VGGTTrackingFeatures(backbone, latent_dim=config.latent_dim, stride=config.stride,
                                             vggt_size=vggt_size, max_frames_per_chunk=max_frames_per_chunk,
                                             normalize=feature_norm, register_backbone=False)
        self.train_iters, self.eval_iters = int(train_iters), int(eval_iters)
        self.query_mode = query_mode
        if eval_protocol not in EVAL_PROTOCOLS:
            raise ValueError(f"eval_protocol: expected one of {EVAL_PROTOCOLS}, got {eval_protocol!r}")
        if min(support_grid, local_grid) < 0 or single_point_batch < 1 or not local_extent > 0:
            raise ValueError(f"support_grid / local_grid must be >= 0, single_point_batch >= 1 and local_extent "
                             f"> 0, got {support_grid}, {local_grid}, {single_point_batch}, {local_extent}")
        self.eval_protocol = eval_protocol
        self.support_grid, self.local_grid = int(support_grid), int(local_grid)
        self.local_extent, self.single_point_batch = float(local_extent), int(single_point_batch)
        self.gamma, self.vis_weight = float(gamma), float(vis_weight)
        if correspondence_weight < 0 or not correspondence_temperature > 0 or feature_warmup_steps < 0:
            raise ValueError(f"correspondence_weight and feature_warmup_steps must be >= 0 and "
                             f"correspondence_temperature > 0, got {correspondence_weight}, {feature_warmup_steps}, "
                             f"{correspondence_temperature}")
        self.feature_warmup_steps = int(feature_warmup_steps)
        self.correspondence_weight = float(correspondence_weight)
        self.correspondence_temperature = float(correspondence_temperature)
        self.num_example_frames = int(num_example_frames)
        self.metrics = nn.ModuleDict({stage: TapVidMetrics(query_mode, visibility_threshold=visibility_threshold)
                                      for stage in ("val", "test")})

    @property
    def visibility_threshold(self) -> float:
        """Probabilities above it are visible, in the metrics and the overlays: the metrics hold the one value
        (:class:`TapVidMetrics` checks it), and setting it here sets every stage's."""
        return self.metrics["val"].visibility_threshold

    @visibility_threshold.setter
    def visibility_threshold(self, value: float) -> None:
        for metric in self.metrics.values():
            metric.visibility_threshold = value

    # ------------------------------------------------------------------------------------------------
    def _scale(self, image_hw: tuple[int, int], device) -> Tensor:
        """``[2]`` factors (x, y) from the video's pixels to the model resolution's (corners aligned)."""
        (H, W), (h, w) = image_hw, self.tracker_config.model_resolution
        return torch.tensor([(w - 1) / max(W - 1, 1), (h - 1) / max(H - 1, 1)], device=device)

    def _check_batch(self, batch: dict, keys: tuple[str, ...]) -> None:
        missing = [k for k in keys if k not in batch]
        if missing:
            raise ValueError(f"batch: missing {missing} (got {sorted(batch)}); tracking batches come from the "
                             "tracking datasets (video, queries, tracks, visibility, valid)")
        video = batch["video"]
        if video.ndim != 5 or video.shape[2] != 3:
            raise ValueError(f"batch['video']: expected [B, T, 3, H, W] in [0, 1], got {tuple(video.shape)}")

    def _check_query_mode(self, batch: dict) -> None:
        """The evaluation dataset's ``query_mode`` (carried by its samples) must be the task's."""
        modes = batch.get("query_mode")
        if modes is None:
            return
        modes = sorted({modes} if isinstance(modes, str) else {str(m) for m in modes})
        if modes != [self.query_mode]:
            raise ValueError(f"query_mode: the evaluation dataset built its queries in query_mode "
                             f"{modes[0] if len(modes) == 1 else modes!r}, but TrackingTask evaluates with "
                             f"query_mode={self.query_mode!r} (model.init_args.query_mode); set both to the same "
                             "mode")

    def _track(self, video: Tensor, queries: Tensor, iters: int, keep: Tensor | None, return_all: bool = False):
        """The tracker at the model resolution on the tracks ``keep`` ``[B, N]`` marks (None: all).

        Feature maps are computed once for the batch; the tracker runs on the kept tracks only (one call when
        every video keeps the same tracks, else one per video). Dropped tracks get their query position and
        visibility 0 (logit ``-VIS_INIT_LOGIT`` in the record); ``video`` and ``queries`` are at the model
        resolution already.
        """
        B, T = video.shape[:2]
        pad = self.tracker.padded_length(T) - T
        padded = torch.cat([video, video[:, -1:].expand(-1, pad, -1, -1, -1)], dim=1) if pad else video
        # Float32 feature maps: the tracker keeps its coordinates in their dtype, and bf16 pixels (8 bits of
        # mantissa) would round positions of a 512-pixel frame to 2-4 pixels under bf16-mixed.
        fmaps = self.features(padded).float()
        if keep is None or bool(keep.all()):
            out = self.tracker.forward_fmaps(fmaps, queries, T, iters=iters, return_all=return_all)
            if return_all:
                out[2].fmaps = fmaps
            return out

        N = queries.shape[1]
        dtype = fmaps.dtype
        tracks = queries[:, None, :, 1:].to(dtype).expand(B, T, N, 2).clone()
        vis = torch.zeros((B, T, N), device=video.device, dtype=dtype)
        record = WindowPredictions() if return_all else None
        if bool((keep == keep[:1]).all()):
            groups = [(slice(0, B), keep[0].nonzero().flatten())]
        else:
            groups = [(slice(b, b + 1), keep[b].nonzero().flatten()) for b in range(B)]
        for rows, cols in groups:
            if cols.numel() == 0:
                continue
            out = self.tracker.forward_fmaps(fmaps[rows], queries[rows][:, cols], T, iters=iters,
                                             return_all=return_all)
            tracks[rows, :, cols] = out[0]
            vis[rows, :, cols] = out[1]
            if record is None:
                continue
            part: WindowPredictions = out[2]
            if not record.starts:  # the windows depend on T only: the same for every group
                filler = queries[:, None, :, 1:].detach().to(dtype)  # dropped tracks: their query position
                record.starts = list(part.starts)
                record.coords = [[filler.expand(B, v.shape[1], N, 2).clone() for _ in window]
                                 for window, v in zip(part.coords, part.vis_logits)]
                record.vis_logits = [torch.full((B, v.shape[1], N), -VIS_INIT_LOGIT, device=video.device,
                                                dtype=v.dtype) for v in part.vis_logits]
            for w, window in enumerate(part.coords):
                for i, coords in enumerate(window):
                    record.coords[w][i][rows, :, cols] = coords
                record.vis_logits[w][rows, :, cols] = part.vis_logits[w]
        if record is None:
            return tracks, vis
        record.valid = (queries[:, None, :, 0].long() <= torch.arange(T, device=video.device)[None, :, None]) \
            & keep[:, None, :]
        record.fmaps = fmaps
        return tracks, vis, record

    def forward(self, video: Tensor, queries: Tensor, iters: int | None = None, return_all: bool = False,
                track_valid: Tensor | None = None, backward_tracking: bool = False):
        """Track ``queries`` ``[B, N, 3]`` (t, x, y pixels of ``video``) through ``video`` ``[B, T, 3, H, W]``.

        ``track_valid`` ``[B, N]`` bool marks real tracks (None: all): the others (padding) are not tracked and
        come back at their query position, visibility 0. ``backward_tracking``: CoTracker's
        ``backward_tracking``; frames before each query's frame take the re-reversed predictions of the
        time-reversed clip with queries at ``T - 1 - t`` (the :class:`WindowPredictions` of ``return_all`` are
        the forward pass's).

        Returns ``(tracks [B, T, N, 2] pixels of video, visibility [B, T, N] probabilities)``, plus the tracker's
        :class:`WindowPredictions` (at the model resolution) when ``return_all``.
        """
        iters = self.eval_iters if iters is None else iters
        video, queries, scale = self._to_model_resolution(video, queries)
        keep = None if track_valid is None else track_valid.to(device=video.device, dtype=torch.bool)
        out = self._track(video, queries, iters, keep, return_all=return_all)
        tracks, vis = out[0], out[1]
        if backward_tracking:
            tracks, vis = self._with_backward(video, queries, tracks, vis, iters, keep)
        tracks = tracks / scale.to(tracks.dtype)
        return (tracks, vis, *out[2:])

    def _to_model_resolution(self, video: Tensor, queries: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``video`` ``[B, T, 3, H, W]`` resized to the model resolution (bilinear, corners aligned, as
        CoTracker's evaluator), ``queries`` ``[B, N, 3]`` scaled with it, and the ``[2]`` (x, y) scale."""
        H, W = video.shape[-2:]
        scale = self._scale((H, W), video.device).to(queries.dtype)
        size = tuple(self.tracker_config.model_resolution)
        if (H, W) != size:
            B, T = video.shape[:2]
            video = F.interpolate(video.flatten(0, 1), size=size, mode="bilinear",
                                  align_corners=True).unflatten(0, (B, T))
        return video, torch.cat([queries[..., :1], queries[..., 1:] * scale], dim=-1), scale

    @torch.no_grad()
    def track_single_point(self, video: Tensor, queries: Tensor, iters: int | None = None,
                           track_valid: Tensor | None = None, backward_tracking: bool = False) -> tuple[Tensor, Tensor]:
        """CoTracker2's TAP-Vid protocol (its ``EvaluationPredictor`` with ``single_point=True``): each query
        tracked alone, on the clip cut at its frame, with its support points (:mod:`.protocol`).

        ``video`` ``[B, T, 3, H, W]`` in [0, 1], ``queries`` ``[B, N, 3]`` (t frame index, x, y pixels of
        ``video``); ``track_valid`` ``[B, N]`` bool as in :meth:`forward`. ``backward_tracking``: frames before
        each query take the re-reversed predictions of the same protocol on the reversed video (CoTracker's
        strided evaluation). Without it those frames hold the query position, visibility 0 (CoTracker leaves
        zeros; TAP-Vid's "first" mode does not score them). Queries within ``window_len // 2`` frames of the
        end (a clip too short for one window) keep their query position, visibility 0, on every frame.

        Returns ``(tracks [B, T, N, 2] pixels (x, y) of video, visibility [B, T, N] probabilities)``.
        """
        iters = self.eval_iters if iters is None else iters
        video, queries, scale = self._to_model_resolution(video, queries)
        keep = None if track_valid is None else track_valid.to(device=video.device, dtype=torch.bool)
        tracks, vis = self._single_point(video, queries, iters, keep)
        if backward_tracking:
            tracks, vis = self._with_backward(video, queries, tracks, vis, iters, keep, self._single_point)
        return tracks / scale.to(tracks.dtype), vis

    def _single_point(self, video: Tensor, queries: Tensor, iters: int, keep: Tensor | None) -> tuple[Tensor, Tensor]:
        """:meth:`track_single_point` at the model resolution (``video`` and ``queries`` already there)."""
        B, T = video.shape[:2]
        N = queries.shape[1]
        hw = tuple(self.tracker_config.model_resolution)
        tracks = queries[:, None, :, 1:].float().expand(B, T, N, 2).clone()
        vis = torch.zeros((B, T, N), device=video.device)
        frames = queries[..., 0].round().long()
        for b in range(B):
            rows = torch.arange(N, device=video.device) if keep is None else keep[b].nonzero().flatten()
            bad = rows[(frames[b, rows] < 0) | (frames[b, rows] >= T)]
            if bad.numel():
                raise ValueError(f"queries: query frame {int(frames[b, bad[0]])} of track {int(bad[0])} (video "
                                 f"{b}) is outside the video's {T} frames")
            for t in frames[b, rows].unique().tolist():
                if not self.tracker.window_starts(T - t):
                    # A clip of at most window_len // 2 frames holds no window: CoTracker returns (0, 0) at
                    # visibility 0.5 there; the query position (visibility 0) is kept instead.
                    continue
                # The features depend on the clip alone (VGGT's reference frame becomes the query's frame), so
                # queries sharing a frame share them; each query is its own batch row of the tracker.
                clip = video[b:b + 1, t:]
                pad = self.tracker.padded_length(T - t) - (T - t)
                if pad:
                    clip = torch.cat([clip, clip[:, -1:].expand(-1, pad, -1, -1, -1)], dim=1)
                fmaps = self.features(clip).float()
                for chunk in rows[frames[b, rows] == t].split(self.single_point_batch):
                    q = torch.stack([support_queries(queries[b, n, 1:].float(), hw, self.support_grid,
                                                     self.local_grid, self.local_extent) for n in chunk.tolist()])
                    out_tracks, out_vis = self.tracker.forward_fmaps(fmaps.expand(len(chunk), -1, -1, -1, -1), q,
                                                                     T - t, iters=iters)
                    tracks[b, t:, chunk] = out_tracks[:, :, 0].transpose(0, 1).to(tracks.dtype)
                    vis[b, t:, chunk] = out_vis[:, :, 0].transpose(0, 1).to(vis.dtype)
        return tracks, vis

    def _with_backward(self, video: Tensor, queries: Tensor, tracks: Tensor, vis: Tensor, iters: int,
                       keep: Tensor | None, track=None) -> tuple[Tensor, Tensor]:
        """CoTracker's ``_compute_backward_tracks``: the reversed clip, queries at ``T - 1 - t``, re-reversed
        predictions on the frames strictly before each query's frame (``track``: the tracking function at the
        model resolution, :meth:`_track` by default)."""
        T = video.shape[1]
        inv_queries = torch.cat([(T - 1) - queries[..., :1], queries[..., 1:]], dim=-1)
        inv_tracks, inv_vis = (track or self._track)(video.flip(1), inv_queries, iters, keep)
        before = torch.arange(T, device=video.device)[None, :, None] < queries[:, None, :, 0]  # [B, T, N]
        tracks = torch.where(before[..., None], inv_tracks.flip(1).to(tracks.dtype), tracks)
        vis = torch.where(before, inv_vis.flip(1).to(vis.dtype), vis)
        return tracks, vis

    def _correspondence_loss(self, fmaps: Tensor, batch: dict, queries: Tensor, scale: Tensor) -> Tensor:
        """:func:`correspondence_loss` of ``fmaps`` ``[B, T, C, h, w]`` (the clip at the model resolution), for the
        batch's tracks; ``queries`` at the model resolution, ``scale`` from the video's pixels to it."""
        visible = batch["visibility"].bool() & batch["valid"].bool()
        return correspondence_loss(fmaps, queries, batch["tracks"].to(fmaps.dtype) * scale.to(fmaps.dtype), visible,
                                   self.tracker_config.stride, temperature=self.correspondence_temperature)

    def _feature_warmup_loss(self, batch: dict) -> dict[str, Tensor]:
        """The first ``feature_warmup_steps`` training steps: the correspondence loss alone, no tracker pass."""
        video, queries, scale = self._to_model_resolution(batch["video"], batch["queries"])
        term = self._correspondence_loss(self.features(video).float(), batch, queries, scale)
        # A zero with every tracker parameter in the graph: DDP (find_unused_parameters off) expects a gradient
        # for each parameter on every step. Those zeros are dropped before the optimiser step (below).
        unused = sum(p.sum() for p in self.tracker.parameters() if p.requires_grad) * 0.0
        return {"loss": term + unused, "correspondence": term.detach()}

    def _in_feature_warmup(self) -> bool:
        return self._trainer is not None and self.global_step < self.feature_warmup_steps

    def on_before_optimizer_step(self, optimizer) -> None:
        super().on_before_optimizer_step(optimizer)
        if self._in_feature_warmup():
            # No gradient, not a zero one: AdamW's weight decay and moments leave a parameter without one alone.
            for p in self.tracker.parameters():
                p.grad = None

    def compute_loss(self, batch: dict, stage: str) -> tuple[dict[str, Tensor], dict]:
        self._check_batch(batch, ("video", "queries", "tracks", "visibility", "valid"))
        if stage != "train":
            self._check_query_mode(batch)
        elif self._in_feature_warmup():
            return self._feature_warmup_loss(batch), {}
        iters = self.train_iters if stage == "train" else self.eval_iters
        track_valid = batch["valid"].bool().any(dim=1)  # [B, N]: False on padded tracks
        # TAP-Vid's strided mode also scores the frames before each query: CoTracker's backward tracking, in
        # evaluation (the losses use the forward pass's windows).
        backward = stage in ("val", "test") and self.query_mode == "strided"
        tracks, visibility, record = self(batch["video"], batch["queries"], iters=iters, return_all=True,
                                          track_valid=track_valid, backward_tracking=backward)
        scale = self._scale(tuple(batch["video"].shape[-2:]), tracks.device)
        gt = batch["tracks"].to(tracks.dtype) * scale.to(tracks.dtype)
        # Visibility logits (a proper BCE), where CoTracker2 feeds sigmoids into its logit formula.
        vis_logits = [v.float() for v in record.vis_logits]
        terms = cotracker2_losses(record.coords, vis_logits, gt, batch["visibility"], batch["valid"],
                                  batch["queries"][..., 0], self.tracker_config.window_len, gamma=self.gamma,
                                  vis_weight=self.vis_weight, vis_from_logits=True)
        losses = {"loss": terms["total"], "flow": terms["flow"], "visibility": terms["visibility"]}
        if self.correspondence_weight > 0:
            # The feature maps are the padded clip's at the model resolution: its first T frames, queries scaled.
            queries = torch.cat([batch["queries"][..., :1], batch["queries"][..., 1:] * scale.to(tracks.dtype)], -1)
            T = gt.shape[1]
            term = self.correspondence_weight * self._correspondence_loss(record.fmaps[:, :T], batch, queries, scale)
            losses["correspondence"] = term
            losses["loss"] = losses["loss"] + term
        if stage in ("val", "test") and self.eval_protocol == "single_point":
            # The metrics take CoTracker2's published protocol; the losses above stay the joint pass's, which is
            # what training optimises.
            tracks, visibility = self.track_single_point(batch["video"], batch["queries"], iters=iters,
                                                         track_valid=track_valid, backward_tracking=backward)
        return losses, {"tracks": tracks, "visibility": visibility}

    def update_metrics(self, batch: dict, outputs: dict, stage: str) -> None:
        metric = self.metrics[stage]
        H, W = batch["video"].shape[-2:]
        valid = batch["valid"].bool()
        # Video by video: padded tracks (never valid) are dropped, and where ground truth is missing a point
        # counts as occluded.
        for b in range(valid.shape[0]):
            keep = valid[b].any(dim=0)
            if not keep.any():
                continue
            metric.update(batch["queries"][b:b + 1, keep], batch["tracks"][b:b + 1, :, keep],
                          (batch["visibility"][b] & valid[b])[None][:, :, keep],
                          outputs["tracks"][b:b + 1, :, keep].float(), outputs["visibility"][b:b + 1, :, keep],
                          image_size=(H, W))

    # ------------------------------------------------------------------------------------------------
    def log_examples(self, batch: dict, outputs: dict, batch_idx: int) -> None:
        """Video 0: predicted (red) vs ground-truth (green) points on a few frames."""
        valid = batch["valid"][0].bool()
        keep = valid.any(dim=0)
        H = batch["video"].shape[-2]
        image = compare_tracks(batch["video"][0], outputs["tracks"][0][:, keep].float().cpu().numpy(),
                               batch["tracks"][0][:, keep].float().cpu().numpy(),
                               (batch["visibility"][0] & valid)[:, keep].cpu().numpy(),
                               outputs["visibility"][0][:, keep].float().cpu().numpy(),
                               num_frames=self.num_example_frames, scale=max(1.0, float(-(-128 // H))),
                               visibility_threshold=self.visibility_threshold)
        log_images(self, "val/tracks", [image], caption="ground truth green, prediction red (ring: predicted occluded)")

    def predict_step(self, batch: dict, batch_idx: int, dataloader_idx: int = 0) -> dict:
        """``{"tracks": [B, T, N, 2] pixels, "visibility": [B, T, N] probabilities}`` for the batch's queries."""
        self._check_batch(batch, ("video", "queries"))
        tracks, visibility = self(batch["video"], batch["queries"], iters=self.eval_iters)
        return {"tracks": tracks, "visibility": visibility}
