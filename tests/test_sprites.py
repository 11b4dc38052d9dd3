"""SpriteTracks, the second tracking generator: its tracks are exact where it says so, and follow the picture."""

import numpy as np
import pytest
import torch

from vggt_ft.tasks.tracking import SpriteTracks


def _colour_at(video: torch.Tensor, t: int, xy: torch.Tensor) -> torch.Tensor:
    """Bilinear ``[N, 3]`` colours of frame ``t`` at pixels ``xy [N, 2]`` (pixel centres at integers)."""
    _, _, H, W = video.shape
    grid = torch.stack([xy[:, 0] / (W - 1), xy[:, 1] / (H - 1)], dim=-1) * 2 - 1
    return torch.nn.functional.grid_sample(video[t:t + 1], grid[None, None].float(), align_corners=True)[0, :, 0].T


def test_identical_frames_and_tracks_that_stay_at_their_queries():
    s = SpriteTracks(1, num_frames=6, motion="identical", seed=1)[0]
    assert torch.equal(s["video"], s["video"][:1].expand_as(s["video"]))
    keep = s["valid"][0]
    assert keep.sum() > 50
    assert torch.equal(s["tracks"][:, keep], s["queries"][keep, 1:][None].expand(6, -1, -1))


def test_a_constant_shift_moves_every_track_and_the_picture_by_it():
    s = SpriteTracks(1, num_frames=5, motion="shift", shift=(2.0, 1.0), seed=2)[0]
    keep = s["valid"][0]
    steps = s["tracks"][1:, keep] - s["tracks"][:-1, keep]
    assert torch.allclose(steps, torch.tensor([2.0, 1.0]).expand_as(steps), atol=1e-4)
    video = s["video"]  # frame t+1 at (x + 2, y + 1) shows frame t's (x, y)
    assert torch.allclose(video[1:, :, 1:, 2:], video[:-1, :, :-1, :-2], atol=1e-5)


@pytest.mark.parametrize("seed", [0, 100])
def test_visible_tracks_keep_their_colour_and_hidden_ones_do_not(seed):
    torch.manual_seed(0)
    moved, random, hidden, moves = [], [], 0, []
    for s in SpriteTracks(4, num_frames=12, num_tracks=128, point_labels=True, seed=seed):
        video, tracks, vis, queries = s["video"], s["tracks"], s["visibility"], s["queries"]
        flat = ~s["textured"] & s["valid"][0]  # one colour: a tracked point shows it exactly (away from edges)
        first = queries[:, 0].long()
        start = torch.stack([_colour_at(video, int(first[i]), queries[i:i + 1, 1:])[0] for i in range(len(first))])
        for t in range(12):
            here = _colour_at(video, t, tracks[t])
            moved.append((here - start).abs().amax(dim=1)[vis[t] & flat])
            random.append((here[torch.randperm(len(here))] - start).abs().amax(dim=1)[vis[t] & flat])
        hidden += int((~vis & s["valid"]).sum())
        moves.append((tracks[-1] - tracks[0]).norm(dim=-1)[s["valid"][0]])
    moved, random = torch.cat(moved), torch.cat(random)
    assert len(moved) > 50
    assert moved.median() < 0.02 and random.median() > 0.1, (moved.median(), random.median())
    assert hidden > 0, "no point is ever hidden"
    assert torch.cat(moves).median() > 2.0, "nothing moves"


def test_scenes_are_seeded_and_arguments_checked():
    a, b = SpriteTracks(2, seed=4), SpriteTracks(2, seed=4)
    assert torch.equal(a[1]["video"], b[1]["video"]) and torch.equal(a[1]["tracks"], b[1]["tracks"])
    assert not torch.equal(a[0]["video"], a[1]["video"])
    assert "textured" not in a[0] and set(SpriteTracks(1, point_labels=True)[0]) - set(a[0]) == {"on_background",
                                                                                                  "textured"}
    with pytest.raises(ValueError, match="motion must be one of"):
        SpriteTracks(1, motion="walk")
    with pytest.raises(ValueError, match="background_fraction"):
        SpriteTracks(1, background_fraction=1.5)
    with pytest.raises(IndexError):
        a[2]
    assert np.isclose(SpriteTracks(1, num_sprites=0, point_labels=True)[0]["on_background"].float().mean().item(), 1.0)


@pytest.mark.parametrize("kind,point_scale", [("davis", "cotracker"), ("davis", "tapnet"),
                                              ("rgb_stacking", "pixel_centers")])
def test_written_as_tapvid_the_samples_read_back_as_they_were(kind, point_scale, tmp_path):
    from vggt_ft.tasks.tracking import TapVidDataset, write_tapvid

    samples = [SpriteTracks(2, num_frames=5, seed=9)[i] for i in range(2)]
    path = write_tapvid(samples, tmp_path / "sprites.pkl", kind=kind, point_scale=point_scale)
    read = TapVidDataset(path, kind, resize=None, point_scale=point_scale)
    assert len(read) == 2
    for s, r in zip(samples, read):
        keep = s["valid"].all(0)
        assert torch.equal((s["video"] * 255).round() / 255, r["video"])
        # TapVidDataset orders tracks by query frame as TAP-Vid's "first" queries do: compare as sets of rows
        ours = torch.cat([s["tracks"][:, keep], s["visibility"][:, keep, None].float()], -1).permute(1, 0, 2)
        theirs = torch.cat([r["tracks"], r["visibility"][..., None].float()], -1).permute(1, 0, 2)
        key = lambda rows: rows[torch.argsort(rows[:, 0, 0] * 1e4 + rows[:, 0, 1])]  # noqa: E731
        assert torch.allclose(key(ours), key(theirs), atol=1e-3)
    (tmp_path / "dup.pkl").unlink(missing_ok=True)
    with pytest.raises(ValueError, match="named"):
        write_tapvid([samples[0], samples[0]], tmp_path / "dup.pkl")
    assert not (tmp_path / "dup.pkl").exists()
