"""ScanNet++ DSLR scenes (vggt_ft.data.scannetpp) from a tiny scene written here in the release's layout.

The fixture's lens is a released ScanNet++ calibration scaled to 126 x 84 pixels (the photos' 3:2); each frame's rendered depth is a
sphere of known range around the camera, written the way the toolbox's renderer writes it (z in millimetres,
pixel centres at COLMAP's principal point).
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from vggt_ft.cameras import KannalaBrandt, mat_to_quat, ray_angle, world_to_camera
from vggt_ft.data import SceneDataModule
from vggt_ft.data.scannetpp import ScanNetPPDslrScenes, nerfstudio_transform

H, W = 84, 126
SCENE = "0a1b2c3d4e"
NAMES = ["DSC00001.JPG", "DSC00002.JPG", "DSC00003.JPG"]
BAD = 1  # DSC00002 is marked is_bad
TEST = 2  # DSC00003 is the NVS test frame
RANGES = [2.0, 2.5, 3.0]  # metres: each frame's rendered surface is a sphere of this radius around the camera
# A released DSLR calibration (1752 x 1168, COLMAP pixels; from depth_any_camera's ScanNet++ demo sample).
RELEASED = (789.9080967683176, 791.5566599926353, 879.203786509326, 584.7893145555763,
            -0.029473047856246333, -0.005769803970428537, -0.002148236771485755, 0.00014840568362061509)
SCALE = W / 1752
# The fixture camera in COLMAP's convention: the released lens at 126 x 84.
FX, FY, CX, CY = RELEASED[0] * SCALE, RELEASED[1] * SCALE, RELEASED[2] * SCALE, RELEASED[3] * SCALE
K4 = RELEASED[4:]
NO_DEPTH = (slice(0, 10), slice(0, 14))  # rows, columns the renderer hit nothing
ANONYMISED = (slice(30, 40), slice(60, 70))  # rows, columns the anonymisation mask blanks


def _pose(s: int) -> np.ndarray:
    """Frame s's OpenCV camera-from-world [3, 4]."""
    rng = np.random.default_rng(s)
    axis = rng.normal(size=3)
    angle = rng.uniform(0.2, 2.0)
    rotation = cv2.Rodrigues((axis / np.linalg.norm(axis) * angle)[:, None])[0]
    return np.concatenate([rotation, rng.normal(size=(3, 1))], axis=1)


def _renderer_rays() -> torch.Tensor:
    """[H, W, 3] rays of the renderer's pixel grid: pixel i looks along (i - cx) / fx with COLMAP's cx."""
    params = torch.tensor([FX, FY, CX, CY, *K4], dtype=torch.float64)
    rays, valid = KannalaBrandt(params).rays(H, W)
    assert valid.all()
    return rays


def _toolbox_transform(extrinsics: np.ndarray) -> list:
    """transforms.json's transform_matrix, step by step as the toolbox's convert_frames writes it."""
    c2w = np.linalg.inv(np.concatenate([extrinsics, [[0, 0, 0, 1]]]))
    c2w[0:3, 1:3] *= -1
    c2w = c2w[np.array([1, 0, 2, 3]), :]
    c2w[2, :] *= -1
    return c2w.tolist()


