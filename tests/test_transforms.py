"""Resize / crop of one view keeps image, depth and intrinsics consistent (vggt_ft.data.transforms)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vggt_ft.cameras import depth_to_world_points, project_points
from vggt_ft.data.synthetic import SceneConfig, render_scene
from vggt_ft.data.transforms import _window_around, crop_to_centre_principal_point, reference_target_hw, resize_crop


@pytest.fixture(scope="module")
def view():
    scene = render_scene(SceneConfig(num_frames=1, height=168, width=252, num_tracks=0, seed=3))
    return {key: value[0] for key, value in scene.items()}


def _source_pixels(view, k, valid):
    """Float source-image position of each valid target pixel's centre (same camera, old vs new intrinsics)."""
    ys, xs = torch.nonzero(valid, as_tuple=True)
    pix = torch.stack([xs, ys, torch.ones_like(xs)], -1).double()
    src = (view["intrinsics"].double() @ torch.linalg.inv(k.double()) @ pix.T).T
    return xs, ys, src[:, :2] / src[:, 2:]


def _check_consistent(view, image, k, depth, valid):
    """Every target pixel's depth is the depth of the source pixel containing its centre, that source pixel's world
    point projects with the new intrinsics within half a source pixel of the target pixel, and colours follow."""
    assert valid.any()
    xs, ys, src = _source_pixels(view, k, valid)
    # Nearest neighbour picks the source pixel containing the centre; allow either side of an exact tie.
    candidates = [(src + 0.5 + eps).floor().long() for eps in (-1e-4, 1e-4)]
    depth_at = lambda c: view["depth"][c[:, 1].clamp(0, 167), c[:, 0].clamp(0, 251)]  # noqa: E731
    matches = [depth_at(c) == depth[ys, xs] for c in candidates]
    assert (matches[0] | matches[1]).all()
    chosen = torch.where(matches[1][:, None], candidates[1], candidates[0])
    cols, rows = chosen.unbind(-1)
    assert view["valid"][rows, cols].all()
    dst, _ = project_points(view["world_points"][rows, cols][None], view["extrinsics"], k)
    scale = (k[0, 0] / view["intrinsics"][0, 0]).item()
    assert (dst[0] - torch.stack([xs, ys], -1).float()).abs().max() <= 0.5 * scale + 1e-3
    # Unprojecting the new depth with the new camera stays on the target pixel's ray.
    reproj, _ = project_points(depth_to_world_points(depth, view["extrinsics"], k)[valid][None],
                               view["extrinsics"], k)
    assert (reproj[0] - torch.stack([xs, ys], -1).float()).abs().max() < 1e-2
    assert (image[:, ys, xs] - view["images"][:, rows, cols]).abs().mean() < 0.06


@pytest.mark.parametrize("out_hw", [(98, 126), (112, 112), (252, 378)])
def test_resize_crop_keeps_geometry(view, out_hw):
    image, k, depth, valid = resize_crop(view["images"], view["intrinsics"], out_hw, depth=view["depth"],
                                         valid=view["valid"])
    assert image.shape == (3, *out_hw) and depth.shape == out_hw and valid.shape == out_hw
    assert valid.dtype == torch.bool and image.dtype == torch.float32 and k.dtype == torch.float32
    assert 0.0 <= image.min() and image.max() <= 1.0
    _check_consistent(view, image, k, depth, valid)


def test_resize_crop_valid_from_depth(view):
    depth = view["depth"].clone()
    depth[:20] = 0
    _, _, new_depth, valid = resize_crop(view["images"], view["intrinsics"], (84, 126), depth=depth)
    assert torch.equal(valid, new_depth > 0)
    assert not valid[:10].any()


def test_resize_crop_without_depth(view):
    image, k, depth, valid = resize_crop(view["images"], view["intrinsics"], (84, 84))
    assert image.shape == (3, 84, 84) and depth is None and valid is None
    # The source's 168-row height scales by 0.5, and the crop is centred.
    assert k[1, 1] == pytest.approx(0.5 * view["intrinsics"][1, 1].item(), rel=1e-5)


def test_nearest_depth_never_blends(view):
    depth = view["depth"]
    _, _, new_depth, _ = resize_crop(view["images"], view["intrinsics"], (70, 98), depth=depth)
    source_values = set(depth.flatten().tolist())
    assert set(new_depth.flatten().tolist()) <= source_values


@pytest.mark.parametrize("hw, expected", [((168, 252), (336, 518)), ((1080, 1920), (280, 518)),
                                           ((1920, 1080), (518, 280)), ((500, 500), (518, 518)),
                                           ((100, 1000), (168, 518))])
def test_reference_target_hw(hw, expected):
    out = reference_target_hw(*hw)
    assert out == expected
    assert all(side % 14 == 0 for side in out)


def test_reference_target_hw_rejects_bad_long_side():
    with pytest.raises(ValueError, match="multiple of patch"):
        reference_target_hw(100, 100, long_side=500)


