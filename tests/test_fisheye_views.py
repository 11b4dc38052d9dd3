"""Tests of FisheyeViews: Kannala-Brandt fisheye views remapped from pinhole scenes (exact synthetic depth)."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F
import yaml
from torch.utils.data import Dataset

from vggt_ft.cameras import KannalaBrandt, Pinhole, camera_model_id, camera_to_world, ray_angle
from vggt_ft.data import ImageFolders, SceneConfig, SceneDataModule, SyntheticScenes, render_scene
from vggt_ft.data.fisheye_views import DEFAULT_LENSES, FisheyeViews

SMALL = dict(num_frames=2, height=56, width=56, num_objects=3, num_tracks=0)
SOURCE_KEYS = {"source_images", "source_intrinsics", "source_pixels", "source_valid"}


def _scenes(num_scenes: int = 3, seed: int = 0, **kw) -> SyntheticScenes:
    return SyntheticScenes(num_scenes, SceneConfig(**{**SMALL, **kw}), seed=seed)


def _nearest(field: torch.Tensor, source_pixels: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``field [S, Hs, Ws, ...]`` at the nearest source pixel of each valid output pixel: ``[N, ...]``."""
    frame, row, col = torch.nonzero(valid, as_tuple=True)
    nearest = torch.round(source_pixels[frame, row, col]).long()  # half to even, as cv2's remap rounds
    return field[frame, nearest[:, 1], nearest[:, 0]]


class _Frames(Dataset):
    """Label-free scenes: the same ``images`` (and ``intrinsics`` when given) for every index, no depth."""

    def __init__(self, images: torch.Tensor, intrinsics: torch.Tensor | None = None) -> None:
        self.images, self.intrinsics, self.epochs = images, intrinsics, []

    def __len__(self) -> int:
        return 2

    def set_epoch(self, epoch: int) -> None:
        self.epochs.append(epoch)

    def __getitem__(self, index) -> dict:
        out = {"images": self.images, "name": f"scene{index}"}
        if self.intrinsics is not None:
            out["intrinsics"] = self.intrinsics
        return out


class _Edited(Dataset):
    """``dataset``'s samples passed through ``edit``."""

    def __init__(self, dataset: Dataset, edit) -> None:
        self.dataset, self.edit = dataset, edit

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index) -> dict:
        return self.edit(dict(self.dataset[index]))


# ----------------------------------------------------------------------------------------------------------------
# (a) geometry
# ----------------------------------------------------------------------------------------------------------------


def test_matches_the_scene_rendered_through_the_same_fisheye():
    # A seed is the same scene through either camera, so SyntheticScenes' own fisheye render is ground truth once
    # the calibrations agree: one-point ranges give its lens, and the 60-degree source then gets its focal too
    # (both put the edge ray at the half field of view).
    source = _scenes(height=112, width=112, seed=3)
    fisheye = render_scene(dataclasses.replace(source.config(1), camera="fisheye"))
    lens = [(k, k) for k in fisheye["distortion"][0].double().tolist()]
    out = FisheyeViews(source, lenses={"rendered": lens})[1]
    assert torch.allclose(out["intrinsics"], fisheye["intrinsics"], rtol=1e-6)
    assert torch.equal(out["distortion"], fisheye["distortion"])
    assert torch.equal(out["extrinsics"], fisheye["extrinsics"])
    valid = out["valid"]
    # Every ray hits the room: only the corners, which look past the source's corners, are invalid.
    assert bool((valid <= fisheye["valid"]).all()) and 0.9 < valid.float().mean() < 1.0
    assert not valid[:, 0, 0].any() and valid[:, 56, 56].all()
    assert bool((out["images"][~valid[:, None].expand(-1, 3, -1, -1)] == 0).all())
    # Range is the nearest source pixel's: off by the surface's slope across half a pixel, and across depth
    # edges, where the nearest pixel can be on the other surface (a few pixels).
    error = ((out["ray_depth"] - fisheye["ray_depth"]).abs() / fisheye["ray_depth"])[valid]
    assert error.median() < 0.005 and error.quantile(0.95) < 0.03
    colour = (out["images"] - fisheye["images"]).abs().mean(1)[valid]
    assert colour.mean() < 0.02