def _write_dataset(root: Path, transforms_edit=None) -> Path:
    dslr = root / "data" / SCENE / "dslr"
    for sub in ("resized_images", "resized_anon_masks", "colmap", "nerfstudio", "render_depth"):
        (dslr / sub).mkdir(parents=True, exist_ok=True)
    (root / "splits").mkdir(parents=True, exist_ok=True)
    (root / "splits" / "nvs_sem_train.txt").write_text(f"{SCENE}\n\n")
    (dslr / "colmap" / "cameras.txt").write_text(
        "# Camera list with one line of data per camera:\n"
        f"1 OPENCV_FISHEYE {W} {H} " + " ".join(map(repr, (FX, FY, CX, CY, *K4))) + "\n")
    lines = ["# Image list with two lines of data per image:"]
    frames = []
    render_z = _renderer_rays()[..., 2].numpy()
    gen = np.random.default_rng(0)
    for s, name in enumerate(NAMES):
        extrinsics = _pose(s)
        qx, qy, qz, qw = mat_to_quat(torch.from_numpy(extrinsics[:, :3])).tolist()
        lines.append(" ".join(map(repr, [s + 1, qw, qx, qy, qz, *extrinsics[:, 3].tolist(), 1])) + f" {name}")
        lines.append("10.5 20.5 -1 30.25 40.75 -1")  # observations, which the dataset skips
        rgb = gen.integers(0, 256, (H, W, 3), dtype=np.uint8)
        cv2.imwrite(str(dslr / "resized_images" / name), rgb, [cv2.IMWRITE_JPEG_QUALITY, 95])
        mask = np.full((H, W), 255, np.uint8)
        mask[ANONYMISED] = 0
        cv2.imwrite(str(dslr / "resized_anon_masks" / name.replace(".JPG", ".png")), mask)
        # The renderer has nothing behind its near plane (none of this lens's rays reach 90 degrees anyway).
        depth = np.round(RANGES[s] * np.clip(render_z, 0, None) * 1000).astype(np.uint16)
        depth[NO_DEPTH] = 0
        cv2.imwrite(str(dslr / "render_depth" / name.replace(".JPG", ".png")), depth)
        frames.append({"file_path": name, "transform_matrix": _toolbox_transform(extrinsics),
                       "mask_path": name.replace(".JPG", ".png"), "is_bad": s == BAD})
    (dslr / "colmap" / "images.txt").write_text("\n".join(lines) + "\n")
    (dslr / "colmap" / "points3D.txt").write_text("# 3D point list\n")
    transforms = {"fl_x": FX, "fl_y": FY, "cx": CX, "cy": CY, "w": W, "h": H, "k1": K4[0], "k2": K4[1], "k3": K4[2],
                  "k4": K4[3], "camera_model": "OPENCV_FISHEYE", "has_mask": True,
                  "frames": [f for s, f in enumerate(frames) if s != TEST], "test_frames": [frames[TEST]]}
    if transforms_edit is not None:
        transforms_edit(transforms)
    (dslr / "nerfstudio" / "transforms.json").write_text(json.dumps(transforms, indent=4))
    (dslr / "train_test_lists.json").write_text(json.dumps({"train": NAMES[:2], "test": NAMES[2:]}))
    return root


@pytest.fixture
def root(tmp_path):
    return _write_dataset(tmp_path / "scannetpp")


def _native(root, **kwargs):
    """The dataset at the photos' own size, without resampling."""
    return ScanNetPPDslrScenes(root, out_hw=(H, W), centre_principal_point=False, **kwargs)


def _frames_of(out) -> list[int]:
    """Fixture frame index of each output frame, found by its extrinsics."""
    poses = torch.tensor(np.stack([_pose(s) for s in range(len(NAMES))]), dtype=torch.float32)
    err = (out["extrinsics"][:, None] - poses[None]).abs().flatten(2).amax(-1)
    assert err.amin(1).max() < 1e-5
    return err.argmin(1).tolist()


def test_keys_shapes_and_dtypes(root):
    dataset = ScanNetPPDslrScenes(root, num_frames=3, long_side=84)  # split nvs_sem_train by default
    assert len(dataset) == 1
    out = dataset[0]
    h, w = 56, 84  # the reference size rule for a 3:2 photo, multiples of 14
    shapes = {"images": (3, 3, h, w), "ray_depth": (3, h, w), "depth": (3, h, w), "valid": (3, h, w),
              "world_points": (3, h, w, 3), "cam_points": (3, h, w, 3), "extrinsics": (3, 3, 4),
              "intrinsics": (3, 3, 3), "distortion": (3, 4), "camera_model": (3,)}
    shapes["frame_indices"] = (3,)
    assert set(out) == set(shapes) | {"name", "frame_names"} and out["name"] == SCENE
    for key, shape in shapes.items():
        assert tuple(out[key].shape) == shape, key
        expected = {"valid": torch.bool, "camera_model": torch.int64, "frame_indices": torch.int64}.get(
            key, torch.float32)
        assert out[key].dtype == expected, key
    assert out["camera_model"].tolist() == [1, 1, 1]  # kannala_brandt
    assert torch.allclose(out["distortion"], torch.tensor(K4, dtype=torch.float32).expand(3, 4))
    assert 0 <= out["images"].min() and out["images"].max() <= 1
    assert out["valid"].float().mean() > 0.8
    # Range, z and points describe one point along each pixel's ray.
    assert torch.allclose(out["cam_points"].norm(dim=-1), out["ray_depth"], atol=1e-5)
    assert torch.allclose(out["cam_points"][..., 2].clamp_min(0), out["depth"], atol=1e-6)
    # Same item, same frames; scenes collate into batches with their names.
    assert torch.equal(dataset[0]["extrinsics"], out["extrinsics"])
    module = SceneDataModule(train=dataset, frames=(2, 3), max_images=3)
    batch = next(iter(module.train_dataloader()))
    assert batch["images"].shape[-2:] == (h, w) and batch["name"] == [SCENE]
    # frame_indices [B, S]; frame_names one list of S names per scene, indexed [b][s] as the tensors are.
    frames = batch["frame_indices"].shape[1]
    assert batch["frame_indices"].shape == (1, frames) and len(batch["frame_names"]) == 1
    usable = [NAMES[0], NAMES[2]]  # sorted by name, is_bad DSC00002 skipped
    assert batch["frame_names"] == [[usable[i] for i in batch["frame_indices"][0].tolist()]]