@pytest.mark.parametrize("pp, out_hw", [((126.0, 84.0), (112, 168)), ((140.3, 70.6), (98, 126)),
                                        ((100.8, 95.2), (224, 280))])
def test_crop_to_centre_principal_point(view, pp, out_hw):
    # An off-centre principal point: the same pixels and depths, with world points recomputed for that camera,
    # are again a mutually consistent view.
    k0 = view["intrinsics"].clone()
    k0[0, 2], k0[1, 2] = pp
    shifted = dict(view, intrinsics=k0)
    shifted["world_points"] = depth_to_world_points(view["depth"], view["extrinsics"], k0)
    shifted["world_points"][~view["valid"]] = 0
    image, k, depth, valid = crop_to_centre_principal_point(
        shifted["images"], shifted["intrinsics"], out_hw, depth=shifted["depth"], valid=shifted["valid"])
    assert image.shape == (3, *out_hw) and depth.shape == out_hw
    # Enlarged (the last case, by 1.53 in y): within s - 0.5 px (test_crop_to_centre_principal_point_bound).
    for axis, centre in ((0, out_hw[1] / 2), (1, out_hw[0] / 2)):
        s = (k[axis, axis] / k0[axis, axis]).item()
        assert abs(k[axis, 2].item() - centre) <= max(0.5, s - 0.5) + 1e-4
    _check_consistent(shifted, image, k, depth, valid)


def _largest_window(centre, size):
    """``_window_around`` by search: the longest ``(start, length)`` in ``[0, size)`` with midpoint ``start +
    length / 2`` within half a pixel of ``centre``; ``None`` when there is none."""
    for length in range(size, 0, -1):
        for start in range(size - length + 1):
            if abs(start + length / 2 - centre) <= 0.5:
                return start, length
    return None


@pytest.mark.parametrize("size", [1, 2, 7, 8, 13, 14])
def test_window_around_is_the_largest(size):
    for centre in np.arange(0, 4 * size + 1) / 4:  # quarter pixels: integers, .25, .5 (midpoint ties), .75
        start, length = _window_around(float(centre), size)
        assert length == _largest_window(centre, size)[1], (centre, size)
        assert 0 <= start and start + length <= size and abs(start + length / 2 - centre) <= 0.5
    # A principal point at a pixel's left edge (x.5 in pixel-centre coordinates) gets the full window or the
    # side's full width plus that pixel.
    assert _window_around(0.5, 10) == (0, 2) and _window_around(5.0, 10) == (0, 10)
    assert _window_around(4.5, 9) == (0, 9) and _window_around(3.5, 10) == (0, 8)
    for centre in (-0.01, size + 0.01, float("nan")):
        with pytest.raises(ValueError, match="outside the image"):
            _window_around(centre, size)


def test_crop_to_centre_principal_point_bound():
    # Along an axis scaled by s the principal point lands within max(0.5, s - 0.5) px of W' / 2 (H' / 2), and
    # enlarging reaches the bound (measured over ~10800 such cases: 0.5 for s <= 1, 1.5 at s = 2, 83.5 at s = 84).
    rng = np.random.default_rng(0)
    worst_shrink = worst_excess = 0.0
    for _ in range(400):
        h, w = (int(v) for v in rng.integers(9, 65, 2))
        out_h, out_w = (int(v) for v in rng.choice([14, 28, 42, 56, 98], 2))
        pp = [float(rng.uniform(0, w)), float(rng.uniform(0, h))]
        if rng.random() < 0.3:
            pp = [round(2 * v) / 2 for v in pp]  # pixel edges: the midpoint ties
        k0 = torch.tensor([[50.0, 0, pp[0]], [0, 50.0, pp[1]], [0, 0, 1]], dtype=torch.float64)
        _, k, _, _ = crop_to_centre_principal_point(torch.zeros(3, h, w), k0, (out_h, out_w))
        for axis, centre in ((0, out_w / 2), (1, out_h / 2)):
            s = (k[axis, axis] / k0[axis, axis]).item()
            error = abs(k[axis, 2].item() - centre)
            assert error <= max(0.5, s - 0.5) + 1e-9, (h, w, out_h, out_w, pp, axis, s, error)
            if s <= 1:
                worst_shrink = max(worst_shrink, error)
            else:
                worst_excess = max(worst_excess, error - 0.5 * s)
    assert 0.45 < worst_shrink <= 0.5  # half a pixel is the bound when shrinking, not a loose one
    assert worst_excess > 0.4  # enlarged, the error goes well past s / 2


def test_bad_shapes_name_the_argument(view):
    with pytest.raises(ValueError, match=r"image must be a float tensor \[3, H, W\]"):
        resize_crop(view["images"][0], view["intrinsics"], (14, 14))
    with pytest.raises(ValueError, match="depth must have shape"):
        resize_crop(view["images"], view["intrinsics"], (14, 14), depth=view["depth"][:10])
    with pytest.raises(ValueError, match="outside the image"):
        k = view["intrinsics"].clone()
        k[0, 2] = -5.0
        crop_to_centre_principal_point(view["images"], k, (14, 14))