def test_rays_times_range_land_on_the_nearest_source_point():
    source = _scenes(seed=1)
    views = FisheyeViews(source, keep_source=True)
    out, scene = views[0], source[0]
    valid, pixels = out["valid"], out["source_pixels"]
    assert valid.float().mean() > 0.9
    # ray_depth is exact: the distance of the nearest source pixel's 3D point from the camera centre.
    point_cam = _nearest(scene["cam_points"].double(), pixels.double(), valid)
    rng = out["ray_depth"][valid].double()
    assert torch.allclose(point_cam.norm(dim=-1), rng, rtol=1e-6)
    # The output point (ray * range) is off that point by |P| |ray - P / |P||: the nearest pixel is within half a
    # pixel diagonal (0.71 px) of the sampled position, and a pinhole pixel spans at most 1 / f radians (at the
    # principal point), so the rays differ by at most 0.71 / f radians.
    point_world = _nearest(scene["world_points"].double(), pixels.double(), valid)
    bound = rng * (math.sqrt(0.5) / float(scene["intrinsics"][0, 0, 0])) + 1e-5 * rng
    off = (out["world_points"][valid].double() - point_world).norm(dim=-1)
    assert bool((off <= bound).all()), float((off / bound).max())
    # depth, world_points and ray_depth are of one point on the fisheye ray of the calibration returned.
    rays, has_ray = KannalaBrandt.from_matrix(out["intrinsics"].double(), out["distortion"].double()).rays(56, 56)
    assert has_ray.all()
    cam = out["ray_depth"].double()[..., None] * rays
    assert torch.allclose(out["depth"].double(), cam[..., 2], atol=1e-5)
    world = camera_to_world(cam, scene["extrinsics"].double())
    assert torch.allclose(out["world_points"].double()[valid], world[valid], atol=1e-4)
    for key in ("ray_depth", "depth"):
        assert bool((out[key][~valid] == 0).all()), key
    assert bool((out["world_points"][~valid] == 0).all())
    assert torch.equal(out["camera_model"], torch.full((2,), camera_model_id("kannala_brandt")))


# ----------------------------------------------------------------------------------------------------------------
# (b) images
# ----------------------------------------------------------------------------------------------------------------


def test_rgb_is_the_source_sampled_bilinearly_at_source_pixels():
    out = FisheyeViews(_scenes(seed=2), keep_source=True)[0]
    pixels, inside = out["source_pixels"], out["source_valid"]
    x, y = pixels.unbind(-1)
    assert torch.equal(inside, (x >= -0.5) & (x <= 55.5) & (y >= -0.5) & (y <= 55.5))
    # Integer pixel coordinates are pixel centres: align_corners=True maps -1 / 1 to the outer centres.
    grid = pixels / 55 * 2 - 1
    expected = F.grid_sample(out["source_images"], grid, mode="bilinear", padding_mode="border", align_corners=True)
    difference = (expected - out["images"]).abs().amax(1)[inside]
    # OpenCV 4 remaps at 1/32-pixel positions: at most 1/64 px off per axis, and a bilinear image in [0, 1] changes
    # by at most 1 per pixel along each axis (OpenCV 5 interpolates float maps exactly: about 1e-6 here).
    assert difference.max() <= 1 / 32 + 1e-5 and difference.mean() < 2e-3
    assert bool((out["images"][~inside[:, None].expand(-1, 3, -1, -1)] == 0).all())