def test_frame_names_and_indices(root):
    # The released photo names and positions among the usable frames (DSC00002 is bad), matching each frame's
    # camera; more frames than the scene has repeat them.
    usable = [NAMES[0], NAMES[2]]
    for kwargs, names in (({}, usable), ({"skip_bad": False}, NAMES), ({"test_frames": False}, NAMES[:1])):
        out = _native(root, num_frames=5, **kwargs)[0]
        indices = out["frame_indices"].tolist()
        assert out["frame_indices"].dtype == torch.int64 and len(indices) == 5
        assert set(indices) == set(range(len(names)))
        assert out["frame_names"] == [names[i] for i in indices]
        assert [NAMES[s] for s in _frames_of(out)] == out["frame_names"]


def test_reprojection_range_and_half_pixel_shift(root):
    out = _native(root, num_frames=2)[0]
    # COLMAP puts the top-left pixel's centre at (0.5, 0.5): the toolkit's principal point is 0.5 less.
    assert torch.allclose(out["intrinsics"][:, 0, 2], torch.tensor(CX - 0.5), atol=1e-5)
    assert torch.allclose(out["intrinsics"][:, 1, 2], torch.tensor(CY - 0.5), atol=1e-5)
    assert torch.allclose(out["intrinsics"][:, 0, 0], torch.tensor(FX), atol=1e-5)
    camera = KannalaBrandt.from_matrix(out["intrinsics"][0].double(), out["distortion"][0].double())
    u, v = 80, 60  # a pixel with depth, not anonymised
    ray = camera.unproject(torch.tensor([[u, v]], dtype=torch.float64))[0]
    for i, s in enumerate(_frames_of(out)):
        extrinsics = torch.from_numpy(_pose(s))
        # The point RANGES[s] along pixel (u, v)'s ray, in the world.
        point = extrinsics[:, :3].T @ (RANGES[s] * ray - extrinsics[:, 3])
        pixel = camera.project(world_to_camera(point[None], out["extrinsics"][i].double()))[0]
        assert torch.allclose(pixel, torch.tensor([u, v], dtype=torch.float64), atol=1e-3)
        # Its range is the rendered sphere's, up to the millimetre rounding of z (divided by the ray's z).
        tolerance = 0.0005 / float(ray[2]) + 1e-5
        assert abs(float(out["ray_depth"][i, v, u]) - RANGES[s]) < tolerance
        assert (out["world_points"][i, v, u].double() - point).norm() < tolerance + 1e-4


def test_depth_becomes_range_along_the_renderers_rays(root):
    render_z = _renderer_rays()[..., 2]
    for offset, matches in ((0.5, True), (0.0, False)):
        out = _native(root, num_frames=4, depth_pixel_offset=offset)[0]
        valid = out["valid"]
        ranges = torch.tensor(RANGES)[_frames_of(out)][:, None, None].expand_as(valid)
        error = (out["ray_depth"] - ranges).abs()
        bound = 0.0005 / render_z + 1e-5  # millimetre rounding of z
        # Converted with the photo's rays instead, the range is off by up to a few % near the image edge.
        assert bool((error <= bound)[valid].all()) == matches, offset
    # The released lens: every pixel has a ray well inside 90 degrees, so all of z converts.
    assert math.degrees(float(ray_angle(_renderer_rays()).max())) < 88


def test_masked_and_depthless_pixels_invalid(root):
    out = _native(root, num_frames=3)[0]
    valid = out["valid"]
    expected = torch.ones(H, W, dtype=torch.bool)
    expected[NO_DEPTH] = False
    expected[ANONYMISED] = False
    assert torch.equal(valid, expected.expand_as(valid))
    for key in ("ray_depth", "depth"):
        assert (out[key][~valid] == 0).all() and (out[key][valid] > 0).all()
    assert (out["world_points"][~valid] == 0).all()


def test_bad_frames_skipped_and_test_frames_optional(root):
    seen = set(_frames_of(_native(root, num_frames=12)[0]))
    assert seen == {0, 2}  # DSC00002 is bad
    assert set(_frames_of(_native(root, num_frames=6, test_frames=False)[0])) == {0}
    assert set(_frames_of(_native(root, num_frames=12, skip_bad=False)[0])) == {0, 1, 2}


