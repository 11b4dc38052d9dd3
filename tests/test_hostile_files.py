"""Hostile and broken files given to the readers: images whose headers claim huge sizes, dataset files that are not
UTF-8 or hold values no camera has, names that point outside the scene, prediction files of the wrong shapes.

Part of the hostile-inputs suite with tests/test_hostile_inputs.py (whose helpers run the CLI and check its one-line
errors): every case is an :class:`~vggt_ft.errors.InputError` naming the file and the field, raised before
anything is decoded, trained or written. Cases that would allocate gigabytes without the check run in a subprocess
with a memory limit.
"""

from __future__ import annotations

import re
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import REPO
from test_colmap import S, _model_data, _write_binary, _write_scene, _write_text
from test_hostile_inputs import assert_one_line_error, cli
from test_recipes import fast_overrides
from test_scannetpp import SCENE, _write_dataset
from test_scene_outputs import _scene as _prediction_arrays
from vggt_ft.backbone import VGGTConfig
from vggt_ft.data.colmap import ColmapScenes, read_cameras, read_images, read_points3d
from vggt_ft.data.scannetpp import ScanNetPPDslrScenes
from vggt_ft.data.synthetic import SceneConfig, render_scene
from vggt_ft.errors import InputError
from vggt_ft.images import (
    DEFAULT_MAX_IMAGE_PIXELS,
    MAX_IMAGE_PIXELS_ENV,
    declared_size,
    decode_image,
    max_image_pixels,
    read_image_file,
    read_rgb,
    set_max_image_pixels,
)
from vggt_ft.io import save_npz_atomic
from vggt_ft.viewer import load_scene

PY = sys.executable


# -- images: the declared size is checked before decoding -----------------------------------------------------
def _encode(ext: str, image: np.ndarray, params=()) -> bytes:
    ok, data = cv2.imencode(ext, image, list(params))
    assert ok
    return data.tobytes()


def _png_chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def _claiming(fmt: str, width: int, height: int) -> bytes:
    """A small, whole file of format ``fmt`` whose header declares ``width x height``."""
    small = np.full((8, 8, 3), 90, np.uint8)
    if fmt == "png":
        # Rows of zeros compress to almost nothing: a 16000 x 16000 PNG of this kind is under a megabyte.
        rows = zlib.compress(b"\0" * (3 * width + 1) * min(height, 64))
        return (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
                + _png_chunk(b"IDAT", rows) + _png_chunk(b"IEND", b""))
    if fmt == "jpeg":
        data = bytearray(_encode(".jpg", small))
        sof = data.find(b"\xff\xc0")
        data[sof + 5:sof + 9] = struct.pack(">HH", height, width)
        return bytes(data)
    if fmt == "bmp":
        data = bytearray(_encode(".bmp", small))
        data[18:26] = struct.pack("<ii", width, height)
        return bytes(data)
    assert fmt == "webp"  # lossless: 14-bit sizes minus one after the signature byte
    data = bytearray(_encode(".webp", small, (cv2.IMWRITE_WEBP_QUALITY, 101)))
    assert data[12:16] == b"VP8L"
    bits = int.from_bytes(data[21:25], "little") & ~((1 << 28) - 1)
    data[21:25] = (bits | (width - 1) | ((height - 1) << 14)).to_bytes(4, "little")
    return bytes(data)


ENCODINGS = {"png": (".png", ()), "jpeg": (".jpg", ()), "jpeg-progressive": (".jpg", (cv2.IMWRITE_JPEG_PROGRESSIVE, 1)),
             "bmp": (".bmp", ()), "webp-lossy": (".webp", (cv2.IMWRITE_WEBP_QUALITY, 80)),
             "webp-lossless": (".webp", (cv2.IMWRITE_WEBP_QUALITY, 101))}


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_declared_size_is_the_decoded_size(encoding):
    ext, params = ENCODINGS[encoding]
    image = np.random.default_rng(0).integers(0, 255, (37, 53, 3), dtype=np.uint8)
    data = _encode(ext, image, params)
    assert declared_size(data) == (53, 37) == decode_image(data, "x").shape[1::-1]


# Each format's largest claim: 60000 x 60000 is past OpenCV's own limit (a cv2.error traceback before the check);
# WebP's 14-bit sizes stop at 16384, under it (OpenCV would allocate 0.8 GB, then read_rgb 3.2 GB).
OVERSIZED = {"png": (60000, 60000), "jpeg": (60000, 60000), "bmp": (60000, 60000), "webp": (16384, 16384),
             "png-16k": (16000, 16000)}


