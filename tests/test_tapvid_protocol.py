"""CoTracker2's TAP-Vid protocol (``eval_protocol: single_point``) checked against a small reimplementation here.

The reference below follows co-tracker's ``EvaluationPredictor`` (CoTracker2 release): resize to the model
resolution with corners aligned, one tracker call per query on the clip cut at its frame, the query first and then
a local grid (around the query) and a global grid (over the frame), all on frame 0, tracks scaled back. It calls
the task's own feature network and tracker (B = 1), so the two computations run the same arithmetic in this
process: a random-init tracker turns last-bit differences into pixels, and no stored numbers are compared.
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
import torch.nn.functional as F
import yaml
from torch.utils.data import default_collate

from vggt_ft.backbone import VGGTBackbone
from vggt_ft.cli import main
from vggt_ft.tasks.tracking import TapVidDataset, TrackingTask, compute_tapvid_metrics
from vggt_ft.tasks.tracking.protocol import cotracker_grid, support_queries

TRACKER = dict(window_len=4, model_resolution=(56, 56), num_virtual_tracks=8, hidden_size=64, num_heads=4,
               space_depth=1, time_depth=1, latent_dim=32)
GRID, LOCAL, EXTENT, ITERS = 3, 2, 10.0, 2


def _task(**kwargs) -> TrackingTask:
    # zero_init_updates=False: the untrained tracker moves points, so tracks depend on every input.
    torch.manual_seed(0)
    args = dict(tracker=dict(TRACKER), zero_init_updates=False, eval_iters=ITERS, eval_protocol="single_point",
                support_grid=GRID, local_grid=LOCAL, local_extent=EXTENT, single_point_batch=1)
    backbone = VGGTBackbone("tiny", heads=["track_features"], verbose=False)
    return TrackingTask(backbone, **{**args, **kwargs}).eval()


@pytest.fixture(scope="module")
def task() -> TrackingTask:
    return _task()


# ------------------------------------------------------------------------------------ the reference


def ref_grid(size: int, extent_hw, center_yx=None) -> list[tuple[float, float]]:
    """co-tracker's ``get_points_on_a_grid``: (x, y), row-major, margin W / 64 on both axes."""
    H, W = extent_hw
    cy, cx = (H / 2, W / 2) if center_yx is None else center_yx
    margin = W / 64
    ys = torch.linspace(margin - H / 2 + cy, H / 2 + cy - margin, size)
    xs = torch.linspace(margin - W / 2 + cx, W / 2 + cx - margin, size)
    return [(float(xs[j]), float(ys[i])) for i in range(size) for j in range(size)]


@torch.no_grad()
def ref_single_point(task: TrackingTask, video, queries, support=GRID, local=LOCAL, extent=EXTENT, iters=ITERS):
    """``video`` [1, T, 3, H, W], ``queries`` [1, N, 3] -> tracks [1, T, N, 2] (NaN before each query), vis."""
    _, T, _, H, W = video.shape
    h, w = task.tracker_config.model_resolution
    S = task.tracker_config.window_len
    if (H, W) != (h, w):
        video = F.interpolate(video[0], size=(h, w), mode="bilinear", align_corners=True)[None]
    sx, sy = torch.tensor((w - 1) / (W - 1)), torch.tensor((h - 1) / (H - 1))
    N = queries.shape[1]
    tracks, vis = torch.full((1, T, N, 2), float("nan")), torch.full((1, T, N), float("nan"))
    for n in range(N):
        t = int(queries[0, n, 0])
        if T - t <= S // 2:  # no whole window in the clip: the query stays put, not visible
            tracks[0, t:, n], vis[0, t:, n] = queries[0, n, 1:], 0.0
            continue
        x, y = queries[0, n, 1] * sx, queries[0, n, 2] * sy
        points = [(x.item(), y.item())]
        if local:
            points += ref_grid(local, (extent, extent), (y.item(), x.item()))
        if support:
            points += ref_grid(support, (h, w))
        q = torch.tensor([[0.0, px, py] for px, py in points])[None]
        clip = video[:, t:]
        while clip.shape[1] % S:
            clip = torch.cat([clip, clip[:, -1:]], dim=1)
        out_tracks, out_vis = task.tracker.forward_fmaps(task.features(clip).float(), q, T - t, iters=iters)
        tracks[0, t:, n, 0] = out_tracks[0, :, 0, 0] * ((W - 1) / (w - 1))
        tracks[0, t:, n, 1] = out_tracks[0, :, 0, 1] * ((H - 1) / (h - 1))
        vis[0, t:, n] = out_vis[0, :, 0]
    return tracks, vis