def test_world_rotation_of_transforms_json():
    extrinsics = _pose(0)
    assert np.allclose(nerfstudio_transform(extrinsics), _toolbox_transform(extrinsics), atol=1e-12)
    # Not just the OpenCV -> OpenGL camera flip: the world frame turns too.
    flip_only = np.linalg.inv(np.concatenate([extrinsics, [[0, 0, 0, 1]]])) @ np.diag([1.0, -1, -1, 1])
    assert not np.allclose(nerfstudio_transform(extrinsics), flip_only, atol=1e-3)


@pytest.mark.parametrize("edit, message", [
    (lambda t: t["test_frames"][0]["transform_matrix"][0].__setitem__(3, 5.0),
     rf"scene {SCENE}: frame DSC00003\.JPG: .*transforms\.json transform_matrix disagrees with colmap/images\.txt"),
    (lambda t: [f.__setitem__("transform_matrix", (np.linalg.inv(np.concatenate([_pose(i), [[0, 0, 0, 1]]]))
                                                    @ np.diag([1.0, -1, -1, 1])).tolist())
                for i, f in enumerate(t["frames"])],
     rf"scene {SCENE}: frame DSC00001\.JPG: .*disagrees"),
    (lambda t: t.__setitem__("fl_x", 40.0), rf"scene {SCENE}: .*transforms\.json: fl_x is 40\.0.*cameras\.txt"),
    (lambda t: t["frames"].append({"file_path": "DSC09999.JPG", "transform_matrix": np.eye(4).tolist()}),
     r"frame DSC09999\.JPG is not in colmap/images\.txt"),
], ids=["translation", "no-world-rotation", "intrinsics", "unknown-frame"])
def test_transforms_json_must_agree_with_colmap(tmp_path, edit, message):
    root = _write_dataset(tmp_path / "scannetpp", edit)
    dataset = _native(root, num_frames=2)
    with pytest.raises(ValueError, match=message):
        dataset[0]
    if "DSC09999" not in message:
        assert _native(root, num_frames=2, check_transforms=False)[0]["valid"].any()


def test_truncated_and_missing_files_are_named(root):
    dslr = root / "data" / SCENE / "dslr"
    photo = dslr / "resized_images" / NAMES[0]
    data = photo.read_bytes()
    photo.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"DSC00001\.JPG: truncated JPEG"):
        _native(root, num_frames=12)[0]
    photo.write_bytes(data)
    (dslr / "resized_anon_masks" / "DSC00003.png").unlink()
    with pytest.raises(ValueError, match=r"image file not found: .*resized_anon_masks/DSC00003\.png"):
        _native(root, num_frames=12)[0]
    assert _native(root, num_frames=4, test_frames=False)[0]["valid"].any()
    (dslr / "render_depth" / "DSC00001.png").unlink()
    with pytest.raises(FileNotFoundError, match=r"rendered depth missing: .*render_depth/DSC00001\.png"):
        _native(root, num_frames=4, test_frames=False)[0]
    out = _native(root, num_frames=4, test_frames=False, load_depth=False)[0]
    assert not out["valid"].any() and (out["ray_depth"] == 0).all()


def test_depth_rendered_elsewhere(tmp_path, root):
    renders = tmp_path / "renders" / SCENE / "dslr"
    renders.mkdir(parents=True)
    shutil.move(root / "data" / SCENE / "dslr" / "render_depth", renders / "render_depth")
    with pytest.raises(FileNotFoundError, match="rendered depth missing"):
        _native(root)[0]
    assert _native(root, render_root=tmp_path / "renders")[0]["valid"].any()


def test_scene_selection_errors(root):
    with pytest.raises(FileNotFoundError, match=r"split file not found: .*splits/nvs_sem_val\.txt"):
        ScanNetPPDslrScenes(root, split="nvs_sem_val")
    with pytest.raises(FileNotFoundError, match=r"scene 0000000000: no DSLR folder"):
        ScanNetPPDslrScenes(root, scenes=["0000000000"])
    with pytest.raises(ValueError, match="multiples of 14"):
        ScanNetPPDslrScenes(root, out_hw=(84, 100))
    with pytest.raises(IndexError, match="out of range"):
        ScanNetPPDslrScenes(root, scenes=[SCENE])[1]


def test_released_lens_stays_below_90_degrees():
    """The claim checked on a released calibration: monotone to about 104 degrees, corners at about 87."""
    camera = KannalaBrandt(torch.tensor([RELEASED[0], RELEASED[1], RELEASED[2] - 0.5, RELEASED[3] - 0.5, *K4],
                                        dtype=torch.float64))
    assert 104 < math.degrees(float(camera.max_angle())) < 105
    corners = torch.tensor([[0, 0], [1751, 0], [0, 1167], [1751, 1167]], dtype=torch.float64)
    angles = [math.degrees(a) for a in ray_angle(camera.unproject(corners)).tolist()]
    assert all(86 < a < 87.5 for a in angles), angles