@pytest.mark.parametrize("reader", ["read_rgb", "read_image_file", "load_and_preprocess_images"])
@pytest.mark.parametrize("fmt", OVERSIZED)
def test_an_oversized_image_is_refused_before_decoding(fmt, reader, tmp_path):
    width, height = OVERSIZED[fmt]
    path = tmp_path / f"huge.{fmt.split('-')[0]}"
    path.write_bytes(_claiming(fmt.split("-")[0], width, height))
    assert declared_size(path.read_bytes()) == (width, height)
    module = "vggt_ft.backbone" if reader == "load_and_preprocess_images" else "vggt_ft.images"
    # 1.5 GB of address space: the imports fit, a decode of the claimed size does not.
    script = (f"import resource\nresource.setrlimit(resource.RLIMIT_AS, (3 << 29, 3 << 29))\n"
              f"from {module} import {reader}\nfrom vggt_ft.errors import InputError\n"
              f"try:\n    {reader}({str(path)!r})\nexcept InputError as err:\n"
              "    print(err)\n    raise SystemExit(3)\n")
    result = subprocess.run([PY, "-c", script], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert result.returncode == 3, result.stderr[-2000:]
    message = result.stdout.strip()
    assert len(message.splitlines()) == 1
    for needle in (str(path), f"{width}x{height}", str(DEFAULT_MAX_IMAGE_PIXELS), MAX_IMAGE_PIXELS_ENV):
        assert needle in message, message


def test_the_pixel_limit_is_raised_by_the_environment_the_function_and_the_argument(tmp_path, monkeypatch):
    monkeypatch.setenv(MAX_IMAGE_PIXELS_ENV, "1")  # recorded, so what set_max_image_pixels sets is undone after
    monkeypatch.delenv(MAX_IMAGE_PIXELS_ENV)
    path = tmp_path / "photo.png"
    cv2.imwrite(str(path), np.zeros((30, 40, 3), np.uint8))  # 1200 pixels
    assert max_image_pixels() == DEFAULT_MAX_IMAGE_PIXELS == 100_000_000
    assert read_rgb(path).shape == (30, 40, 3)
    with pytest.raises(InputError, match=r"photo\.png: the image declares 40x30 pixels .* limit of 1000 pixels"):
        read_rgb(path, max_pixels=1000)
    monkeypatch.setenv(MAX_IMAGE_PIXELS_ENV, "1199")
    with pytest.raises(InputError, match="limit of 1199 pixels"):
        read_image_file(path)
    assert read_image_file(path, max_pixels=1200).shape == (30, 40, 3)  # the argument wins
    set_max_image_pixels(1200)
    assert max_image_pixels() == 1200 and read_rgb(path).shape == (30, 40, 3)
    # Kept in the environment, so worker processes (spawned ones too) read the same limit.
    assert subprocess.run([PY, "-c", "from vggt_ft.images import max_image_pixels; print(max_image_pixels())"],
                          capture_output=True, text=True, timeout=60).stdout.strip() == "1200"


@pytest.mark.parametrize("value", ["lots", "0", "-5", "1.5", True])
def test_a_bad_pixel_limit_is_named(value, monkeypatch):
    if isinstance(value, str):
        monkeypatch.setenv(MAX_IMAGE_PIXELS_ENV, value)
        with pytest.raises(InputError, match=f"environment variable {MAX_IMAGE_PIXELS_ENV} must be a positive whole"):
            max_image_pixels()
    else:
        with pytest.raises(InputError, match="must be a positive whole number"):
            set_max_image_pixels(value)


@pytest.mark.parametrize("ext", [".tiff", ".pgm"])
def test_another_format_under_an_image_name_is_sized_from_its_header_too(ext, tmp_path):
    """OpenCV decodes by content: a TIFF (or PGM) named .png is read by Pillow's header, not let through."""
    ok, data = cv2.imencode(ext, np.zeros((11000, 11000), np.uint8))
    assert ok, ext
    path = tmp_path / "bomb.png"
    path.write_bytes(data.tobytes())
    assert declared_size(path.read_bytes()) == (11000, 11000)
    with pytest.raises(InputError, match=r"bomb\.png: the image declares 11000x11000 pixels"):
        read_rgb(path)


def test_opencvs_own_limit_is_one_line_too(tmp_path):
    # Raising our limit past OpenCV's (2^30 pixels) meets its check: an error naming the file, not a cv2.error.
    with pytest.raises(InputError, match=r"huge\.png: OpenCV cannot decode .*CV_IO_MAX_IMAGE_PIXELS"):
        decode_image(_claiming("png", 60000, 60000), "huge.png", max_pixels=4_000_000_000)


def test_a_truncated_image_is_still_named_as_truncated():
    data = _claiming("jpeg", 60000, 60000)
    with pytest.raises(InputError, match="truncated JPEG"):
        decode_image(data[: len(data) // 2], "cut.jpg")


def test_infer_refuses_an_oversized_png(tmp_path):
    folder = tmp_path / "photos"
    folder.mkdir()
    cv2.imwrite(str(folder / "a.png"), np.zeros((56, 56, 3), np.uint8))
    (folder / "b.png").write_bytes(_claiming("png", 60000, 60000))
    out = tmp_path / "p.npz"
    result = cli(["infer", str(folder), "--config", "tiny", "--size", "56", "--out", str(out)], cwd=tmp_path)
    assert result.returncode == 2, result.stderr[-2000:]
    assert_one_line_error(result.stderr, str(folder / "b.png"), "60000x60000", MAX_IMAGE_PIXELS_ENV)
    assert not out.exists()


# -- COLMAP -------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def scene():
    return render_scene(SceneConfig(num_frames=S, height=84, width=112, num_tracks=0, seed=5))


def _colmap(root: Path, scene, binary: bool, edit=None) -> Path:
    """A COLMAP scene folder (text or binary model) with ``edit(camera, images, points)`` applied to its model."""
    _write_scene(root, scene, binary, mvs=False)
    camera, images, points = _model_data(scene)
    camera, images, points = list(camera), [list(image) for image in images], [list(p) for p in points]
    if edit is not None:
        edit(camera, images, points)
    (_write_binary if binary else _write_text)(root / "sparse", camera, images, points)
    return root


def _param(i, value):
    def edit(camera, images, points):
        camera[4] = [*camera[4][:i], value, *camera[4][i + 1:]]
    return edit


def _image(field, value, image=1):
    def edit(camera, images, points):
        images[image][field] = value
    return edit


def _point(value):
    def edit(camera, images, points):
        points[0][1] = value
    return edit


# (edit, what the error names); the model's camera is PINHOLE fx fy cx cy, its images 1..3.
BAD_VALUES = {
    "nan-focal": (_param(0, float("nan")), r"camera 1 \(PINHOLE\): PARAMS\[0\] is nan"),
    "negative-focal": (_param(1, -80.0), r"camera 1 \(PINHOLE\): focal length fy \(PARAMS\[1\]\) is -80"),
    "zero-focal": (_param(0, 0.0), r"focal length fx \(PARAMS\[0\]\) is 0"),
    "inf-principal-point": (_param(2, float("inf")), r"camera 1 \(PINHOLE\): PARAMS\[2\] is inf"),
    "zero-quaternion": (_image(1, (0.0, 0.0, 0.0, 0.0)), r"image 2 \('frame_1\.png'\): QW QX QY QZ is \[0\.0, 0"),
    "nan-quaternion": (_image(1, (float("nan"), 0.0, 0.0, 1.0)), r"image 2 .*: QW QX QY QZ is \[nan"),
    "nan-translation": (_image(2, (0.0, float("nan"), 1.0)), r"image 2 .*: TX TY TZ is \[0\.0, nan"),
    "parent-name": (_image(4, "../outside.png", image=0), r"image 1 \('\.\./outside\.png'\): NAME has a '\.\.'"),
    "nested-parent-name": (_image(4, "sub/../../outside.png", image=0), r"image 1 .*: NAME has a '\.\.'"),
    "nan-point": (_point((0.0, float("nan"), 2.0)), r"points3D\.(txt:1|bin): point 1: X Y Z is \[0\.0, nan"),
}


@pytest.mark.parametrize("binary", [False, True], ids=["text", "binary"])
@pytest.mark.parametrize("case", BAD_VALUES)
def test_a_bad_colmap_value_is_refused_when_the_model_is_read(case, binary, scene, tmp_path):
    edit, pattern = BAD_VALUES[case]
    root = _colmap(tmp_path / "scene", scene, binary, edit)
    # The file a name escaping the images folder would reach: it exists, so only the check stops the read.
    cv2.imwrite(str(tmp_path / "outside.png"), np.zeros((84, 112, 3), np.uint8))
    with pytest.raises(InputError, match=pattern) as info:
        dataset = ColmapScenes([root], num_frames=S, use_mvs_depth=False)
        dataset.models[0].points3d  # noqa: B018 - points are read on first use
    message = str(info.value)
    assert str(root / "sparse") in message and len(message.splitlines()) == 1
    if not binary:
        assert re.search(r"\.txt:\d+: ", message), message  # text files: the line too


def test_an_absolute_image_name_is_refused(scene, tmp_path):
    outside = tmp_path / "outside.png"
    cv2.imwrite(str(outside), np.zeros((84, 112, 3), np.uint8))
    root = _colmap(tmp_path / "scene", scene, binary=False, edit=_image(4, str(outside), image=0))
    with pytest.raises(InputError, match=r"images\.txt:2: image 1 .*: NAME is an absolute path"):
        ColmapScenes([root], num_frames=S)


@pytest.mark.parametrize("stem, reader, line", [("cameras", read_cameras, 2), ("images", read_images, 4),
                                                ("points3D", read_points3d, 1)])
def test_colmap_text_that_is_not_utf8_names_the_file_and_line(stem, reader, line, scene, tmp_path):
    root = _colmap(tmp_path / "scene", scene, binary=False)
    path = root / "sparse" / f"{stem}.txt"
    lines = path.read_bytes().split(b"\n")
    lines[line - 1] += b" \xe9t\xe9"  # Latin-1, as an old editor might save it
    path.write_bytes(b"\n".join(lines))
    with pytest.raises(InputError, match=rf"{stem}\.txt:{line}: not UTF-8 text \(byte 0xe9"):
        reader(path)


def test_a_binary_image_name_that_is_not_utf8_is_named(scene, tmp_path):
    root = _colmap(tmp_path / "scene", scene, binary=True)
    path = root / "sparse" / "images.bin"
    path.write_bytes(path.read_bytes().replace(b"frame_0.png", b"fr\xe9me_0.png"))
    with pytest.raises(InputError, match=r"images\.bin: image 1's name at byte \d+ is not UTF-8 text"):
        ColmapScenes([root], num_frames=S)


def test_training_on_a_colmap_scene_with_a_nan_focal_length_stops_before_the_first_step(scene, tmp_path):
    root = _colmap(tmp_path / "scene", scene, binary=False, edit=_param(0, float("nan")))
    run = tmp_path / "fit"
    result = cli(["fit", "geometry", str(REPO / "configs" / "data" / "colmap.yaml"), fast_overrides(run),
                  f"--data.init_args.train.init_args.roots=[{root}]", f"--data.init_args.val.init_args.roots=[{root}]",
                  "--data.init_args.train.init_args.long_side=56", "--data.init_args.val.init_args.long_side=56"],
                 cwd=tmp_path)
    assert result.returncode == 2, result.stderr[-3000:]
    assert_one_line_error(result.stderr, str(root / "sparse" / "cameras.txt"), "camera 1", "PARAMS[0] is nan")
    assert not (run / "run" / "checkpoints").exists()


# -- ScanNet++ ----------------------------------------------------------------------------------------------------
def _scannetpp(tmp_path: Path, edit=None, transforms_edit=None) -> Path:
    """The release layout of tests/test_scannetpp.py; ``edit(dslr, root)`` changes its files."""
    root = _write_dataset(tmp_path / "scannetpp", transforms_edit)
    if edit is not None:
        edit(root / "data" / SCENE / "dslr", root)
    return root


def _replace(relative: str, old: bytes, new: bytes, count: int = 1):
    def edit(dslr, root):
        path = dslr / relative
        data = path.read_bytes()
        assert old in data
        path.write_bytes(data.replace(old, new, count))
    return edit


def _mask_path(value):
    def edit(transforms):
        transforms["frames"][0]["mask_path"] = value
    return edit


def _camera_param(i: int, value: str):
    def edit(dslr, root):
        path = dslr / "colmap" / "cameras.txt"
        head, line = path.read_text().splitlines()
        fields = line.split()
        fields[4 + i] = value
        path.write_text(f"{head}\n{' '.join(fields)}\n")
    return edit


def _pose(values: str):
    def edit(dslr, root):
        path = dslr / "colmap" / "images.txt"
        lines = path.read_text().splitlines()
        fields = lines[1].split()
        fields[1:8] = values.split()
        lines[1] = " ".join(fields)
        path.write_text("\n".join(lines) + "\n")
    return edit


# (edit, transforms_edit, what the error names): each is refused when the scene is first read.
SCANNETPP_BAD = {
    "nan-focal": (_camera_param(0, "nan"), None, r"cameras\.txt:2: camera 1 \(OPENCV_FISHEYE\): PARAMS\[0\] is nan"),
    "negative-focal": (_camera_param(1, "-50"), None, r"cameras\.txt:2: .*focal length fy \(PARAMS\[1\]\) is -50"),
    "inf-distortion": (_camera_param(5, "inf"), None, r"cameras\.txt:2: .*PARAMS\[5\] is inf"),
    "zero-quaternion": (_pose("0 0 0 0 1 2 3"), None, r"images\.txt:2: image 1 \('DSC00001\.JPG'\): QW QX QY QZ"),
    "nan-translation": (_pose("1 0 0 0 1 nan 3"), None, r"images\.txt:2: image 1 .*: TX TY TZ is \[1\.0, nan"),
    "parent-image-name": (_replace("colmap/images.txt", b" DSC00001.JPG", b" ../DSC00001.JPG"), None,
                          r"images\.txt:2: image 1 .*: NAME has a '\.\.'"),
    "parent-mask-path": (None, _mask_path("../../../../outside.png"),
                         r"transforms\.json: frame DSC00001\.JPG: mask_path '\.\./\.\./.*' has a '\.\.'"),
    "absolute-mask-path": (None, _mask_path("/etc/hostname"), r"mask_path '/etc/hostname' is an absolute path"),
    "mask-path-not-a-string": (None, _mask_path(7), r"frame DSC00001\.JPG: mask_path 7 is not a string"),
    "transforms-not-utf8": (_replace("nerfstudio/transforms.json", b'"camera_model"', b'"camera_m\xe9del"'), None,
                            r"transforms\.json:\d+: not UTF-8 text \(byte 0xe9"),
}


@pytest.mark.parametrize("case", SCANNETPP_BAD)
def test_a_bad_scannetpp_file_is_refused_when_the_scene_is_read(case, tmp_path):
    edit, transforms_edit, pattern = SCANNETPP_BAD[case]
    root = _scannetpp(tmp_path, edit, transforms_edit)
    # What a mask_path escaping the masks folder would reach: it exists, so only the check stops the read.
    cv2.imwrite(str(tmp_path / "outside.png"), np.full((84, 126), 255, np.uint8))
    dataset = ScanNetPPDslrScenes(root, load_depth=False)
    with pytest.raises(InputError, match=pattern) as info:
        dataset.load_scene(0)
    assert str(root / "data" / SCENE / "dslr") in str(info.value) and len(str(info.value).splitlines()) == 1


@pytest.mark.parametrize("split_line, pattern", [
    (b"0a1b\xe92c3d\n", r"nvs_sem_train\.txt:2: not UTF-8 text \(byte 0xe9"),
    (b"../../outside\n", r"nvs_sem_train\.txt:2: scene id '\.\./\.\./outside' has a '\.\.' component"),
    (b"/tmp\n", r"nvs_sem_train\.txt:2: scene id '/tmp' is an absolute path"),
    (b"a/b\n", r"nvs_sem_train\.txt:2: scene id 'a/b' has a '/'"),
], ids=["not-utf8", "parent", "absolute", "nested"])
def test_a_bad_scannetpp_split_file_names_the_line(split_line, pattern, tmp_path):
    root = _scannetpp(tmp_path)
    split = root / "splits" / "nvs_sem_train.txt"
    split.write_bytes(f"{SCENE}\n".encode() + split_line)
    with pytest.raises(InputError, match=pattern):
        ScanNetPPDslrScenes(root)


def test_scannetpp_scene_ids_given_directly_are_checked_too(tmp_path):
    root = _scannetpp(tmp_path)
    with pytest.raises(InputError, match=r"scenes: scene id '\.\.' has a '\.\.' component"):
        ScanNetPPDslrScenes(root, scenes=[SCENE, ".."])


def test_training_on_a_scannetpp_split_that_is_not_utf8_stops_before_the_first_step(tmp_path):
    root = _scannetpp(tmp_path)
    split = root / "splits" / "nvs_sem_train.txt"
    split.write_bytes(b"\xff\xfe" + SCENE.encode("utf-16-le"))  # saved as UTF-16 by an editor
    run = tmp_path / "fit"
    result = cli(["fit", "fisheye", str(REPO / "configs" / "data" / "scannetpp.yaml"), fast_overrides(run),
                  f"--data.init_args.train.init_args.root={root}", f"--data.init_args.val.init_args.root={root}",
                  "--data.init_args.val.init_args.split=nvs_sem_train"], cwd=tmp_path)
    assert result.returncode == 2, result.stderr[-3000:]
    assert_one_line_error(result.stderr, f"{split}:1: not UTF-8 text")
    assert not (run / "run" / "checkpoints").exists()


# -- backbone config files ----------------------------------------------------------------------------------------
BAD_CONFIGS = {
    "not-utf8.yaml": (b"depth: 2\n# r\xe9glages\n", r"not-utf8\.yaml:2: not UTF-8 text \(byte 0xe9"),
    "not-utf8.json": (b'{"depth": 2, "x": "\xff"}', r"not-utf8\.json:1: not UTF-8 text \(byte 0xff"),
    "syntax.yaml": (b"depth: 2\nembed_dim: [64\nnum_heads: 2\n", r"syntax\.yaml:3: not valid YAML: "),
    "syntax.json": (b'{"depth": 2,\n "embed_dim": }', r"syntax\.json:2: not valid JSON: Expecting value"),
    "zero-heads.yaml": (b"num_heads: 0\n", r"zero-heads\.yaml: invalid VGGT config: num_heads must be positive"),
    "zero-block.yaml": (b"aa_block_size: 0\n", r"invalid VGGT config: aa_block_size must be positive, got 0"),
    "camera-heads.yaml": (b"camera_head: {num_heads: 0}\n", r"camera_head\.num_heads must be positive"),
    "negative-features.yaml": (b"dense_head: {features: -8}\n", r"dense_head\.features must be positive, got -8"),
    "nan-ratio.yaml": (b"mlp_ratio: .nan\n", r"nan-ratio\.yaml\.mlp_ratio: expected float, got nan"),
    "number-keys.yaml": (b"1: 2\ndepthh: 3\n", r"number-keys\.yaml: unknown field\(s\) \['depthh', 1\]"),
}


@pytest.mark.parametrize("name", BAD_CONFIGS)
def test_a_bad_backbone_config_file_is_one_line_naming_it(name, tmp_path):
    content, pattern = BAD_CONFIGS[name]
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(InputError, match=pattern) as info:
        VGGTConfig.from_file(path)
    assert len(str(info.value).splitlines()) == 1


def test_infer_with_a_broken_config_file_is_one_line(tmp_path):
    folder = tmp_path / "photos"
    folder.mkdir()
    cv2.imwrite(str(folder / "a.png"), np.zeros((56, 56, 3), np.uint8))
    config = tmp_path / "mine.yaml"
    config.write_bytes(b"depth: 2\nembed_dim: [64\nnum_heads: 2\n")
    out = tmp_path / "p.npz"
    result = cli(["infer", str(folder), "--config", str(config), "--size", "56", "--out", str(out)], cwd=tmp_path)
    assert result.returncode == 2, result.stderr[-2000:]
    assert_one_line_error(result.stderr, f"{config}:3: not valid YAML")
    assert len([line for line in result.stderr.splitlines() if line.strip()]) == 2  # the random-weights note too
    assert not out.exists()


# -- prediction files for `vggt-ft view` --------------------------------------------------------------------------
def _set(key, value, points_from="depth"):
    def edit(arrays):
        arrays[key] = value(arrays[key]) if callable(value) else value
    return edit, points_from


# (edit, points_from, what the error names); the file is a 2-frame 12 x 16 prediction of `vggt-ft infer`.
BAD_PREDICTIONS = {
    "1d-world-points": (*_set("world_points", np.ones(12, np.float32), "point_map"),
                        r"world_points must be \[S, H, W, 3\], got \[12\]"),
    "world-points-no-xyz": (*_set("world_points", lambda a: a[..., :2]),
                            r"world_points must be \[S, H, W, 3\], got \[2, 12, 16, 2\]"),
    "empty-world-points": (*_set("world_points", np.ones((0, 12, 16, 3), np.float32)),
                           r"world_points \[S, H, W, 3\] is empty \(\[0, 12, 16, 3\]\)"),
    "text-world-points": (*_set("world_points", np.full((2, 12, 16, 3), "x")),
                          r"world_points has dtype <U1, expected real numbers \[S, H, W, 3\]"),
    "conf-shape": (*_set("world_points_conf", np.ones((2, 12), np.float32), "point_map"),
                   r"world_points_conf must be \[S, H, W\] \(or \[S, H, W, 1\]\) = \[2, 12, 16\], got \[2, 12\]"),
    "depth-conf-shape": (*_set("depth_conf", np.ones((2, 16, 12), np.float32)),
                         r"depth_conf must be .* = \[2, 12, 16\], got \[2, 16, 12\]"),
    "depth-shape": (*_set("depth", np.ones((2, 12, 15), np.float32)), r"depth must be .*, got \[2, 12, 15\]"),
    "complex-intrinsics": (*_set("intrinsics", lambda a: a.astype(np.complex64)),
                           r"intrinsics has dtype complex64, expected real numbers"),
    "images-shape": (*_set("images", lambda a: a[:, :, :6]), r"images must be \[S, 3, H, W\].*, got \[2, 3, 6, 16\]"),
    "colors-dtype": (*_set("colors", np.zeros((2, 12, 16, 3), np.float32)),
                     r"colors has dtype float32, expected uint8 \[S, H, W, 3\]"),
}


@pytest.mark.parametrize("case", BAD_PREDICTIONS)
def test_a_bad_prediction_file_names_the_key_and_the_shapes(case, tmp_path):
    edit, points_from, pattern = BAD_PREDICTIONS[case]
    arrays = {k: v.numpy() for k, v in _prediction_arrays().items()}
    arrays.setdefault("colors", None)
    edit(arrays)
    arrays = {k: v for k, v in arrays.items() if v is not None}
    path = tmp_path / "scene.npz"
    save_npz_atomic(path, arrays)
    with pytest.raises(InputError, match=pattern) as info:
        load_scene(path, points_from=points_from)
    assert str(info.value).startswith(f"{path}: ") and len(str(info.value).splitlines()) == 1


NON_FINITE_CAMERAS = {"nan-extrinsics": ("extrinsics", lambda a: np.where(np.eye(3, 4, dtype=bool), np.nan, a)),
                      "inf-intrinsics": ("intrinsics", lambda a: a + np.inf)}


@pytest.mark.parametrize("has_point_map", [True, False], ids=["with-point-map", "without"])
@pytest.mark.parametrize("case", NON_FINITE_CAMERAS)
def test_non_finite_cameras_show_the_point_map_or_are_refused(case, has_point_map, tmp_path):
    """A random-init model predicts infinite focal lengths: its point map is still shown (a warning, no cameras);
    with no point map to fall back on, the file is refused naming the key."""
    key, edit = NON_FINITE_CAMERAS[case]
    arrays = {k: v.numpy() for k, v in _prediction_arrays().items()}
    arrays[key] = edit(arrays[key])
    if not has_point_map:
        arrays = {k: v for k, v in arrays.items() if not k.startswith("world_points")}
    path = tmp_path / "scene.npz"
    save_npz_atomic(path, arrays)
    if has_point_map:
        with pytest.warns(UserWarning, match=f"{key} have non-finite values: showing the point map"):
            view = load_scene(path)
        assert view.extrinsics is None and view.intrinsics is None
        np.testing.assert_allclose(view.points, arrays["world_points"], rtol=1e-6)
    else:
        with pytest.raises(InputError, match=f"{key} have non-finite values .* no world_points"):
            load_scene(path)


def test_view_of_a_1d_world_points_file_is_one_line(tmp_path):
    path = tmp_path / "flat.npz"
    save_npz_atomic(path, {"world_points": np.ones(12, np.float32), "world_points_conf": np.ones(4, np.float32)})
    result = cli(["view", str(path), "--port", "8765"], cwd=tmp_path, timeout=120)
    assert result.returncode == 2, result.stderr[-2000:]
    assert_one_line_error(result.stderr, str(path), "world_points must be [S, H, W, 3], got [12]")
