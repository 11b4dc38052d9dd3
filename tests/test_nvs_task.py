"""NVSTask: the network's shapes and gradients, how targets share sequences, prediction to PNG / MP4, the LPIPS
start-up check, and a learning check on a fixed synthetic set."""

from __future__ import annotations

import json
import warnings

import cv2
import lightning as L
import numpy as np
import pytest
import torch
import yaml
from torch.utils.data import Dataset

from conftest import REPO
from vggt_ft.backbone import VGGTBackbone
from vggt_ft.cli import main
from vggt_ft.data import SceneDataModule
from vggt_ft.optim import WarmupCosine
from vggt_ft.tasks.nvs import NVSPredictImages, NVSTask, SyntheticObjectViews, orbit_cameras, pinhole_intrinsics
from vggt_ft.tasks.nvs import losses as nvs_losses
from vggt_ft.tasks.nvs.metrics import psnr_per_image


@pytest.fixture
def one_thread():
    # On a loaded 2-core machine, 2 intra-op threads spin against each other: one thread is many times faster.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def tiny_task(**kwargs) -> NVSTask:
    backbone = VGGTBackbone("tiny", heads=[], trainable=kwargs.pop("trainable", "full"), verbose=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # no LPIPS here: NVSMetrics warns
        return NVSTask(backbone, lpips_metric=False, **kwargs)


def cameras(batch: int, num: int, size: int = 28, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    angles = torch.rand(batch, num, generator=g) * 1.0
    extrinsics = torch.zeros(batch, num, 3, 4)
    extrinsics[..., 0, 0] = angles.cos()
    extrinsics[..., 0, 2] = angles.sin()
    extrinsics[..., 1, 1] = 1
    extrinsics[..., 2, 0] = -angles.sin()
    extrinsics[..., 2, 2] = angles.cos()
    extrinsics[..., :, 3] = torch.randn(batch, num, 3, generator=g) * 0.3
    intrinsics = pinhole_intrinsics(size, size, 50.0).expand(batch, num, 3, 3).clone()
    return extrinsics, intrinsics


# -- the network ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("joint", [False, True])
def test_forward_shapes_and_range(joint):
    task = tiny_task(joint_targets=joint)
    images = torch.rand(2, 3, 3, 28, 42)
    extrinsics, intrinsics = cameras(2, 4, 28)
    intrinsics[..., 0, 2] = 20.5
    out = task(images, extrinsics, intrinsics)
    assert out.shape == (2, 4, 3, 28, 42)
    assert out.dtype == torch.float32
    assert 0 < out.min() and out.max() < 1


def test_forward_rejects_bad_shapes():
    task = tiny_task()
    with pytest.raises(ValueError, match="target_rays"):
        task.nvs(task.backbone, torch.rand(1, 2, 3, 28, 28), torch.rand(1, 2, 5, 28, 28))
    with pytest.raises(ValueError, match="context_images"):
        task.nvs(task.backbone, torch.rand(2, 3, 28, 28), torch.rand(1, 2, 6, 28, 28))


def test_gradient_reaches_ray_embedding_and_backbone():
    task = tiny_task()
    images = torch.rand(1, 2, 3, 28, 28)
    extrinsics, intrinsics = cameras(1, 2)
    task(images, extrinsics, intrinsics).square().mean().backward()
    agg = task.backbone.model.aggregator
    for name, p in [("ray_embed", task.nvs.ray_embed.proj.weight), ("rgb head", task.nvs.head.to_rgb[-1].weight),
                    ("patch_embed", next(agg.patch_embed.parameters())),
                    ("frame block 0", agg.frame_blocks[0].attn.qkv.weight),
                    ("global block 0", agg.global_blocks[0].attn.qkv.weight)]:
        assert p.grad is not None and p.grad.abs().sum() > 0, f"no gradient reaches {name}"


def test_frozen_backbone_still_trains_the_ray_embedding():
    task = tiny_task(trainable="frozen")
    extrinsics, intrinsics = cameras(1, 1)
    task(torch.rand(1, 2, 3, 28, 28), extrinsics, intrinsics).mean().backward()
    assert task.nvs.ray_embed.proj.weight.grad.abs().sum() > 0
    assert all(p.grad is None for p in task.backbone.parameters())


def test_separate_sequences_make_each_target_depend_on_its_own_camera_only():
    """joint_targets=False (LVSM's choice): changing target 1's camera leaves target 0 as it was, and rendering in
    chunks gives the same images as all at once; joint_targets=True: target 0 sees target 1 and changes."""
    images = torch.rand(1, 3, 3, 28, 28)
    extrinsics, intrinsics = cameras(1, 3)
    moved = extrinsics.clone()
    moved[0, 1, :, 3] += torch.tensor([0.5, -0.2, 0.3])
    task = tiny_task().eval()
    with torch.no_grad():
        a, b = task(images, extrinsics, intrinsics), task(images, moved, intrinsics)
        chunked = task(images, extrinsics, intrinsics, chunk_size=1)
    torch.testing.assert_close(a[:, 0], b[:, 0], atol=1e-5, rtol=0)
    torch.testing.assert_close(a[:, 2], b[:, 2], atol=1e-5, rtol=0)
    assert (a[:, 1] - b[:, 1]).abs().max() > 1e-4, "the moved target's image did not change"
    torch.testing.assert_close(a, chunked, atol=1e-5, rtol=0)

    torch.manual_seed(0)
    joint = tiny_task(joint_targets=True).eval()
    with torch.no_grad():
        a, b = joint(images, extrinsics, intrinsics), joint(images, moved, intrinsics)
    assert (a[:, 0] - b[:, 0]).abs().max() > 1e-6, "joint targets should attend to each other"


def test_context_cameras_are_not_read():
    task = tiny_task().eval()
    sample = SyntheticObjectViews(2, image_size=28, num_target=1)
    batch = torch.utils.data.default_collate([sample[0], sample[1]])
    with torch.no_grad():
        _, out = task.compute_loss(batch, "val")
        batch["context_extrinsics"] = torch.randn_like(batch["context_extrinsics"])
        _, again = task.compute_loss(batch, "val")
    torch.testing.assert_close(out["pred"], again["pred"])


# -- orbit and prediction -------------------------------------------------------------------------------------------
def test_orbit_starts_at_camera_zero_and_looks_at_the_centre():
    cams = orbit_cameras(8, distance=2.0)
    torch.testing.assert_close(cams[0], torch.eye(3, 4))
    R, t = cams[:, :, :3], cams[:, :, 3]
    centre_in_cam = R @ torch.tensor([0.0, 0.0, 2.0]) + t  # the centre, seen from each camera
    torch.testing.assert_close(centre_in_cam, torch.tensor([0.0, 0.0, 2.0]).expand(8, 3), atol=1e-5, rtol=0)
    torch.testing.assert_close(R @ R.transpose(1, 2), torch.eye(3).expand(8, 3, 3), atol=1e-5, rtol=0)


def write_images(folder, count=3, hw=(40, 60)):
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(count):
        cv2.imwrite(str(folder / f"view_{i}.png"), rng.integers(0, 255, (*hw, 3), dtype=np.uint8))


def test_predict_images_from_a_cameras_json(tmp_path):
    write_images(tmp_path / "imgs")
    def shifted(x: float) -> list:
        m = np.eye(4)
        m[0, 3] = x
        return m.tolist()

    cam = lambda m: {"w2c": m, "fx": 50.0, "fy": 50.0, "cx": 30.0, "cy": 20.0, "w": 60, "h": 40}  # noqa: E731
    (tmp_path / "cams.json").write_text(json.dumps(
        {"context": [cam(shifted(0)), cam(shifted(-2)), cam(shifted(-4))], "target": [cam(shifted(-2))]}))
    item = NVSPredictImages(str(tmp_path / "imgs"), cameras_json=str(tmp_path / "cams.json"), image_size=28)[0]
    assert item["context_images"].shape == (3, 3, 28, 28)
    # Context cameras 1 and 2 sit 2 and 4 units from camera 0: the unit becomes 3, the target (2 units) lands at 2/3.
    torch.testing.assert_close(item["target_extrinsics"][0, :, 3], torch.tensor([-2 / 3, 0.0, 0.0]))
    k = item["target_intrinsics"][0]
    assert k[0, 0] == pytest.approx(50 * 28 / 40) and k[0, 2] == pytest.approx(13.5, abs=1e-4)
    # The training data's scale mode applies: "max" takes the farthest context camera (4 units) as the unit.
    item = NVSPredictImages(str(tmp_path / "imgs"), cameras_json=str(tmp_path / "cams.json"), image_size=28,
                            scale_mode="max")[0]
    torch.testing.assert_close(item["target_extrinsics"][0, :, 3], torch.tensor([-0.5, 0.0, 0.0]))
    with pytest.raises(ValueError, match="scale_mode"):
        NVSPredictImages(str(tmp_path / "imgs"), scale_mode="median")


def fast_yaml(tmp_path, steps=2, **extra) -> str:
    run = tmp_path / "run"
    config = {"trainer": {"max_steps": steps, "val_check_interval": steps, "check_val_every_n_epoch": None,
                          "limit_val_batches": 1, "log_every_n_steps": 1, "enable_progress_bar": False,
                          "default_root_dir": str(run),
                          "logger": [{"class_path": "lightning.pytorch.loggers.CSVLogger",
                                      "init_args": {"save_dir": str(run), "name": "csv"}}],
                          "callbacks": [{"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                                         "init_args": {"dirpath": str(run / "checkpoints"), "save_last": True}},
                                        {"class_path": "vggt_ft.tasks.nvs.NVSVideoWriter",
                                         "init_args": {"output_dir": str(tmp_path / "out"), "fps": 4}}]},
              "data": {"init_args": {"train": {"init_args": {"image_size": 28, "num_scenes": 4}},
                                     "val": {"init_args": {"image_size": 28, "num_scenes": 2}}}}}
    config.update(extra)
    path = tmp_path / "fast.yaml"
    path.write_text(yaml.safe_dump(config))
    return str(path)


def test_predict_writes_png_frames_and_mp4_from_a_checkpoint(tmp_path, monkeypatch, one_thread):
    monkeypatch.chdir(tmp_path)
    fast = fast_yaml(tmp_path)
    assert main(["fit", "nvs", fast]) == 0
    ckpt = tmp_path / "run" / "checkpoints" / "last.ckpt"
    assert ckpt.is_file()
    write_images(tmp_path / "scene")
    assert main(["predict", "nvs", fast, "--ckpt_path", str(ckpt),
                 "--data.init_args.predict=vggt_ft.tasks.nvs.NVSPredictImages",
                 f"--data.init_args.predict.init_args.images={tmp_path / 'scene'}",
                 "--data.init_args.predict.init_args.image_size=28",
                 "--data.init_args.predict.init_args.orbit_frames=6"]) == 0
    frames = sorted((tmp_path / "out" / "scene").glob("frame_*.png"))
    assert len(frames) == 6
    assert cv2.imread(str(frames[0])).shape == (28, 28, 3)
    video = cv2.VideoCapture(str(tmp_path / "out" / "scene.mp4"))
    assert video.isOpened() and int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 6
    video.release()


def test_perceptual_recipe_without_lpips_fails_at_start(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(nvs_losses, "lpips_available", lambda net="vgg": (False, "LPIPS (VGG) is unavailable: test"))
    code = main(["fit", "nvs", fast_yaml(tmp_path), "--model.init_args.loss.init_args.perceptual_weight=0.5"])
    assert code == 2
    # jsonargparse wraps the error raised while building the model; the CLI digs out ours and prints it alone.
    err = capsys.readouterr().err
    assert "vggt-ft fit: error: " in err
    assert "NVSLoss(perceptual_weight=0.5) needs LPIPS" in err
    assert "perceptual_weight=0) for an MSE-only loss" in err
    assert not (tmp_path / "run" / "checkpoints").exists(), "training started before the LPIPS check"


def test_paper_preset_parses(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["fit", "nvs", str(REPO / "configs" / "paper" / "nvs-gso.yaml"), "--print_config"])
    assert exit_info.value.code in (0, None)
    config = yaml.safe_load(capsys.readouterr().out)
    model = config["model"]["init_args"]
    assert model["backbone"]["init_args"]["weights"] == "facebook/VGGT-1B"
    assert model["loss"]["init_args"]["perceptual_weight"] == 0.5
    assert config["data"]["init_args"]["train"]["init_args"]["num_context"] == 4
    assert config["data"]["init_args"]["train"]["init_args"]["image_size"] == 224
    assert config["trainer"]["precision"] == "bf16-mixed"


# -- learning check ---------------------------------------------------------------------------------------------
class Frozen(Dataset):
    """A fixed list of samples, rendered once."""

    def __init__(self, dataset) -> None:
        self.items = [dataset[i] for i in range(len(dataset))]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index):
        return self.items[index]


def mean_colour_psnr(dataset) -> float:
    """The baseline: each scene's mean context colour predicted at every target pixel, PSNR averaged over scenes."""
    values = []
    for item in dataset:
        colour = item["context_images"].mean(dim=(0, 2, 3))[None, :, None, None].expand_as(item["target_images"])
        values.append(psnr_per_image(colour, item["target_images"]).mean())
    return float(torch.stack(values).mean())


def test_tiny_model_learns_to_render_held_out_views(tmp_path, one_thread):
    """On fixed synthetic objects (56 px, 64 training scenes), 300 steps lift held-out PSNR >= 3 dB over step 0 and
    above the mean-colour baseline (a model that only paints the white background stays below it)."""
    L.seed_everything(0)
    views = dict(image_size=56, num_context=4, num_target=2, num_objects=4, fov_deg=40.0)
    train, val = Frozen(SyntheticObjectViews(64, seed=0, **views)), Frozen(SyntheticObjectViews(8, seed=1000, **views))
    task = tiny_task(optimizer=lambda p: torch.optim.AdamW(p, lr=1e-3, betas=(0.9, 0.95), weight_decay=0.05),
                     lr_scheduler=lambda opt: WarmupCosine(opt, warmup_steps=30), grad_clip={"*": 1.0})
    data = SceneDataModule(train=train, val=val, frames=None, batch_size=4)
    trainer = L.Trainer(max_steps=300, val_check_interval=300, check_val_every_n_epoch=None, num_sanity_val_steps=0,
                        logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, default_root_dir=str(tmp_path), accelerator="cpu")
    before = trainer.validate(task, datamodule=data, verbose=False)[0]["val/psnr"]
    trainer.fit(task, datamodule=data)
    after = trainer.callback_metrics["val/psnr"].item()
    baseline = mean_colour_psnr(val)
    print(f"held-out PSNR: step 0 {before:.2f} dB, step 300 {after:.2f} dB, mean-colour baseline {baseline:.2f} dB")
    assert after >= before + 3.0
    assert after > baseline
