"""Co3Dv2 sequences in the reference trainer's layout (vggt_ft.data.co3d), from a fixture written at test time."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from vggt_ft.data.co3d import Co3dScenes, depth_paths
from vggt_ft.data.synthetic import SceneConfig, render_scene

H, W, S = 84, 112, 4


@pytest.fixture(scope="module")
def scene():
    return render_scene(SceneConfig(num_frames=S, height=H, width=W, num_tracks=0, seed=7))


def _write_co3d(root: Path, scene, category="apple", split="train", sequences=("seq_a",)) -> tuple[Path, Path]:
    co3d_dir, annotation_dir = root / "co3d", root / "annotations"
    annotation_dir.mkdir(parents=True, exist_ok=True)
    annotations = {}
    for seq in sequences:
        frames = []
        for s in range(S):
            filepath = f"{category}/{seq}/images/frame{s:06d}.jpg"
            depth_rel, mask_rel = depth_paths(filepath)
            for rel in (filepath, depth_rel, mask_rel):
                (co3d_dir / rel).parent.mkdir(parents=True, exist_ok=True)
            rgb = (scene["images"][s].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
            cv2.imwrite(str(co3d_dir / filepath), rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 100])
            # Depth PNGs hold float16 bits in 16-bit pixels.
            depth16 = scene["depth"][s].numpy().astype(np.float16).view(np.uint16)
            cv2.imwrite(str(co3d_dir / depth_rel), depth16)
            cv2.imwrite(str(co3d_dir / mask_rel), scene["valid"][s].numpy().astype(np.uint8) * 255)
            frames.append({"filepath": filepath, "extri": scene["extrinsics"][s].tolist(),
                           "intri": scene["intrinsics"][s].tolist()})
        annotations[seq] = frames
    with gzip.open(annotation_dir / f"{category}_{split}.jgz", "wt") as file:
        json.dump(annotations, file)
    return co3d_dir, annotation_dir


def test_depth_paths_follow_reference_layout():
    assert depth_paths("apple/110_1/images/frame000001.jpg") == (
        "apple/110_1/depths/frame000001.jpg.geometric.png", "apple/110_1/depth_masks/frame000001.png")


def test_cameras_and_depth(tmp_path, scene):
    co3d_dir, annotation_dir = _write_co3d(tmp_path, scene)
    dataset = Co3dScenes(co3d_dir, annotation_dir, num_frames=S, out_hw=(H, W), min_frames=1)
    assert len(dataset) == 1
    out = dataset[0]
    assert out["images"].shape == (S, 3, H, W) and out["world_points"].shape == (S, H, W, 3)
    err = (out["extrinsics"][:, None] - scene["extrinsics"][None]).abs().flatten(2).amax(-1)
    frames = err.argmin(1)
    assert sorted(frames.tolist()) == list(range(S)) and err.amin(1).max() < 1e-6
    assert torch.allclose(out["intrinsics"], scene["intrinsics"][frames], atol=1e-5)
    gt_depth, gt_valid = scene["depth"][frames], scene["valid"][frames]
    valid = out["valid"]
    # Masked by the depth masks, and (as the reference) the farthest 2 % of each map dropped.
    assert not (valid & ~gt_valid).any()
    kept = valid.sum() / gt_valid.sum()
    assert 0.95 < kept < 0.995
    # float16 storage: about 3 significant digits.
    assert torch.allclose(out["depth"][valid], gt_depth[valid], rtol=1e-3)
    assert torch.allclose(out["world_points"][valid], scene["world_points"][frames][valid], atol=0.02)
    assert (out["images"] - scene["images"][frames]).abs().mean() < 0.02


def test_all_depth_kept_without_percentile(tmp_path, scene):
    co3d_dir, annotation_dir = _write_co3d(tmp_path, scene)
    out = Co3dScenes(co3d_dir, annotation_dir, num_frames=S, out_hw=(H, W), min_frames=1,
                     depth_max_percentile=None)[0]
    err = (out["extrinsics"][:, None] - scene["extrinsics"][None]).abs().flatten(2).amax(-1)
    assert torch.equal(out["valid"], scene["valid"][err.argmin(1)])


def test_item_protocol_size_and_filters(tmp_path, scene):
    co3d_dir, annotation_dir = _write_co3d(tmp_path, scene, sequences=("seq_a", "seq_b"))
    dataset = Co3dScenes(co3d_dir, annotation_dir, categories=["apple"], num_frames=2, long_side=56,
                         min_frames=1)
    assert len(dataset) == 2
    assert dataset[1]["images"].shape == (2, 3, 42, 56)
    out = dataset[(0, 3)]
    assert out["images"].shape == (3, 3, 42, 56) and out["valid"].any()
    assert torch.allclose(out["intrinsics"][:, 0, 2], torch.tensor(28.0), atol=0.5)
    with pytest.raises(ValueError, match="at least 24 frames"):
        Co3dScenes(co3d_dir, annotation_dir)  # the reference's default minimum sequence length


def test_missing_annotation_file(tmp_path, scene):
    co3d_dir, annotation_dir = _write_co3d(tmp_path, scene)
    with pytest.raises(FileNotFoundError, match=r"banana_train\.jgz"):
        Co3dScenes(co3d_dir, annotation_dir, categories=["apple", "banana"], min_frames=1)
    with pytest.raises(FileNotFoundError, match=r"\*_test\.jgz"):
        Co3dScenes(co3d_dir, annotation_dir, split="test", min_frames=1)


def test_missing_depth_mask_named(tmp_path, scene):
    co3d_dir, annotation_dir = _write_co3d(tmp_path, scene)
    for mask in (co3d_dir / "apple" / "seq_a" / "depth_masks").iterdir():
        mask.unlink()
    dataset = Co3dScenes(co3d_dir, annotation_dir, num_frames=1, min_frames=1)
    with pytest.raises(FileNotFoundError, match=r"depth mask.*depth_masks"):
        dataset[0]
