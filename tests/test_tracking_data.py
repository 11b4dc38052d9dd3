"""Tracking datasets on tiny fixtures written in the documented layouts (Kubric MOVi-F, TAP-Vid) and synthetic."""

from __future__ import annotations

import pickle

import cv2
import numpy as np
import pytest
import torch

from vggt_ft.tasks.tracking.data import (
    AugmentConfig,
    KubricMovifDataset,
    SyntheticTracks,
    TapVidDataset,
    queries_first,
    queries_strided,
)

KH, KW, KT, KN = 40, 48, 6, 20  # Kubric fixture: frame size, frames, tracks


def _kubric_coords(n_tracks=KN, t=KT):
    n = np.arange(n_tracks)[:, None]
    tt = np.arange(t)[None, :]
    # Unique per track and frame, inside the 48x40 frames: track n at frame t is (2 + 2n + t/4, 3 + n + t/2).
    return np.stack(np.broadcast_arrays(2 + 2 * n + 0.25 * tt, 3 + n + 0.5 * tt), axis=-1).astype(np.float32)


def _write_kubric(root, names=("seq_a", "seq_b", "seq_c")):
    rng = np.random.default_rng(0)
    for s, name in enumerate(names):
        frames = root / name / "frames"
        frames.mkdir(parents=True)
        for t in range(KT):
            rgb = np.zeros((KH, KW, 3), np.uint8)
            rgb[..., 0], rgb[..., 1], rgb[..., 2] = 10 * t, 100 + s, 200  # R encodes the frame index
            cv2.imwrite(str(frames / f"{t:03d}.png"), rgb[..., ::-1])  # OpenCV writes BGR
        occluded = rng.random((KN, KT)) < 0.4
        occluded[0] = True  # never visible: must never be sampled
        np.save(root / name / f"{name}.npy", {"coords": _kubric_coords(), "visibility": occluded})


@pytest.fixture
def kubric_root(tmp_path):
    root = tmp_path / "kubric_movi_f_tracks"
    _write_kubric(root)
    return root


def _check_sample(sample, T, N, H, W):
    assert sample["video"].shape == (T, 3, H, W) and sample["video"].dtype == torch.float32
    assert 0.0 <= sample["video"].min() and sample["video"].max() <= 1.0
    assert sample["tracks"].shape == (T, N, 2) and sample["tracks"].dtype == torch.float32
    assert sample["visibility"].shape == (T, N) and sample["visibility"].dtype == torch.bool
    assert sample["valid"].shape == (T, N) and sample["valid"].dtype == torch.bool
    assert sample["queries"].shape == (N, 3) and sample["queries"].dtype == torch.float32
    assert isinstance(sample["name"], str)
    assert sample["query_mode"] in ("first", "strided")
    # Every valid track is queried at a frame where it is visible, at its position there.
    q = sample["queries"]
    for j in torch.nonzero(sample["valid"][0]).flatten().tolist():
        t = int(q[j, 0])
        assert q[j, 0] == t and sample["visibility"][t, j], j
        torch.testing.assert_close(q[j, 1:], sample["tracks"][t, j])


def test_kubric_unaugmented_units_and_visibility_flip(kubric_root):
    ds = KubricMovifDataset(kubric_root, seq_len=4, traj_per_sample=8, crop_size=(KH, KW), augment=False, seed=3)
    assert len(ds) == 3 and ds.seq_names == ["seq_a", "seq_b", "seq_c"]
    coords = _kubric_coords()
    for index in range(3):
        s = ds[index]
        _check_sample(s, 4, 8, KH, KW)
        assert s["name"] == ds.seq_names[index]
        occluded = np.load(kubric_root / s["name"] / f"{s['name']}.npy", allow_pickle=True).item()["visibility"]
        # RGB order (R = 10 t, B = 200) and the window start from the R channel.
        start = round(s["video"][0, 0, 0, 0].item() * 255 / 10)
        torch.testing.assert_close(s["video"][:, 0, 5, 5] * 255, 10.0 * torch.arange(start, start + 4).float())
        assert s["video"][:, 2].mul(255).round().eq(200).all()
        assert s["valid"].all()
        for j in range(8):
            n = round((s["tracks"][0, j, 1].item() - 3 - 0.5 * start))  # y = 3 + n + t/2 identifies the track
            np.testing.assert_allclose(s["tracks"][:, j].numpy(), coords[n, start:start + 4])
            np.testing.assert_array_equal(s["visibility"][:, j].numpy(), ~occluded[n, start:start + 4])
            assert s["visibility"][0, j] or s["visibility"][2, j]  # visible at frame 0 or the middle frame
            if j >= 8 // 4:  # all but the first quarter: queried at the first visible frame
                assert int(s["queries"][j, 0]) == int(np.argmax(~occluded[n, start:start + 4]))


