"""The weights the package ships (``tiny-synthetic``): found by name, complete, what their card says, better than
random init on scenes they never saw, finite on real photos, and read with the architecture beside them."""

from __future__ import annotations

import hashlib
import json
import shutil

import lightning as L
import numpy as np
import pytest
import torch

from vggt_ft.backbone import VGGT, VGGTBackbone, VGGTConfig
from vggt_ft.backbone.weights import PRETRAINED_DIR, resolve_weights, shipped_weights, weights_config
from vggt_ft.errors import InputError

NAME = "tiny-synthetic"
ALL_HEADS = ["camera", "depth", "point", "track"]


@pytest.fixture(scope="module")
def card() -> dict:
    return json.loads((PRETRAINED_DIR / f"{NAME}.card.json").read_text())


def test_shipped_weights_resolve_by_name_inside_the_package(card):
    assert NAME in shipped_weights()
    path = resolve_weights(NAME)
    assert path == PRETRAINED_DIR / f"{NAME}.safetensors" and path.is_file()
    assert hashlib.sha256(path.read_bytes()).hexdigest() == card["sha256"]
    assert path.stat().st_size < 8e6, "a few MB, inside the wheel"
    # The architecture beside them is the tiny preset, field for field.
    assert VGGTConfig.from_file(weights_config(path)) == VGGTConfig.from_preset("tiny") == VGGTConfig.from_preset(
        card["config"])


def test_shipped_weights_load_strictly_with_every_head_and_pick_their_own_architecture():
    backbone = VGGTBackbone(weights=NAME, heads=ALL_HEADS, verbose=False)  # config=None: the file beside them
    assert backbone.config == VGGTConfig.from_preset("tiny")
    assert backbone.weights_path == resolve_weights(NAME)
    assert VGGT.from_pretrained(NAME).config == backbone.config


def test_a_config_other_than_the_weights_own_is_an_error_naming_both():
    with pytest.raises(InputError, match=r"tiny-synthetic\.config\.json.*embed_dim 1024 vs 64"):
        VGGTBackbone("vggt-1b", weights=NAME, verbose=False)


def test_a_file_of_that_name_here_comes_before_the_shipped_weights(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / NAME).write_bytes(b"")
    assert resolve_weights(NAME).resolve() == tmp_path / NAME
    (tmp_path / NAME).unlink()
    (tmp_path / NAME).mkdir()  # e.g. a run folder of that name: the error says what hides the shipped weights
    with pytest.raises(FileNotFoundError, match="hides the shipped weights"):
        resolve_weights(NAME)


@torch.no_grad()
def held_out(weights: str | None) -> dict[str, float]:
    from vggt_ft.data import SceneDataModule, SyntheticScenes
    from vggt_ft.data.synthetic import SceneConfig
    from vggt_ft.tasks.geometry import GeometryTask

    L.seed_everything(0, verbose=False)
    scenes = SyntheticScenes(4, SceneConfig(num_frames=4, height=112, width=112, num_objects=4, num_tracks=0),
                             seed=400_000)  # a seed no training and no recipe uses
    task = GeometryTask(VGGTBackbone("tiny", weights=weights, verbose=False), log_images_every_n_epochs=0)
    trainer = L.Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, accelerator="cpu", devices=1)
    return trainer.validate(task, datamodule=SceneDataModule(val=scenes, frames=None, batch_size=2),
                            verbose=False)[0]


def test_shipped_weights_know_depth_and_points_that_random_init_does_not():
    """One forward pass each on 4 held-out scenes (no training, so nothing chaotic to compare). Measured here:
    AbsRel 0.465 -> 0.102, point accuracy 0.216 -> 0.049. Their cameras are no better than random init's (AUC@30
    0.028 vs 0.019: 1000 CPU steps taught depth and points, not relative pose), which the card records too."""
    shipped, scratch = held_out(NAME), held_out(None)
    print({k: (round(scratch[k], 3), round(shipped[k], 3)) for k in ("val/abs_rel", "val/auc@30", "val/accuracy")})
    assert shipped["val/abs_rel"] < 0.4 * scratch["val/abs_rel"]
    assert shipped["val/accuracy"] < 0.4 * scratch["val/accuracy"]


