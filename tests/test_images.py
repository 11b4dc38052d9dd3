"""Tests for vggt_ft.backbone.images."""

import warnings

import cv2
import numpy as np
import pytest
import torch

from vggt_ft.backbone.images import load_and_preprocess_images

from conftest import need_shared


@pytest.fixture(scope="module")
def kitchen_paths():
    KITCHEN = need_shared("images", "kitchen")
    paths = sorted(KITCHEN.glob("*.jpg"))
    assert paths, f"no test photos in {KITCHEN}"
    return paths


def expected_hw(height: int, width: int, mode: str, target: int) -> tuple[int, int]:
    if mode == "pad":
        return target, target
    return min(target, round(height * target / width / 14) * 14), target


@pytest.mark.parametrize("mode", ["crop", "pad"])
@pytest.mark.parametrize("target_size", [518, 224])
def test_kitchen_shapes_and_range(kitchen_paths, mode, target_size):
    height, width = cv2.imread(str(kitchen_paths[0])).shape[:2]
    images = load_and_preprocess_images(kitchen_paths, mode=mode, target_size=target_size)
    assert images.dtype == torch.float32
    assert images.shape == (len(kitchen_paths), 3, *expected_hw(height, width, mode, target_size))
    assert images.shape[-2] % 14 == 0 and images.shape[-1] % 14 == 0
    assert images.min() >= 0.0 and images.max() <= 1.0
    # A real photo, not a blank canvas.
    assert images.std() > 0.05


def test_pad_mode_pads_with_white(kitchen_paths):
    height, width = cv2.imread(str(kitchen_paths[0])).shape[:2]
    assert width > height, "the kitchen photos are landscape"
    content = round(height * 518 / width / 14) * 14
    top = (518 - content) // 2
    image = load_and_preprocess_images(kitchen_paths[:1], mode="pad")[0]
    assert (image[:, :top] == 1.0).all() and (image[:, top + content :] == 1.0).all()
    assert (image[:, top : top + content] < 1.0).any(dim=0).float().mean() > 0.5


def test_matches_opencv_rgb(kitchen_paths):
    # 518-wide photos need only a small vertical resize in crop mode; colours must come out RGB, not BGR.
    image = load_and_preprocess_images(kitchen_paths[:1])[0]
    bgr = cv2.imread(str(kitchen_paths[0])).astype(np.float32) / 255
    reference = cv2.resize(bgr, (image.shape[2], image.shape[1]), interpolation=cv2.INTER_CUBIC)[..., ::-1]
    np.testing.assert_allclose(image.permute(1, 2, 0).numpy(), np.clip(reference, 0, 1), atol=1e-5)


def test_folder_input(kitchen_paths, tmp_path):
    from_list = load_and_preprocess_images(kitchen_paths)
    kitchen = kitchen_paths[0].parent
    torch.testing.assert_close(load_and_preprocess_images(kitchen), from_list)
    torch.testing.assert_close(load_and_preprocess_images(str(kitchen)), from_list)

    # Extensions are matched case-insensitively and other files are skipped.
    cv2.imwrite(str(tmp_path / "b.PNG"), np.zeros((28, 28, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "a.Jpeg"), np.full((28, 28, 3), 255, np.uint8))
    (tmp_path / "notes.txt").write_text("not an image")
    images = load_and_preprocess_images(tmp_path, target_size=28)
    assert images.shape == (2, 3, 28, 28)
    assert images[0].min() > 0.9 and images[1].max() < 0.1  # sorted by name: a before b


def test_rgba_composites_onto_white(tmp_path):
    bgra = np.zeros((28, 28, 4), np.uint8)
    bgra[..., 2] = 255  # red in OpenCV's BGR order
    bgra[:, 10:20, 3] = 255
    bgra[:, 20:, 3] = 51  # 20 % opaque
    path = tmp_path / "rgba.png"
    cv2.imwrite(str(path), bgra)
    # 28 x 28 at target 28 is not resized, so the composite is exact.
    image = load_and_preprocess_images([path], target_size=28)[0]
    torch.testing.assert_close(image[:, :, :10], torch.ones(3, 28, 10))
    torch.testing.assert_close(image[:, :, 10:20], torch.tensor([1.0, 0, 0])[:, None, None].expand(3, 28, 10))
    torch.testing.assert_close(image[:, :, 20:], torch.tensor([1.0, 0.8, 0.8])[:, None, None].expand(3, 28, 8))


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_grayscale_loads_as_three_channels(tmp_path, dtype):
    top = np.iinfo(dtype).max
    gray = np.zeros((28, 42), dtype)
    gray[:, 21:] = top
    path = tmp_path / "gray.png"
    cv2.imwrite(str(path), gray)
    image = load_and_preprocess_images([path], target_size=42)[0]
    assert image.shape == (3, 28, 42)
    torch.testing.assert_close(image[0], image[1])
    torch.testing.assert_close(image[0], image[2])
    assert image[:, :, :20].max() == 0.0 and image[:, :, 22:].min() == 1.0


def test_mixed_sizes_are_padded_with_warning(kitchen_paths, tmp_path):
    portrait = tmp_path / "portrait.png"
    cv2.imwrite(str(portrait), np.zeros((300, 200, 3), np.uint8))
    with pytest.warns(UserWarning, match="different shapes"):
        images = load_and_preprocess_images([kitchen_paths[0], portrait], mode="crop")
    # The portrait is cropped to 518 x 518; the landscape photo (350 x 518) is centred between white bands.
    assert images.shape == (2, 3, 518, 518)
    assert (images[0, :, :84] == 1.0).all() and (images[0, :, 84 + 350 :] == 1.0).all()
    assert (images[1] == 0.0).all()


def test_same_sizes_do_not_warn(kitchen_paths):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_and_preprocess_images(kitchen_paths[:2])


def test_missing_file(tmp_path):
    with pytest.raises(ValueError, match="missing_photo.jpg"):
        load_and_preprocess_images([tmp_path / "missing_photo.jpg"])


def test_undecodable_file(tmp_path):
    path = tmp_path / "not_really.jpg"
    path.write_text("just text")
    with pytest.raises(ValueError, match="not_really.jpg"):
        load_and_preprocess_images([path])


def test_empty_folder(tmp_path):
    folder = tmp_path / "no_photos_here"
    folder.mkdir()
    (folder / "readme.txt").write_text("no images")
    with pytest.raises(ValueError, match="no_photos_here"):
        load_and_preprocess_images(folder)


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        ({"paths": []}, "at least one image"),
        ({"paths": ["x.jpg"], "mode": "stretch"}, "'crop', 'pad'.*'stretch'"),
        ({"paths": ["x.jpg"], "target_size": 500}, "target_size.*multiple of 14.*500"),
        ({"paths": ["x.jpg"], "target_size": 0}, "target_size"),
        ({"paths": ["x.jpg"], "target_size": -14}, "target_size"),
        ({"paths": ["x.jpg"], "target_size": 518.0}, "target_size"),
    ],
)
def test_bad_arguments(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        load_and_preprocess_images(**kwargs)