def test_a_straight_line_becomes_the_kannala_brandt_curve():
    # A 90-degree source with one bright row, 40 pixels above the principal point: straight in the source.
    images = torch.zeros(1, 3, 112, 112)
    images[:, :, 16] = 1.0
    focal = 56 / math.tan(math.radians(45))
    intrinsics = torch.tensor([[[focal, 0.0, 56.0], [0.0, focal, 56.0], [0.0, 0.0, 1.0]]])
    equisolid = [(-1 / 24, -1 / 24), (1 / 1920, 1 / 1920), (0.0, 0.0), (0.0, 0.0)]
    out = FisheyeViews(_Frames(images, intrinsics), lenses={"equisolid": equisolid}, keep_source=True)[0]
    profile = out["images"][0, 0]  # [H, W]
    columns = torch.nonzero(profile.sum(0) > 0.5).flatten()
    assert len(columns) > 80
    rows = torch.arange(112, dtype=torch.float64)
    seen = (profile[:, columns].double() * rows[:, None]).sum(0) / profile[:, columns].double().sum(0)
    # Where the lens puts the row: its source pixels' rays projected with the fisheye calibration.
    u = torch.linspace(-0.5, 111.5, 2001, dtype=torch.float64)
    line = torch.stack([u, torch.full_like(u, 16.0)], dim=-1)
    rays = Pinhole.from_matrix(intrinsics.double()).unproject(line[None])
    fish = KannalaBrandt.from_matrix(out["intrinsics"].double(), out["distortion"].double()).project(rays)[0]
    predicted = torch.from_numpy(np.interp(columns.double().numpy(), fish[:, 0].numpy(), fish[:, 1].numpy()))
    assert (seen - predicted).abs().max() < 0.3
    # Barrel distortion: the ends are pulled towards the centre, the middle stays furthest from it.
    middle = seen[(columns - 56).abs().argmin()]
    assert (56 - middle) > (56 - seen[0]) + 3 and (56 - middle) > (56 - seen[-1]) + 3
    residual = seen - torch.from_numpy(np.polyval(np.polyfit(columns.numpy(), seen.numpy(), 1), columns.numpy()))
    assert residual.abs().max() > 1.0


# ----------------------------------------------------------------------------------------------------------------
# (c) determinism
# ----------------------------------------------------------------------------------------------------------------


def test_calibrations_are_deterministic_and_change_with_the_epoch():
    a, b = FisheyeViews(_scenes(), seed=5), FisheyeViews(_scenes(), seed=5)
    first, again = a[0], b[0]
    assert first.keys() == again.keys()
    for key in first:
        assert torch.equal(first[key], again[key]), key
    lenses = [a.lens(i)[1] for i in range(3)]
    assert not torch.equal(lenses[0], lenses[1]) and not torch.equal(lenses[1], lenses[2])
    assert not torch.equal(FisheyeViews(_scenes(), seed=6).lens(0)[1], lenses[0])
    # The frame count is the source's business: a scene's lens does not depend on it.
    assert torch.equal(a[(0, 3)]["distortion"], first["distortion"][:1].expand(3, 4))
    a.set_epoch(1)
    assert not torch.equal(a[0]["distortion"], first["distortion"])
    assert not torch.equal(a[0]["intrinsics"], first["intrinsics"])  # the focal follows the lens
    a.set_epoch(0)
    assert torch.equal(a[0]["distortion"], first["distortion"])
    # Forwarded: the epoch, the frame protocol and the length.
    frames = _Frames(torch.rand(2, 3, 28, 28))
    views = FisheyeViews(frames, keep_source=True, source_fov_deg=60.0)
    views.set_epoch(4)
    assert frames.epochs == [4] and views.epoch == 4
    assert views.takes_frame_count is False and len(views) == 2
    assert FisheyeViews(_scenes(5)).takes_frame_count is True and len(FisheyeViews(_scenes(5))) == 5


