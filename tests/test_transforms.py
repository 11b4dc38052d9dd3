"""Resize / crop of one view keeps image, depth and intrinsics consistent (vggt_ft.data.transforms)."""

from __future__ import annotations

import pytest
import torch

from vggt_ft.cameras import depth_to_world_points, project_points
from vggt_ft.data.synthetic import SceneConfig, render_scene
from vggt_ft.data.transforms import crop_to_centre_principal_point, reference_target_hw, resize_crop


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
    assert abs(k[0, 2].item() - out_hw[1] / 2) <= 0.5 + 1e-4
    assert abs(k[1, 2].item() - out_hw[0] / 2) <= 0.5 + 1e-4
    _check_consistent(shifted, image, k, depth, valid)


def test_bad_shapes_name_the_argument(view):
    with pytest.raises(ValueError, match=r"image must be a float tensor \[3, H, W\]"):
        resize_crop(view["images"][0], view["intrinsics"], (14, 14))
    with pytest.raises(ValueError, match="depth must have shape"):
        resize_crop(view["images"], view["intrinsics"], (14, 14), depth=view["depth"][:10])
    with pytest.raises(ValueError, match="outside the image"):
        k = view["intrinsics"].clone()
        k[0, 2] = -5.0
        crop_to_centre_principal_point(view["images"], k, (14, 14))