def test_infer_with_the_shipped_weights_gives_finite_cameras_on_real_photos(tmp_path):
    from conftest import need_shared
    from vggt_ft.cli import main

    images = need_shared("images")
    folders = sorted(p for p in images.iterdir() if p.is_dir())
    assert folders
    assert main(["infer", *map(str, folders), "--weights", NAME, "--out", str(tmp_path / "out"), "--size", "224",
                 "--no-ply", "--no-cameras", "--no-glb", "--no-maps"]) == 0
    for folder in folders:
        data = np.load(tmp_path / "out" / f"{folder.name}.npz")
        for key in ("extrinsics", "intrinsics", "depth", "world_points"):
            assert np.isfinite(data[key]).all(), (folder.name, key)


def test_infer_reads_the_architecture_exported_beside_the_weights(tmp_path, capsys):
    """`vggt-ft export` writes x.safetensors and x.config.json: `infer --weights x.safetensors` needs no --config."""
    from vggt_ft.cli import main

    for suffix in (".safetensors", ".config.json"):
        shutil.copy(PRETRAINED_DIR / f"{NAME}{suffix}", tmp_path / f"x{suffix}")
    frames = tmp_path / "frames"
    frames.mkdir()
    rng = np.random.default_rng(0)
    import cv2

    for i in range(2):
        cv2.imwrite(str(frames / f"{i}.png"), rng.integers(0, 255, (56, 56, 3), dtype=np.uint8))
    assert main(["infer", str(frames), "--weights", str(tmp_path / "x.safetensors"), "--out",
                 str(tmp_path / "x.npz"), "--size", "56"]) == 0
    assert np.load(tmp_path / "x.npz")["depth"].shape[:1] == (2,)
    # Without the file beside them the default architecture (VGGT-1B) is built, and the weights do not fit it.
    (tmp_path / "x.config.json").unlink()
    assert main(["infer", str(frames), "--weights", str(tmp_path / "x.safetensors"), "--out",
                 str(tmp_path / "y.npz"), "--size", "56"]) == 2
    assert "does not fit the model" in capsys.readouterr().err
    assert not (tmp_path / "y.npz").exists()


# ---------------------------------------------------------------------------------------------- the recipes
def _recipe_weights(stem: str):
    import yaml

    from test_recipes import REPO

    config = yaml.safe_load((REPO / "recipes" / f"{stem}.yaml").read_text())
    return config["model"]["init_args"]["backbone"]["init_args"].get("weights")


#: per recipe whose embedded default starts from the shipped weights: the metric (lower is better) that 10 steps
#: from them must bring below ``ratio`` x the same 10 steps' from random init. Measured here (10 steps): geometry
#: AbsRel 0.133 vs 0.373, dynamic moving-point error 0.171 vs 0.364, fisheye range AbsRel 0.296 vs 0.326 (the
#: stand-in saw pinhole lenses only, so fisheye gains least).
LEARNING_CHECK = {"geometry": ("val/abs_rel", 0.8), "fisheye": ("val/abs_rel", 0.95),
                  "dynamic": ("val/point_error_dynamic", 0.8), "priors": ("val/abs_rel", 0.8)}


def _stems_from_shipped_weights() -> list[str]:
    from test_recipes import RECIPES

    return sorted(p.stem for p in RECIPES if _recipe_weights(p.stem) == NAME)


def test_every_recipe_that_starts_from_the_shipped_weights_has_a_learning_check():
    assert set(_stems_from_shipped_weights()) == set(LEARNING_CHECK)


@pytest.mark.parametrize("stem", sorted(LEARNING_CHECK))
def test_recipe_from_the_shipped_weights_beats_the_same_recipe_from_scratch(stem, tmp_path, monkeypatch):
    """The embedded default for 10 steps, from ``tiny-synthetic`` and from random init, validated on the same
    held-out batch. Measured at 100 steps (benchmarks/stand_in_vs_scratch.py): geometry AbsRel 0.119 vs 0.243,
    dynamic moving-point error 0.192 vs 0.450."""
    import csv

    from test_recipes import fast_overrides
    from vggt_ft.cli import main

    monkeypatch.chdir(tmp_path)
    (metric, ratio), scores = LEARNING_CHECK[stem], {}
    for weights in (NAME, "null"):
        run = tmp_path / ("shipped" if weights == NAME else "scratch")
        assert main(["fit", stem, fast_overrides(run, steps=10), "--trainer.enable_checkpointing=false",
                     "--trainer.callbacks=[]", f"--model.init_args.backbone.init_args.weights={weights}"]) == 0
        rows = list(csv.DictReader(next((run / "run").glob("csv/version_*/metrics.csv")).open()))
        scores[weights] = [float(r[metric]) for r in rows if r.get(metric)][-1]
    print(stem, metric, scores)
    assert scores[NAME] < ratio * scores["null"], scores