def test_every_drawn_lens_is_monotone_over_the_image():
    for fov in (60.0, 120.0):  # 120 degrees: the corners would be past max_ray_deg, the focal is lengthened
        views = FisheyeViews(_scenes(fov_deg=fov), out_hw=(56, 84))
        assert {views.lens(index)[0] for index in range(24)} == set(DEFAULT_LENSES)
        source_k = views.dataset[0]["intrinsics"]
        for index in range(6):
            intrinsics, distortion = views.calibration(index, source_k, (56, 56), (56, 84))
            lens = KannalaBrandt.from_matrix(intrinsics, distortion)
            rays, has_ray = lens.rays(56, 84)
            assert has_ray.all(), (fov, index)
            assert ray_angle(rays).max() <= views.max_ray + 1e-9
            if fov == 60.0:  # the horizontal edge sees the source's horizontal edge
                edge = lens.unproject(torch.tensor([[[84.0, 28.0]]], dtype=torch.float64).expand(2, 1, 2))
                assert torch.allclose(ray_angle(edge), torch.tensor(math.radians(30), dtype=torch.float64))
    # A lens that is not monotone over the image (only reachable around the constructor's check) is shrunk
    # towards the equidistant one until it is: k1 = -0.3 folds at 60 degrees, -0.15 at 85.
    views.lenses = {"folded": torch.tensor([[-0.3, -0.3], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]], dtype=torch.float64)}
    _, distortion = views.calibration(0, source_k, (56, 56), (56, 56))
    assert distortion[0, 0] == -0.15 and bool((distortion[:, 1:] == 0).all())
    assert float(KannalaBrandt.from_matrix(torch.eye(3), distortion[0]).max_angle()) >= views.max_ray


# ----------------------------------------------------------------------------------------------------------------
# (d) label-free
# ----------------------------------------------------------------------------------------------------------------


def test_keep_source_adds_the_perspective_originals():
    source = _scenes(seed=4)
    plain, kept = FisheyeViews(source)[1], FisheyeViews(source, keep_source=True, out_hw=(42, 70))[1]
    assert not SOURCE_KEYS & plain.keys()
    scene = source[1]
    assert torch.equal(kept["source_images"], scene["images"])
    assert torch.equal(kept["source_intrinsics"], scene["intrinsics"])
    assert kept["source_pixels"].shape == (2, 42, 70, 2) and kept["source_pixels"].dtype == torch.float32
    assert kept["source_valid"].shape == (2, 42, 70) and kept["source_valid"].dtype == torch.bool
    assert kept["images"].shape == (2, 3, 42, 70) and kept["world_points"].shape == (2, 42, 70, 3)
    assert bool((kept["valid"] <= kept["source_valid"]).all())
    assert torch.equal(kept["intrinsics"][:, :2, 2], torch.tensor([[35.0, 21.0]] * 2))


def test_label_free_folders_without_depth_or_intrinsics(tmp_path):
    rng = np.random.default_rng(0)
    folders = []
    for scene in range(2):
        folder = tmp_path / f"scene{scene}"
        folder.mkdir()
        for frame in range(2):
            cv2.imwrite(str(folder / f"{frame}.png"), rng.integers(0, 256, (56, 56, 3), dtype=np.uint8))
        folders.append(str(folder))
    photos = ImageFolders(folders, size=56)
    with pytest.raises(ValueError, match="no 'intrinsics'.*source_fov_deg"):
        FisheyeViews(photos, keep_source=True)[0]
    out = FisheyeViews(photos, keep_source=True, source_fov_deg=60.0)[1]
    assert set(out) == {"images", "intrinsics", "distortion", "camera_model", "valid", "name"} | SOURCE_KEYS
    assert out["name"] == "scene1" and torch.equal(out["valid"], out["source_valid"])
    focal = 28 / math.tan(math.radians(30))
    expected = torch.tensor([[focal, 0.0, 28.0], [0.0, focal, 28.0], [0.0, 0.0, 1.0]])
    assert torch.allclose(out["source_intrinsics"], expected.expand(2, 3, 3))
    assert 0.9 < out["valid"].float().mean() < 1.0


# ----------------------------------------------------------------------------------------------------------------
# (e) errors
# ----------------------------------------------------------------------------------------------------------------


