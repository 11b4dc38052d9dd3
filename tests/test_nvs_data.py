"""NVS datasets (vggt_ft.tasks.nvs.data) on fixtures written at test time from synthetic renders."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from vggt_ft.cameras import project_points
from vggt_ft.data.synthetic import SceneConfig, render_scene
from vggt_ft.tasks.nvs.data import (
    NVSDataError,
    ObjectViewsDataset,
    SceneViewsDataset,
    SyntheticObjectViews,
    load_rgb,
    load_view_index,
)
from vggt_ft.tasks.nvs.rays import normalize_cameras

H, W = 84, 112  # fixture images: landscape, so a square model size crops
QUANT = 0.5 / 255 + 1e-6  # 8-bit PNG rounding


def _render(seed: int, frames: int = 6) -> dict:
    return render_scene(SceneConfig(num_frames=frames, height=H, width=W, num_objects=2, background="white",
                                    num_tracks=0, seed=seed))


def _write_rgba(path: Path, image: torch.Tensor, valid: torch.Tensor) -> None:
    """RGBA PNG: colour where the render hit an object, alpha 0 (and black colour) elsewhere."""
    rgb = (image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    alpha = valid.numpy().astype(np.uint8) * 255
    rgb[alpha == 0] = 0  # compositing on white must paint these white, whatever colour they hold
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.dstack([rgb[..., ::-1], alpha]))


def _w2c(extrinsics: torch.Tensor) -> list:
    return torch.cat([extrinsics.double(), torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)]).tolist()


def _write_object(root: Path, name: str, scene: dict) -> None:
    frames = []
    for i, (image, valid, e, k) in enumerate(zip(scene["images"], scene["valid"], scene["extrinsics"],
                                                 scene["intrinsics"])):
        _write_rgba(root / name / "images" / f"{i:03d}.png", image, valid)
        # Corner-origin principal point, as GS-LRM / LaCT files store it: ours + 0.5.
        frames.append({"file_path": f"images/{i:03d}.png", "w": W, "h": H, "fx": float(k[0, 0]),
                       "fy": float(k[1, 1]), "cx": float(k[0, 2]) + 0.5, "cy": float(k[1, 2]) + 0.5,
                       "w2c": _w2c(e)})
    (root / name / "opencv_cameras.json").write_text(json.dumps({"frames": frames}))


def _write_scene(root: Path, name: str, scene: dict) -> Path:
    frames = []
    for i, (image, valid, e, k) in enumerate(zip(scene["images"], scene["valid"], scene["extrinsics"],
                                                 scene["intrinsics"])):
        path = root / "images" / name / f"{i:05d}.png"
        _write_rgba(path, image, torch.ones_like(valid))  # opaque, as RealEstate10K frames are
        frames.append({"image_path": str(path), "w2c": _w2c(e),
                       "fxfycxcy": [float(k[0, 0]), float(k[1, 1]), float(k[0, 2]) + 0.5, float(k[1, 2]) + 0.5]})
    meta = root / "metadata" / f"{name}.json"
    meta.parent.mkdir(parents=True, exist_ok=True)
    meta.write_text(json.dumps({"scene_name": name, "frames": frames}))
    return meta


@pytest.fixture(scope="module")
def scenes() -> dict:
    return {"obj_a": _render(1), "obj_b": _render(2), "scene_a": _render(3, frames=8), "scene_b": _render(4, 8)}


@pytest.fixture(scope="module")
def object_root(tmp_path_factory, scenes) -> Path:
    root = tmp_path_factory.mktemp("objects")
    for name in ("obj_a", "obj_b"):
        _write_object(root, name, scenes[name])
    (root / "not_an_object").mkdir()  # folders without opencv_cameras.json are ignored
    return root


@pytest.fixture(scope="module")
def scene_root(tmp_path_factory, scenes) -> Path:
    root = tmp_path_factory.mktemp("re10k") / "test"
    metas = [_write_scene(root, name, scenes[name]) for name in ("scene_a", "scene_b")]
    (root / "full_list.txt").write_text("".join(f"{m.resolve()}\n" for m in metas) + "\n")
    return root


def _expected_cameras(scene: dict, views: list[int], num_context: int):
    extrinsics, scale = normalize_cameras(scene["extrinsics"][views].double(), scale_views=num_context)
    return extrinsics.float(), scale.float()


def _check_format(sample: dict, sc: int, st: int, hw: tuple[int, int]) -> None:
    for prefix, count in (("context", sc), ("target", st)):
        assert sample[f"{prefix}_images"].shape == (count, 3, *hw)
        assert sample[f"{prefix}_images"].dtype == torch.float32
        assert 0.0 <= sample[f"{prefix}_images"].min() and sample[f"{prefix}_images"].max() <= 1.0
        assert sample[f"{prefix}_extrinsics"].shape == (count, 3, 4)
        assert sample[f"{prefix}_intrinsics"].shape == (count, 3, 3)
        assert sample[f"{prefix}_extrinsics"].dtype == sample[f"{prefix}_intrinsics"].dtype == torch.float32
        assert sample[f"{prefix}_indices"].shape == (count,) and sample[f"{prefix}_indices"].dtype == torch.int64
    assert sample["scale"].shape == () and isinstance(sample["name"], str)
    torch.testing.assert_close(sample["context_extrinsics"][0], torch.eye(3, 4), atol=1e-6, rtol=0)


def test_object_views_at_native_size(object_root, scenes):
    data = ObjectViewsDataset(object_root, num_context=3, num_target=2, image_size=(H, W), seed=0)
    assert len(data) == 2
    sample = data[0]
    _check_format(sample, 3, 2, (H, W))
    scene = scenes["obj_a"]
    assert sample["name"] == "obj_a"
    views = sample["context_indices"].tolist() + sample["target_indices"].tolist()
    assert len(set(views)) == 5 and all(0 <= v < 6 for v in views)
    images = torch.cat([sample["context_images"], sample["target_images"]])
    torch.testing.assert_close(images, scene["images"][views], atol=QUANT, rtol=0)
    # Transparent pixels (stored black) come out white.
    background = ~scene["valid"][views]
    assert (images.permute(1, 0, 2, 3)[:, background] == 1.0).all()
    # The corner-origin principal point is converted back to ours: the render's intrinsics exactly.
    torch.testing.assert_close(sample["context_intrinsics"], scene["intrinsics"][views[:3]])
    extrinsics, scale = _expected_cameras(scene, views, 3)
    torch.testing.assert_close(torch.cat([sample["context_extrinsics"], sample["target_extrinsics"]]), extrinsics,
                               atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(sample["scale"], scale)


def test_object_views_resized_intrinsics_and_geometry(object_root, scenes):
    data = ObjectViewsDataset(object_root, num_context=2, num_target=2, image_size=56, seed=1)
    sample = data[1]
    _check_format(sample, 2, 2, (56, 56))
    scene = scenes["obj_b"]
    # resize_crop: cover 56 x 56 from 84 x 112 -> 56 x 75 (scales 75/112, 56/84), then crop 9 columns off the left.
    sx, sy, left = 75 / W, 56 / H, 9
    k = scene["intrinsics"][0].double()
    expected = torch.tensor([[k[0, 0] * sx, 0, (k[0, 2] + 0.5) * sx - 0.5 - left],
                             [0, k[1, 1] * sy, (k[1, 2] + 0.5) * sy - 0.5], [0, 0, 1]], dtype=torch.float64)
    torch.testing.assert_close(sample["target_intrinsics"][0].double(), expected, atol=1e-4, rtol=1e-5)
    # A surface point seen at pixel (x, y) of the original target view projects, through the normalised camera,
    # to where the resize and crop moved that pixel.
    view = int(sample["target_indices"][0])
    ys, xs = torch.nonzero(scene["valid"][view], as_tuple=True)
    points = scene["world_points"][view, ys, xs].double()
    ref = scene["extrinsics"][int(sample["context_indices"][0])].double()
    points_n = (points @ ref[:, :3].T + ref[:, 3]) / sample["scale"].double()
    pixels, _ = project_points(points_n[None], sample["target_extrinsics"][:1].double(),
                               sample["target_intrinsics"][:1].double())
    moved = torch.stack([(xs + 0.5) * sx - 0.5 - left, (ys + 0.5) * sy - 0.5], dim=-1).double()
    torch.testing.assert_close(pixels[0], moved, atol=2e-3, rtol=0)


def test_object_views_sampling_is_seeded_and_epoch_dependent_only_for_training(object_root):
    def views(data, index=0):
        sample = data[index]
        return sample["context_indices"].tolist() + sample["target_indices"].tolist()

    train = ObjectViewsDataset(object_root, num_context=2, num_target=2, image_size=56, seed=3)
    first = views(train)
    assert views(ObjectViewsDataset(object_root, num_context=2, num_target=2, image_size=56, seed=3)) == first
    epochs = set()
    for epoch in range(6):
        train.set_epoch(epoch)
        epochs.add(tuple(views(train)))
    assert len(epochs) > 1
    test = ObjectViewsDataset(object_root, num_context=2, num_target=2, image_size=56, seed=3, split="test")
    fixed = views(test)
    test.set_epoch(5)
    assert views(test) == fixed


def test_object_views_index_file_gives_fixed_views(object_root, scenes, tmp_path):
    index = tmp_path / "index.json"
    index.write_text(json.dumps({"obj_a": {"context": [5, 1, 0], "target": [3, 4]}, "obj_b": None}))
    data = ObjectViewsDataset(object_root, num_context=4, num_target=1, image_size=(H, W), index_file=index)
    assert len(data) == 1  # obj_b is null in the index
    sample = data[0]
    _check_format(sample, 3, 2, (H, W))  # the index's view counts win over num_context / num_target
    assert sample["context_indices"].tolist() == [5, 1, 0] and sample["target_indices"].tolist() == [3, 4]
    scene = scenes["obj_a"]
    torch.testing.assert_close(sample["target_images"], scene["images"][[3, 4]], atol=QUANT, rtol=0)
    extrinsics, _ = _expected_cameras(scene, [5, 1, 0, 3, 4], 3)
    torch.testing.assert_close(sample["target_extrinsics"], extrinsics[3:], atol=1e-5, rtol=1e-5)
    assert load_view_index(index) == {"obj_a": {"context": [5, 1, 0], "target": [3, 4]}}


def test_object_views_errors(object_root, tmp_path):
    with pytest.raises(FileNotFoundError, match="opencv_cameras.json"):
        ObjectViewsDataset(tmp_path, image_size=56)
    broken = tmp_path / "broken"
    (broken / "obj").mkdir(parents=True)
    frames = json.loads((object_root / "obj_a" / "opencv_cameras.json").read_text())["frames"]
    for frame in frames:
        frame["file_path"] = str(object_root / "obj_a" / frame["file_path"])  # absolute paths work too
    del frames[2]["fx"]
    cameras = broken / "obj" / "opencv_cameras.json"
    cameras.write_text(json.dumps({"frames": frames}))
    with pytest.raises(NVSDataError, match=r"opencv_cameras\.json: frames\[2\] has no key 'fx'"):
        ObjectViewsDataset(broken, num_context=2, num_target=2, image_size=56)[0]
    frames[2]["fx"] = 10.0
    frames[1]["file_path"] = "images/missing.png"
    cameras.write_text(json.dumps({"frames": frames}))
    index = tmp_path / "index.json"
    index.write_text(json.dumps({"obj": {"context": [1], "target": [0]}}))
    with pytest.raises(FileNotFoundError, match="missing.png"):
        ObjectViewsDataset(broken, image_size=56, index_file=index)[0]
    index.write_text(json.dumps({"obj": {"context": [0], "target": [9]}}))
    with pytest.raises(NVSDataError, match="frame 9 is out of range"):
        ObjectViewsDataset(broken, image_size=56, index_file=index)[0]
    index.write_text(json.dumps({"obj": {"context": [0]}}))
    with pytest.raises(NVSDataError, match="index.json: entry 'obj' has no key 'target'"):
        ObjectViewsDataset(broken, image_size=56, index_file=index)
    with pytest.raises(NVSDataError, match="fewer than num_context"):
        ObjectViewsDataset(broken, num_context=4, num_target=4, image_size=56)[0]
    with pytest.raises(ValueError, match="multiples of 14"):
        ObjectViewsDataset(object_root, image_size=50)


def test_scene_views_lvsm_layout(scene_root, scenes):
    data = SceneViewsDataset(scene_root / "full_list.txt", num_context=2, num_target=3, image_size=(H, W),
                             min_frame_dist=5, max_frame_dist=7, seed=0)
    assert len(data) == 2
    for index, name in enumerate(("scene_a", "scene_b")):
        sample = data[index]
        _check_format(sample, 2, 3, (H, W))
        assert sample["name"] == name
        start, end = sample["context_indices"].tolist()
        assert 5 <= end - start <= 7
        targets = sample["target_indices"].tolist()
        assert len(set(targets)) == 3 and all(start < t < end for t in targets)
        views = [start, end] + targets
        torch.testing.assert_close(torch.cat([sample["context_images"], sample["target_images"]]),
                                   scenes[name]["images"][views], atol=QUANT, rtol=0)
        torch.testing.assert_close(sample["target_intrinsics"], scenes[name]["intrinsics"][targets])
        extrinsics, _ = _expected_cameras(scenes[name], views, 2)
        torch.testing.assert_close(sample["target_extrinsics"], extrinsics[2:], atol=1e-5, rtol=1e-5)
    # The same scenes from the folder, from metadata/ and from a list of paths.
    for source in (scene_root, sorted((scene_root / "metadata").glob("*.json"))):
        again = SceneViewsDataset(source, image_size=(H, W), min_frame_dist=5, max_frame_dist=7, seed=0)
        assert [n for n, _ in again.items] == ["scene_a", "scene_b"]


def test_scene_views_index_and_centre_origin(scene_root, scenes, tmp_path):
    index = tmp_path / "evaluation_index.json"
    index.write_text(json.dumps({"scene_b": {"context": [0, 7], "target": [2, 5]}, "scene_a": None}))
    data = SceneViewsDataset(scene_root, image_size=56, index_file=index, split="test")
    assert len(data) == 1
    sample = data[0]
    _check_format(sample, 2, 2, (56, 56))
    assert sample["name"] == "scene_b" and sample["target_indices"].tolist() == [2, 5]
    raw = SceneViewsDataset(scene_root, image_size=56, index_file=index, split="test",
                            principal_point_origin="centre")[0]
    shift = raw["target_intrinsics"][:, :2, 2] - sample["target_intrinsics"][:, :2, 2]
    torch.testing.assert_close(shift, torch.tensor([75 / W, 56 / H]).expand(2, 2) * 0.5)


def test_scene_views_errors_and_short_scenes(scene_root, tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere.txt"):
        SceneViewsDataset(tmp_path / "nowhere.txt")
    listing = tmp_path / "full_list.txt"
    listing.write_text(f"{tmp_path / 'gone.json'}\n")
    with pytest.raises(FileNotFoundError, match="gone.json does not exist"):
        SceneViewsDataset(listing)[0]
    meta = json.loads((scene_root / "metadata" / "scene_a.json").read_text())
    del meta["frames"][4]["fxfycxcy"]
    broken = tmp_path / "broken.json"
    broken.write_text(json.dumps(meta))
    with pytest.raises(NVSDataError, match=r"broken\.json: frames\[4\] has no key 'fxfycxcy'"):
        SceneViewsDataset([broken], min_frame_dist=2, max_frame_dist=7, image_size=56)[0]
    # Scenes too short for the selector: an error in evaluation; in training the next long-enough scene.
    short = tmp_path / "short.json"
    short.write_text(json.dumps({"scene_name": "short", "frames": meta["frames"][:3]}))
    long_scene = scene_root / "metadata" / "scene_a.json"
    with pytest.raises(NVSDataError, match="short.json: 3 frames cannot give"):
        SceneViewsDataset([short], split="test", image_size=56)[0]
    train = SceneViewsDataset([short, long_scene], image_size=56, min_frame_dist=5, max_frame_dist=7)
    assert train[0]["name"] == "scene_a"


def test_load_rgb_composites_alpha_on_white(tmp_path):
    rgba = np.zeros((2, 3, 4), dtype=np.uint8)
    rgba[..., 2] = 255  # red in BGR order
    rgba[..., 3] = [[255, 0, 51], [255, 255, 0]]
    cv2.imwrite(str(tmp_path / "a.png"), rgba)
    image = load_rgb(tmp_path / "a.png")
    assert image.shape == (3, 2, 3) and image.dtype == torch.float32
    torch.testing.assert_close(image[:, 0, 0], torch.tensor([1.0, 0.0, 0.0]))
    torch.testing.assert_close(image[:, 0, 1], torch.tensor([1.0, 1.0, 1.0]))
    torch.testing.assert_close(image[:, 0, 2], torch.tensor([1.0, 0.8, 0.8]))
    grey = (np.arange(6, dtype=np.uint16).reshape(2, 3) * 10000).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "g.png"), grey)
    torch.testing.assert_close(load_rgb(tmp_path / "g.png")[1, 1, 2], torch.tensor(50000 / 65535))
    with pytest.raises(FileNotFoundError, match="cannot read image"):
        load_rgb(tmp_path / "none.png")


def test_synthetic_object_views():
    data = SyntheticObjectViews(3, num_context=4, num_target=2, image_size=56, seed=5)
    assert len(data) == 3 and data.context_views == [0, 2, 3, 5] and data.target_views == [1, 4]
    sample = data[1]
    _check_format(sample, 4, 2, (56, 56))
    scene = render_scene(data.config(1))
    assert data.config(1).background == "white" and data.config(1).motion == "static"
    torch.testing.assert_close(sample["target_images"], scene["images"][[1, 4]])
    extrinsics, scale = _expected_cameras(scene, [0, 2, 3, 5, 1, 4], 4)
    torch.testing.assert_close(sample["target_extrinsics"], extrinsics[4:], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(sample["scale"], scale)
    assert sample["name"] == "synthetic_000006"
    batch = next(iter(DataLoader(data, batch_size=2)))
    assert batch["context_images"].shape == (2, 4, 3, 56, 56) and batch["scale"].shape == (2,)
    assert batch["name"] == ["synthetic_000005", "synthetic_000006"]