def _video(T=10, H=40, W=48, seed=1):
    return torch.rand(1, T, 3, H, W, generator=torch.Generator().manual_seed(seed))


QUERIES = torch.tensor([[[0, 10.0, 12.0], [3, 30.0, 20.0], [0, 5.0, 33.0], [3, 41.5, 8.25], [8, 20.0, 20.0]]])


def _close(a, b, where):
    # Output-side rounding only (CoTracker multiplies by (W - 1) / (W' - 1), the task divides by its inverse).
    assert torch.allclose(a, b, atol=1e-4, rtol=0), f"{where}: max difference {float((a - b).abs().max())}"


# ---------------------------------------------------------------------------------------------- tests


def test_support_point_layout():
    # Defaults: CoTracker2's 5x5 global and 8x8 local grids, 1 + 64 + 25 points, all on the clip's frame 0.
    q = support_queries(torch.tensor([100.25, 200.5]), (384, 512), 5, 8, 50.0)
    assert q.shape == (1 + 64 + 25, 3) and (q[:, 0] == 0).all()
    assert q[0, 1:].tolist() == [100.25, 200.5]  # the query comes first: its track is output 0
    # Global grid: margin 512 / 64 = 8 on both axes, P_ij = (8 + 124 j, 8 + 92 i) row-major (co-tracker's docstring).
    want = torch.tensor([[8 + 124.0 * j, 8 + 92.0 * i] for i in range(5) for j in range(5)])
    assert torch.allclose(q[65:, 1:], want, atol=1e-4)
    # Local grid: a 50-pixel square around the query, margin 50 / 64, 8 x 8.
    local = q[1:65, 1:]
    step = (50 - 2 * 50 / 64) / 7
    want = torch.tensor([[100.25 - 25 + 50 / 64 + step * j, 200.5 - 25 + 50 / 64 + step * i]
                         for i in range(8) for j in range(8)])
    assert torch.allclose(local, want, atol=1e-4)
    assert torch.allclose(local.mean(0), torch.tensor([100.25, 200.5]), atol=1e-4)  # centred on the query
    assert torch.equal(q[1:, 1:], torch.tensor(ref_grid(8, (50, 50), (200.5, 100.25)) + ref_grid(5, (384, 512))))
    # Sizes of 0 leave a grid out; size 1 is the centre.
    assert support_queries(torch.tensor([3.0, 4.0]), (56, 56), 0, 0, 10.0).shape == (1, 3)
    assert support_queries(torch.tensor([3.0, 4.0]), (56, 56), 2, 0, 10.0).shape == (5, 3)
    assert cotracker_grid(1, (56, 64)).tolist() == [[32.0, 28.0]]
    with pytest.raises(ValueError, match="grid size"):
        cotracker_grid(0, (56, 56))


def test_matches_the_reference_with_resize_and_query_frames(task):
    video = _video()  # 40x48: resized to the tracker's 56x56 and back
    tracks, vis = task.track_single_point(video, QUERIES)
    ref_tracks, ref_vis = ref_single_point(task, video, QUERIES)
    after = ~ref_vis.isnan()
    _close(tracks[after[..., None].expand_as(tracks)], ref_tracks[after[..., None].expand_as(ref_tracks)], "tracks")
    _close(vis[after], ref_vis[after], "visibility")
    # Frames before a query's frame: its query position, not visible (TAP-Vid's "first" mode does not score them).
    for n, t in enumerate(QUERIES[0, :, 0].long().tolist()):
        _close(tracks[0, :t, n], QUERIES[0, n, 1:].expand(t, 2), "before the query")
        assert (vis[0, :t, n] == 0).all()
    # Not a trivial agreement: the tracker moves points, and without support points the tracks are others.
    assert (tracks[0, 1:, 0] - QUERIES[0, 0, 1:]).norm(dim=-1).max() > 1.0
    bare_tracks, _ = ref_single_point(task, video, QUERIES, support=0, local=0)
    assert (bare_tracks[after[..., None].expand_as(bare_tracks)]
            - ref_tracks[after[..., None].expand_as(ref_tracks)]).abs().max() > 1e-2
    # Nor is the resize a no-op: the same clip at the model resolution gives other tracks.
    native = F.interpolate(video[0], size=(56, 56), mode="bilinear", align_corners=True)[None]
    native_tracks, _ = task.track_single_point(native, QUERIES)
    assert (native_tracks - tracks).abs().max() > 1e-2