def test_bad_sources_and_arguments_are_named():
    with pytest.raises(ValueError, match="no 'depth'.*keep_source=True"):
        FisheyeViews(_Frames(torch.rand(2, 3, 28, 28), torch.eye(3).expand(2, 3, 3)))[0]
    with pytest.raises(ValueError, match="out_hw must be .*multiples of 14"):
        FisheyeViews(_scenes(), out_hw=(50, 56))
    with pytest.raises(ValueError, match="lens 'folded'.*not monotone.*stop increasing at 60.4 degrees"):
        FisheyeViews(_scenes(), lenses={"folded": [(-0.3, -0.1), (0, 0), (0, 0), (0, 0)]})
    with pytest.raises(ValueError, match="lens 'short'.*4 finite \\(lo, hi\\)"):
        FisheyeViews(_scenes(), lenses={"short": [(0.0, 0.0)] * 3})
    with pytest.raises(ValueError, match="lens 'upside'.*lo <= hi"):
        FisheyeViews(_scenes(), lenses={"upside": [(0.01, -0.01)] + [(0.0, 0.0)] * 3})
    with pytest.raises(ValueError, match="coverage"):
        FisheyeViews(_scenes(), coverage=(1.2, 1.0))
    bad_depth = _Edited(_scenes(), lambda s: {**s, "depth": s["depth"][:, :-1]})
    with pytest.raises(ValueError, match=r"sample 0 of _Edited: 'depth' must be .*\[2, 56, 56\], got \[2, 55, 56\]"):
        FisheyeViews(bad_depth)[0]
    no_extrinsics = _Edited(_scenes(), lambda s: {k: v for k, v in s.items() if k != "extrinsics"})
    with pytest.raises(ValueError, match="no 'extrinsics'"):
        FisheyeViews(no_extrinsics)[0]
    with pytest.raises(ValueError, match="needs pinhole sources"):
        FisheyeViews(_scenes(camera="fisheye"))[0]


# ----------------------------------------------------------------------------------------------------------------
# (f) batching and recipes
# ----------------------------------------------------------------------------------------------------------------


def test_batches_in_the_scene_data_module():
    data = SceneDataModule(train=FisheyeViews(_scenes(4), keep_source=True), val=FisheyeViews(_scenes(2, seed=9)),
                           frames=(2, 2), max_images=4, batch_size=2)
    batch = next(iter(data.train_dataloader()))
    assert batch["images"].shape == (2, 2, 3, 56, 56) and batch["source_pixels"].shape == (2, 2, 56, 56, 2)
    assert batch["camera_model"].shape == (2, 2) and batch["camera_model"].dtype == torch.int64
    assert batch["valid"].dtype == torch.bool and batch["distortion"].shape == (2, 2, 4)
    val = next(iter(data.val_dataloader()))
    assert val["ray_depth"].shape == (2, 2, 56, 56) and not SOURCE_KEYS & val.keys()


def test_builds_from_a_recipe():
    from jsonargparse import ArgumentParser

    recipe = yaml.safe_load("""
    data:
      class_path: vggt_ft.data.SceneDataModule
      init_args:
        train:
          class_path: vggt_ft.data.fisheye_views.FisheyeViews
          init_args:
            dataset:
              class_path: vggt_ft.data.SyntheticScenes
              init_args:
                num_scenes: 4
                cfg_template: {num_frames: 2, height: 56, width: 56, num_objects: 2, num_tracks: 0}
            out_hw: [42, 56]
            lenses:
              equisolid: [[-0.045, -0.038], [0.0004, 0.0006], [0, 0], [0, 0]]
            coverage: [0.9, 1.1]
            keep_source: true
            seed: 7
        frames: [2, 2]
        max_images: 4
    """)
    parser = ArgumentParser()
    parser.add_argument("--data", type=SceneDataModule)
    config = parser.parse_object(recipe)
    instantiate = getattr(parser, "instantiate", None) or parser.instantiate_classes
    views = instantiate(config).data.train_set
    assert isinstance(views, FisheyeViews) and isinstance(views.dataset, SyntheticScenes)
    assert views.out_hw == (42, 56) and views.coverage == (0.9, 1.1) and views.keep_source and views.seed == 7
    assert list(views.lenses) == ["equisolid"]
    assert views[0]["images"].shape == (2, 3, 42, 56)
