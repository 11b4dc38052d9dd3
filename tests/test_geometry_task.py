"""The geometry task: track supervision wiring, logged examples, and the learning check."""

from __future__ import annotations

from functools import partial

import lightning as L
import numpy as np
import pytest
import torch
from torch.utils.data import default_collate

from vggt_ft.backbone import VGGTBackbone
from vggt_ft.data import SceneConfig, SceneDataModule, SyntheticScenes
from vggt_ft.optim import WarmupCosine
from vggt_ft.tasks.geometry import GeometryTask

QUIET = dict(logger=False, enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
             accelerator="cpu", devices=1)


def test_track_head_is_supervised_from_tracks_visible_in_frame_0():
    scenes = SyntheticScenes(2, SceneConfig(num_frames=3, height=56, width=56, num_tracks=40, motion="rigid"))
    batch = default_collate([scenes[0], scenes[1]])
    task = GeometryTask(VGGTBackbone("tiny", heads=["camera", "depth", "point", "track"], trainable="full",
                                     verbose=False), num_query_points=8)
    queries, picked = task._queries(batch)
    assert queries.shape == (2, 8, 2)
    assert picked["tracks"].shape == (2, 3, 8, 2) and picked["track_visibility"].shape == (2, 3, 8)
    for b in range(2):
        assert picked["track_visibility"][b, 0].sum() == min(8, int(batch["track_visibility"][b, 0].sum()))
    losses, _ = task.compute_loss(batch, "train")
    assert {"loss_track_l1", "loss_vis", "loss_track_conf"} <= set(losses)
    losses["loss"].backward()
    grads = [p.grad for n, p in task.named_parameters() if "track_head" in n and p.grad is not None]
    assert grads and any(g.abs().sum() > 0 for g in grads), "the track loss does not reach the track head"


def test_learning_check_depth_error_falls_and_pose_auc_rises():
    """Fine-tuning the tiny model on 8 fixed scenes, validated on the same scenes (memorisation is the point)."""
    L.seed_everything(0)
    scenes = SyntheticScenes(8, SceneConfig(num_frames=4, height=56, width=56, num_objects=3, num_tracks=0), seed=0)
    data = SceneDataModule(train=scenes, val=scenes, frames=None, batch_size=4)
    task = GeometryTask(VGGTBackbone("tiny", trainable="full", verbose=False),
                        optimizer=partial(torch.optim.AdamW, lr=2e-3, weight_decay=0.0),
                        lr_scheduler=partial(WarmupCosine, warmup_steps=10, min_lr_ratio=0.05),
                        log_images_every_n_epochs=0)
    before = L.Trainer(**QUIET).validate(task, datamodule=data, verbose=False)[0]
    L.Trainer(max_steps=100, limit_val_batches=0, **QUIET).fit(task, datamodule=data)
    after = L.Trainer(**QUIET).validate(task, datamodule=data, verbose=False)[0]
    # Measured here (100 steps): AbsRel 0.46 -> 0.18, AUC@30 0.04 -> 0.34, point accuracy 0.215 -> 0.086.
    assert after["val/abs_rel"] < 0.6 * before["val/abs_rel"], (before, after)
    assert after["val/auc@30"] > before["val/auc@30"] + 0.15, (before, after)
    assert after["val/accuracy"] < before["val/accuracy"], (before, after)


def test_predict_writes_cameras_depth_and_points_per_folder(tmp_path, monkeypatch):
    from conftest import need_shared
    from test_recipes import fast_overrides
    from vggt_ft.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(["fit", "geometry", fast_overrides(tmp_path)]) == 0
    ckpt = tmp_path / "run" / "checkpoints" / "last.ckpt"
    out = tmp_path / "predictions"
    writer = ('[{"class_path": "vggt_ft.tasks.geometry.GeometryPredictionWriter", '
              f'"init_args": {{"output_dir": "{out}"}}}}]')
    assert main(["predict", "geometry", f"--ckpt_path={ckpt}", f"--trainer.callbacks={writer}",
                 "--trainer.logger=false", "--data.init_args.predict=vggt_ft.data.ImageFolders",
                 f"--data.init_args.predict.init_args.folders=[{need_shared('images', 'kitchen')}]",
                 "--data.init_args.predict.init_args.size=56"]) == 0
    data = np.load(out / "kitchen.npz")
    S = data["depth"].shape[0]
    assert S == 8 and data["extrinsics"].shape == (S, 3, 4) and data["intrinsics"].shape == (S, 3, 3)
    assert data["world_points"].shape[:1] == (S,) and data["world_points"].shape[-1] == 3
    assert not [p for p in out.rglob("*") if ".vggt-ft-tmp." in p.name]
    # What a person opens: the point cloud (pixels above the scene's median depth confidence, in the input's
    # colours), the frusta, the GLB, depth and confidence PNGs; and `vggt-ft view` reads the folder.
    from plyfile import PlyData

    from vggt_ft.viewer import find_scenes, load_scene

    vertex = PlyData.read(str(out / "kitchen.ply"))["vertex"].data
    keep = data["depth_conf"] > np.percentile(data["depth_conf"], 50)
    assert len(vertex) == keep.sum() > 0
    np.testing.assert_array_equal(np.stack([vertex[c] for c in ("red", "green", "blue")], -1), data["colors"][keep])
    assert len(PlyData.read(str(out / "kitchen_cameras.ply"))["face"]) == 6 * S
    assert (out / "kitchen.glb").is_file()
    assert len(list((out / "kitchen").glob("depth_*.png"))) == 2 * S  # depth and depth_conf per frame
    cameras_finite = np.isfinite(data["intrinsics"]).all() and np.isfinite(data["extrinsics"]).all()
    if cameras_finite:
        view = load_scene(find_scenes(out)[0])
        np.testing.assert_allclose(view.points[keep], np.stack([vertex[a] for a in "xyz"], -1), rtol=1e-4, atol=1e-4)
    else:
        # Two steps from random init may predict an infinite focal length: the viewer shows the point map instead.
        with pytest.warns(UserWarning, match="non-finite values: showing the point map"):
            view = load_scene(find_scenes(out)[0])
        assert view.extrinsics is None
        np.testing.assert_allclose(view.points, data["world_points"], rtol=1e-6)
