"""PhotoWarpTracks, the third tracking generator: photos under a moving virtual camera, tracks that follow them."""

import cv2
import numpy as np
import pytest
import torch

from conftest import need_shared
from test_sprites import _colour_at
from vggt_ft.tasks.tracking import PhotoWarpTracks
from vggt_ft.tasks.tracking.sprites import _value_noise


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    """Three smooth photo-like images (value noise), written as PNG and JPEG."""
    folder = tmp_path_factory.mktemp("photos")
    rng = np.random.default_rng(0)
    for i, (h, w, suffix) in enumerate([(240, 320, "png"), (300, 260, "jpg"), (200, 200, "png")]):
        image = 0.6 * _value_noise(rng, h, w, 12) + 0.4 * _value_noise(rng, h, w, 30)
        cv2.imwrite(str(folder / f"{i}.{suffix}"), (image * 255).astype(np.uint8))
    return folder


def test_still_frames_are_identical_and_tracks_stay_at_their_queries(photos):
    s = PhotoWarpTracks(1, photos, num_frames=6, motion="still", seed=1)[0]
    assert torch.equal(s["video"], s["video"][:1].expand_as(s["video"]))
    keep = s["valid"][0]
    assert keep.sum() > 40
    assert torch.equal(s["tracks"][:, keep], s["queries"][keep, 1:][None].expand(6, -1, -1))


def _colour_errors(dataset):
    torch.manual_seed(0)
    tracked, shuffled, hidden, moves = [], [], 0, []
    for s in dataset:
        video, tracks, vis, queries = s["video"], s["tracks"], s["visibility"], s["queries"]
        first = queries[:, 0].long()
        start = torch.stack([_colour_at(video, int(first[i]), queries[i:i + 1, 1:])[0] for i in range(len(first))])
        for t in range(video.shape[0]):
            here = _colour_at(video, t, tracks[t])
            tracked.append((here - start).abs().amax(dim=1)[vis[t]])
            shuffled.append((here[torch.randperm(len(here))] - start).abs().amax(dim=1)[vis[t]])
        hidden += int((~s["visibility"] & s["valid"]).sum())
        moves.append((tracks[-1] - tracks[0]).norm(dim=-1)[s["valid"][0]])
    return torch.cat(tracked), torch.cat(shuffled), hidden, torch.cat(moves)


def test_visible_tracks_keep_their_colour_and_points_move_and_hide(photos):
    tracked, shuffled, hidden, moves = _colour_errors(PhotoWarpTracks(4, photos, num_frames=16, num_tracks=96))
    assert len(tracked) > 1000
    assert tracked.median() < 0.2 * shuffled.median(), (tracked.median(), shuffled.median())
    assert hidden > 0, "no point is ever hidden"
    assert moves.median() > 2.0, "nothing moves"


def test_on_real_photos_too():
    tracked, shuffled, _, moves = _colour_errors(PhotoWarpTracks(4, need_shared("images"), num_frames=16))
    assert tracked.median() < 0.2 * shuffled.median(), (tracked.median(), shuffled.median())
    assert moves.median() > 2.0


def test_scenes_are_seeded_and_inputs_checked(photos, tmp_path):
    a, b = PhotoWarpTracks(2, photos, seed=4), PhotoWarpTracks(2, photos, seed=4)
    assert torch.equal(a[1]["video"], b[1]["video"]) and torch.equal(a[1]["tracks"], b[1]["tracks"])
    assert not torch.equal(a[0]["video"], a[1]["video"])
    assert len(PhotoWarpTracks(1, sorted(photos.iterdir())[:1]).paths) == 1
    with pytest.raises(FileNotFoundError, match="does not exist"):
        PhotoWarpTracks(1, tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="no image files"):
        PhotoWarpTracks(1, tmp_path)
    (tmp_path / "broken.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match="broken.png is not an image"):
        PhotoWarpTracks(1, tmp_path)
    with pytest.raises(ValueError, match="motion must be one of"):
        PhotoWarpTracks(1, photos, motion="walk")
    with pytest.raises(IndexError):
        a[2]
    assert not PhotoWarpTracks(1, photos, occluder=False)[0]["visibility"][0].logical_not().any()