def test_kubric_augmented_is_deterministic(kubric_root):
    kw = dict(seq_len=4, traj_per_sample=6, crop_size=(24, 32))
    a = KubricMovifDataset(kubric_root, seed=7, **kw)
    b = KubricMovifDataset(kubric_root, seed=7, **kw)
    c = KubricMovifDataset(kubric_root, seed=8, **kw)
    for i in range(3):
        sa = a[i]
        _check_sample(sa, 4, 6, 24, 32)
        sb = b[i]
        for key in ("video", "tracks", "visibility", "valid", "queries"):
            assert torch.equal(sa[key], sb[key]), key
        # Visible points lie inside the crop.
        xy = sa["tracks"][sa["visibility"]]
        assert (xy[:, 0] >= 0).all() and (xy[:, 0] <= 31).all() and (xy[:, 1] >= 0).all() and (xy[:, 1] <= 23).all()
    assert not torch.equal(a[0]["video"], c[0]["video"])
    a.set_epoch(1)
    assert not torch.equal(a[0]["video"], b[0]["video"])
    batch = torch.utils.data.default_collate([a[0], a[1]])
    assert batch["video"].shape == (2, 4, 3, 24, 32)


@pytest.mark.parametrize("scale", [1.0, 2.0])
def test_kubric_spatial_augmentation_keeps_tracks_on_the_content(tmp_path, scale):
    # A single bright pixel at every track's position: after padding, scaling, cropping and both flips, the
    # bright spot's intensity centroid must sit on the track.
    root = tmp_path / "k"
    folder = root / "dot" / "frames"
    folder.mkdir(parents=True)
    x, y = 20, 15
    for t in range(3):
        img = np.zeros((KH, KW, 3), np.uint8)
        img[y, x] = 255
        cv2.imwrite(str(folder / f"{t}.png"), img)
    coords = np.tile(np.array([x, y], np.float32), (4, 3, 1))
    np.save(root / "dot" / "dot.npy", {"coords": coords, "visibility": np.zeros((4, 3), bool)})
    cfg = AugmentConfig(eraser_prob=0, replace_prob=0, color_prob=0, blur_prob=0, pad_bounds=(3, 4),
                        resize_lim=(scale, scale), resize_delta=0.0, max_crop_offset=0, flip_prob=1.0)
    ds = KubricMovifDataset(root, seq_len=3, traj_per_sample=4, crop_size=(24, 32), augment=True,
                            augment_config=cfg)
    s = ds[0]
    for t in range(3):
        w = s["video"][t, 0]
        ys, xs = torch.meshgrid(torch.arange(24.0), torch.arange(32.0), indexing="ij")
        centroid = torch.stack([(w * xs).sum() / w.sum(), (w * ys).sum() / w.sum()])
        torch.testing.assert_close(centroid, s["tracks"][t, 0], atol=0.05, rtol=0)


def test_kubric_pads_with_invalid_tracks(kubric_root):
    ds = KubricMovifDataset(kubric_root, seq_len=4, traj_per_sample=64, crop_size=(KH, KW), augment=False)
    s = ds[0]
    _check_sample(s, 4, 64, KH, KW)
    k = int(s["valid"][0].sum())
    assert 0 < k < KN  # track 0 is never visible
    assert not s["valid"][:, k:].any() and not s["visibility"][:, k:].any()
    assert (s["valid"].all(0) | ~s["valid"].any(0)).all()  # valid per track, not per frame