def test_video_at_the_model_resolution_is_not_resampled(task):
    video = _video(H=56, W=56, seed=2)
    tracks, vis = task.track_single_point(video, QUERIES)
    ref_tracks, ref_vis = ref_single_point(task, video, QUERIES)
    after = ~ref_vis.isnan()
    _close(vis[after], ref_vis[after], "visibility")
    _close(tracks[0, 3:, 1], ref_tracks[0, 3:, 1], "tracks")


def test_each_query_is_independent_of_the_others(task):
    video = _video(seed=3)
    tracks, vis = task.track_single_point(video, QUERIES)
    for n in range(QUERIES.shape[1]):
        alone_tracks, alone_vis = task.track_single_point(video, QUERIES[:, n:n + 1])
        assert torch.equal(alone_tracks[:, :, 0], tracks[:, :, n]) and torch.equal(alone_vis[:, :, 0], vis[:, :, n])
    # Padded tracks (track_valid False) are skipped without touching the others.
    valid = torch.tensor([[True, False, True, True, True]])
    masked_tracks, masked_vis = task.track_single_point(video, QUERIES, track_valid=valid)
    assert torch.equal(masked_tracks[:, :, valid[0]], tracks[:, :, valid[0]])
    assert (masked_vis[0, :, 1] == 0).all()
    _close(masked_tracks[0, :, 1], QUERIES[0, 1, 1:].expand(10, 2), "padded track")
    # The joint protocol is different in kind: there the other queries change a query's track.
    with torch.no_grad():
        joint, _ = task(video, QUERIES)
        joint_alone, _ = task(video, QUERIES[:, 3:4])
    assert (joint[:, 3:, 3] - joint_alone[:, 3:, 0]).abs().max() > 1e-2


def test_frames_before_the_query_do_not_matter(task):
    # The clip starts at the query's frame (VGGT's reference frame becomes the query frame).
    video = _video(seed=4)
    changed = video.clone()
    changed[:, :3] = torch.rand(1, 3, 3, 40, 48, generator=torch.Generator().manual_seed(9))
    q = QUERIES[:, 1:2]  # t = 3
    a, va = task.track_single_point(video, q)
    b, vb = task.track_single_point(changed, q)
    assert torch.equal(a, b) and torch.equal(va, vb)
    with torch.no_grad():
        ja, _ = task(video, q)
        jb, _ = task(changed, q)
    assert (ja[:, 3:] - jb[:, 3:]).abs().max() > 1e-3  # the joint pass sees the whole video


def test_batched_queries_are_independent_rows():
    # One window and one update, where rounding is not amplified: batching queries that share a frame into the
    # rows of one tracker call gives each query's own result.
    one, three = _task(eval_iters=1), _task(eval_iters=1, single_point_batch=3)
    video = _video(T=4, seed=5)
    q = torch.tensor([[[0, 10.0, 12.0], [0, 30.0, 20.0], [0, 5.0, 33.0], [1, 41.5, 8.25]]])
    a, va = one.track_single_point(video, q)
    b, vb = three.track_single_point(video, q)
    _close(a, b, "tracks")
    _close(va, vb, "visibility")
    assert (a[0, 1:, 0] - q[0, 0, 1:]).norm(dim=-1).max() > 0.1


def test_bad_protocol_arguments_name_the_field(task):
    with pytest.raises(ValueError, match="eval_protocol"):
        _task(eval_protocol="single")
    with pytest.raises(ValueError, match="support_grid"):
        _task(support_grid=-1)
    with pytest.raises(ValueError, match="query frame 10 .* outside the video's 10 frames"):
        task.track_single_point(_video(), torch.tensor([[[10.0, 1.0, 1.0]]]))


# ------------------------------------------------------------------------------- TAP-Vid evaluation


def _tapvid_entry(seed: int, T: int = 10, n: int = 4) -> dict:
    rng = np.random.default_rng(seed)
    occluded = rng.random((n, T)) < 0.3
    occluded[:, 0] = False  # every track queried early enough to be tracked over several windows
    occluded[1, :4] = True  # one first visible at frame 4
    return {"video": (rng.random((T, 24, 32, 3)) * 255).astype(np.uint8),
            "points": rng.random((n, T, 2)).astype(np.float32), "occluded": occluded}


@pytest.fixture(scope="module")
def tapvid_files(tmp_path_factory):
    root = tmp_path_factory.mktemp("tapvid")
    (root / "tapvid_davis.pkl").write_bytes(pickle.dumps({"bear": _tapvid_entry(0)}))
    (root / "tapvid_rgb_stacking.pkl").write_bytes(pickle.dumps([_tapvid_entry(1)]))
    (root / "kinetics").mkdir()
    (root / "kinetics" / "0000_of_0010.pkl").write_bytes(pickle.dumps([_tapvid_entry(2)]))
    return {"davis": root / "tapvid_davis.pkl", "rgb_stacking": root / "tapvid_rgb_stacking.pkl",
            "kinetics": root / "kinetics"}


@pytest.mark.parametrize("query_mode", ["first", "strided"])
@pytest.mark.parametrize("kind", ["davis", "rgb_stacking", "kinetics"])
def test_tapvid_evaluation_runs_the_protocol(kind, query_mode, tapvid_files):
    # visibility_threshold 0.5: the untrained tracker's probabilities straddle it (none reach CoTracker's 0.9).
    task = _task(query_mode=query_mode, visibility_threshold=0.5)
    data = TapVidDataset(tapvid_files[kind], kind, query_mode=query_mode, resize=(32, 40))
    batch = default_collate([data[0]])
    with torch.no_grad():
        losses, outputs = task.compute_loss(batch, "test")
    task.update_metrics(batch, outputs, "test")
    got = task.metrics["test"].compute()

    video, queries = batch["video"], batch["queries"]
    tracks, vis = ref_single_point(task, video, queries)
    if query_mode == "strided":  # CoTracker's evaluator: the reversed video fills the frames before each query
        T = video.shape[1]
        inv = torch.cat([(T - 1) - queries[..., :1], queries[..., 1:]], dim=-1)
        back_tracks, back_vis = ref_single_point(task, video.flip(1), inv)
        before = vis.isnan()
        tracks = torch.where(before[..., None], back_tracks.flip(1), tracks)
        vis = torch.where(before, back_vis.flip(1), vis)
    assert not vis.isnan().any() or query_mode == "first"
    _close(outputs["visibility"][~vis.isnan()], vis[~vis.isnan()], "visibility")
    scored = ~vis.isnan()[..., None].expand_as(tracks)
    _close(outputs["tracks"][scored], tracks[scored], "tracks")

    # The benchmark's numbers from the reference predictions, at TAP-Vid's 256x256, visible where p > 0.5.
    scale = np.array([256 / 40, 256 / 32])
    to_np = lambda x: x.double().numpy()  # noqa: E731
    vis_np = np.nan_to_num(to_np(vis))
    want = compute_tapvid_metrics(
        query_points=to_np(queries)[..., [0, 2, 1]],
        gt_occluded=~batch["visibility"].numpy().transpose(0, 2, 1),
        gt_tracks=to_np(batch["tracks"]).transpose(0, 2, 1, 3) * scale,
        pred_occluded=~(vis_np > 0.5).transpose(0, 2, 1),
        pred_tracks=np.nan_to_num(to_np(tracks)).transpose(0, 2, 1, 3) * scale,
        query_mode=query_mode)
    for key in ("average_jaccard", "average_pts_within_thresh", "occlusion_accuracy"):
        assert abs(float(got[key]) - float(want[key].mean())) < 1e-6, key
    # The threshold is the task's: at 0.9 every prediction is occluded, and the occlusion accuracy is another.
    strict = compute_tapvid_metrics(
        query_points=to_np(queries)[..., [0, 2, 1]], gt_occluded=~batch["visibility"].numpy().transpose(0, 2, 1),
        gt_tracks=to_np(batch["tracks"]).transpose(0, 2, 1, 3) * scale,
        pred_occluded=~(vis_np > 0.9).transpose(0, 2, 1),
        pred_tracks=np.nan_to_num(to_np(tracks)).transpose(0, 2, 1, 3) * scale, query_mode=query_mode)
    assert abs(float(strict["occlusion_accuracy"].mean()) - float(got["occlusion_accuracy"])) > 1e-3
    assert torch.isfinite(losses["loss"])


def test_table8_preset_sets_the_protocol(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["fit", "tracking", "configs/paper/tracking-kubric.yaml", "configs/paper/tapvid-table8.yaml",
              "--print_config"])
    assert exit_info.value.code in (0, None)
    config = yaml.safe_load(capsys.readouterr().out)
    model = config["model"]["init_args"]
    assert (model["eval_protocol"], model["support_grid"], model["local_grid"], model["local_extent"]) == \
        ("single_point", 5, 8, 50.0)
    assert (model["eval_iters"], model["visibility_threshold"], model["query_mode"]) == (6, 0.9, "first")
    assert model["tracker"]["model_resolution"] == [384, 512]
    test = config["data"]["init_args"]["test"]
    assert test["class_path"].endswith("TapVidDataset")
    assert (test["init_args"]["resize"], test["init_args"]["point_scale"], test["init_args"]["query_mode"]) == \
        ([256, 256], "cotracker", "first")