def test_kubric_padded_sample_queries_a_quarter_of_its_tracks_at_random_frames(kubric_root):
    # Too few tracks for traj_per_sample=64: a quarter of the k drawn tracks (k // 4, not min(64 // 4, k)) are
    # queried at a random visible frame, the rest at their first visible frame.
    randomised = 0
    for epoch in range(3):
        ds = KubricMovifDataset(kubric_root, seq_len=KT, traj_per_sample=64, crop_size=(KH, KW), augment=False)
        ds.set_epoch(epoch)
        for index in range(len(ds)):
            s = ds[index]
            assert s["query_mode"] == "first"
            k = int(s["valid"][0].sum())
            assert 8 <= k < 64
            q = s["queries"][:k, 0].long()
            first = torch.argmax(s["visibility"][:, :k].int(), dim=0)
            assert torch.equal(q[k // 4:], first[k // 4:]), (epoch, index, k)
            randomised += int((q[: k // 4] != first[: k // 4]).sum())
    assert randomised > 0  # the quarter does get later visible frames


def test_kubric_split(kubric_root):
    assert KubricMovifDataset(kubric_root, split="train", val_size=1).seq_names == ["seq_a", "seq_b"]
    val = KubricMovifDataset(kubric_root, split="val", val_size=1)
    assert val.seq_names == ["seq_c"] and not val.augment


def test_kubric_errors(tmp_path, kubric_root):
    with pytest.raises(FileNotFoundError, match="missing_root"):
        KubricMovifDataset(tmp_path / "missing_root")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no sequence folders"):
        KubricMovifDataset(tmp_path / "empty")
    with pytest.raises(ValueError, match="fewer than seq_len"):
        KubricMovifDataset(kubric_root, seq_len=KT + 1)[0]
    kw = dict(seq_len=4, traj_per_sample=4, crop_size=(KH, KW), augment=False)
    np.save(kubric_root / "seq_a" / "seq_a.npy", {"coords": _kubric_coords()})
    with pytest.raises(ValueError, match=r"seq_a\.npy: missing field 'visibility'"):
        KubricMovifDataset(kubric_root, **kw)[0]
    np.save(kubric_root / "seq_b" / "seq_b.npy",
            {"coords": _kubric_coords()[:, :, :1], "visibility": np.zeros((KN, KT))})
    with pytest.raises(ValueError, match=r"seq_b\.npy: field 'coords' must be \[N, T, 2\]"):
        KubricMovifDataset(kubric_root, **kw)[1]
    (kubric_root / "seq_c" / "seq_c.npy").unlink()
    with pytest.raises(FileNotFoundError, match="seq_c.npy"):
        KubricMovifDataset(kubric_root, **kw)[2]


# --------------------------------------------------------------------------------------------------------------
# TAP-Vid
# --------------------------------------------------------------------------------------------------------------

VT, VH, VW = 7, 20, 30


def _tapvid_video(seed, n=3, jpeg=False):
    rng = np.random.default_rng(seed)
    video = np.zeros((VT, VH, VW, 3), np.uint8)
    video[..., 0], video[..., 1], video[..., 2] = 200, 60, 10  # flat colour survives JPEG: checks RGB order
    occluded = rng.random((n, VT)) < 0.4
    occluded[0] = True  # never visible: dropped in "first" mode
    occluded[1, :3] = True  # first visible at frame 3
    occluded[1, 3] = False
    entry = {"video": video, "points": rng.random((n, VT, 2)).astype(np.float32), "occluded": occluded}
    if jpeg:
        entry["video"] = [cv2.imencode(".jpg", f[..., ::-1])[1].tobytes() for f in video]
    return entry


@pytest.fixture
def tapvid_files(tmp_path):
    davis = {"bear": _tapvid_video(0), "car": _tapvid_video(1, n=4)}
    (tmp_path / "tapvid_davis.pkl").write_bytes(pickle.dumps(davis))
    stacking = [_tapvid_video(2), _tapvid_video(3)]
    (tmp_path / "tapvid_rgb_stacking.pkl").write_bytes(pickle.dumps(stacking))
    kin = tmp_path / "kinetics"
    kin.mkdir()
    (kin / "0000_of_0010.pkl").write_bytes(pickle.dumps([_tapvid_video(4, jpeg=True), _tapvid_video(5, jpeg=True)]))
    (kin / "0001_of_0010.pkl").write_bytes(pickle.dumps([_tapvid_video(6, jpeg=True)]))
    return {"davis": davis, "stacking": stacking, "dir": tmp_path}


def test_tapvid_davis_first(tapvid_files):
    ds = TapVidDataset(tapvid_files["dir"] / "tapvid_davis.pkl", "davis", "first", resize=(16, 24))
    assert len(ds) == 2
    s = ds[0]
    src = tapvid_files["davis"]["bear"]
    assert s["name"] == "bear"
    _check_sample(s, VT, 2, 16, 24)  # track 0 never visible: dropped
    assert s["valid"].all()
    np.testing.assert_allclose(s["tracks"].numpy(), (src["points"][1:] * [24 - 1, 16 - 1]).transpose(1, 0, 2),
                               rtol=1e-6)
    np.testing.assert_array_equal(s["visibility"].numpy(), ~src["occluded"][1:].T)
    assert s["queries"][0, 0] == 3  # track 1's first visible frame
    torch.testing.assert_close(s["video"][:, 0], torch.full((VT, 16, 24), 200 / 255))
    assert ds[1]["name"] == "car"


def test_tapvid_strided_and_point_scales(tapvid_files):
    path = tapvid_files["dir"] / "tapvid_rgb_stacking.pkl"
    ds = TapVidDataset(path, "rgb_stacking", "strided", resize=None)
    src = tapvid_files["stacking"][1]
    s = ds[1]
    n_queries = int((~src["occluded"][:, 0::5]).sum())  # frames 0 and 5
    _check_sample(s, VT, n_queries, VH, VW)
    assert s["name"] == "1"
    assert set(s["queries"][:, 0].tolist()) <= {0.0, 5.0}
    assert s["query_mode"] == "strided"
    assert TapVidDataset(path, "rgb_stacking", "first", resize=None)[1]["query_mode"] == "first"
    assert (s["queries"][:, 0].diff() >= 0).all()  # ordered by query frame
    p = src["points"][1, 2]
    for scale, expected in (("cotracker", p * [VW - 1, VH - 1]), ("tapnet", p * [VW, VH]),
                            ("pixel_centers", p * [VW, VH] - 0.5)):
        out = TapVidDataset(path, "rgb_stacking", "first", resize=None, point_scale=scale)[1]
        np.testing.assert_allclose(out["tracks"][2, 0].numpy(), expected, rtol=1e-6)


def test_tapvid_kinetics_shards_and_jpeg(tapvid_files):
    ds = TapVidDataset(tapvid_files["dir"] / "kinetics", "kinetics", "first", resize=(32, 32))
    assert len(ds) == 3
    assert [ds[i]["name"] for i in range(3)] == ["0000_of_0010_0", "0000_of_0010_1", "0001_of_0010_0"]
    s = ds[2]
    _check_sample(s, VT, 2, 32, 32)
    rgb = s["video"].mean(dim=(0, 2, 3)) * 255
    torch.testing.assert_close(rgb, torch.tensor([200.0, 60.0, 10.0]), atol=6, rtol=0)


def test_queries_helpers_match_tapvid_rules():
    occ = np.array([[True, True, True, True, True, True], [True, False, True, True, True, False],
                    [False, True, True, True, True, False]])
    pts = np.arange(3 * 6 * 2, dtype=np.float32).reshape(3, 6, 2)
    q, p, o = queries_first(occ, pts)
    assert q[:, 0].tolist() == [1, 0] and p.shape == (2, 6, 2) and o.shape == (2, 6)
    np.testing.assert_array_equal(q[0, 1:], pts[1, 1])
    q, p, o = queries_strided(occ, pts, stride=5)
    assert q[:, 0].tolist() == [0, 5, 5]  # track 2 at frame 0; tracks 1 and 2 at frame 5
    np.testing.assert_array_equal(p[1], pts[1])


def test_tapvid_errors(tapvid_files, tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.pkl"):
        TapVidDataset(tmp_path / "nope.pkl", "davis")
    with pytest.raises(FileNotFoundError, match="kin_missing"):
        TapVidDataset(tmp_path / "kin_missing", "kinetics")
    with pytest.raises(ValueError, match="kind"):
        TapVidDataset(tmp_path / "tapvid_davis.pkl", "sintel")
    bad = dict(tapvid_files["davis"])
    bad["broken"] = {"video": bad["bear"]["video"], "points": bad["bear"]["points"]}
    bad["shape"] = {**bad["bear"], "points": bad["bear"]["points"][:, :3]}
    (tmp_path / "bad.pkl").write_bytes(pickle.dumps(bad))
    ds = TapVidDataset(tmp_path / "bad.pkl", "davis")
    with pytest.raises(ValueError, match=r"bad\.pkl \[broken\]: missing field 'occluded'"):
        ds[2]
    with pytest.raises(ValueError, match=r"bad\.pkl \[shape\] field 'points'"):
        ds[3]
    (tmp_path / "list.pkl").write_bytes(pickle.dumps([1, 2]))
    with pytest.raises(ValueError, match=r"list\.pkl: expected a dict"):
        TapVidDataset(tmp_path / "list.pkl", "davis")


def test_tapvid_refuses_code_in_pickles(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    (tmp_path / "evil.pkl").write_bytes(pickle.dumps({"v": Evil()}))
    with pytest.raises(pickle.UnpicklingError, match="builtins.print"):
        TapVidDataset(tmp_path / "evil.pkl", "davis")


# --------------------------------------------------------------------------------------------------------------
# Synthetic
# --------------------------------------------------------------------------------------------------------------


def test_synthetic_tracks():
    ds = SyntheticTracks(num_scenes=2, num_frames=4, height=56, width=56, num_tracks=16, seed=5, motion="rigid")
    assert len(ds) == 2
    s = ds[1]
    _check_sample(s, 4, 16, 56, 56)
    assert s["name"] == "synthetic_6"
    v = s["valid"].any(0)
    assert (s["visibility"].any(0) == v).all()  # kept tracks are visible at least once
    assert not (s["visibility"] & ~s["valid"]).any()
    assert torch.equal(ds[1]["tracks"], s["tracks"]) and torch.equal(ds[1]["queries"], s["queries"])
    assert not torch.equal(ds[0]["tracks"], s["tracks"])
    # Queries at the first visible frame.
    first = torch.argmax(s["visibility"].int(), dim=0)
    assert torch.equal(s["queries"][v, 0].long(), first[v])


def test_synthetic_tracks_motion_list_alternates_by_scene():
    kw = dict(num_scenes=4, num_frames=3, height=28, width=28, num_tracks=8, seed=3)
    mixed = SyntheticTracks(motion=["rigid", "deform"], **kw)
    for i, motion in enumerate(["rigid", "deform", "rigid", "deform"]):
        alone = SyntheticTracks(motion=motion, **kw)[i]
        assert torch.equal(mixed[i]["tracks"], alone["tracks"]) and torch.equal(mixed[i]["video"], alone["video"])
    assert not torch.equal(mixed[1]["tracks"], SyntheticTracks(motion="rigid", **kw)[1]["tracks"])
    with pytest.raises(ValueError, match="motion"):
        SyntheticTracks(motion=["rigid", "wobble"], **kw)
    with pytest.raises(ValueError, match="motion"):
        SyntheticTracks(motion=[], **kw)


def test_synthetic_tracks_keep_in_memory_renders_each_scene_once(monkeypatch):
    import vggt_ft.tasks.tracking.data as data_module

    calls = []
    render = data_module.render_scene
    monkeypatch.setattr(data_module, "render_scene", lambda cfg: calls.append(cfg.seed) or render(cfg))
    kw = dict(num_scenes=2, num_frames=3, height=28, width=28, num_tracks=8, seed=3)
    kept, fresh = SyntheticTracks(keep_in_memory=True, **kw), SyntheticTracks(**kw)
    first = kept[1]
    first["video"] = None  # a caller's edit of its sample
    again, last = kept[1], kept[-1]
    assert calls.count(4) == 1
    reference = fresh[1]
    assert all(torch.equal(again[k], reference[k]) and torch.equal(last[k], reference[k])
               for k in reference if isinstance(reference[k], torch.Tensor))
    with pytest.raises(IndexError):
        kept[2]


def test_synthetic_tracks_pads_when_too_few_visible():
    ds = SyntheticTracks(num_scenes=1, num_frames=3, height=28, width=28, num_tracks=40, oversample=1, seed=0)
    s = ds[0]
    _check_sample(s, 3, 40, 28, 28)
    k = int(s["valid"].any(0).sum())
    assert k < 40
    assert not s["valid"][:, k:].any() and (s["tracks"][:, k:] == 0).all()


def test_synthetic_tracks_take_camera_motions_in_turn_after_the_motions():
    kw = dict(num_frames=3, height=28, width=28, num_tracks=8, seed=3, motion=["rigid", "deform"])
    mixed, moving = SyntheticTracks(4, camera_motion=[1.0, 0.0], **kw), SyntheticTracks(4, **kw)
    for i in (0, 1):  # scenes 0, 1: rigid and deforming with the camera's usual path
        assert torch.equal(mixed[i]["video"], moving[i]["video"])
    for i in (2, 3):  # scenes 2, 3: the same motions, a still camera
        assert not torch.equal(mixed[i]["video"], moving[i]["video"])
    with pytest.raises(ValueError, match="camera_motion"):
        SyntheticTracks(2, camera_motion=[], **kw)
