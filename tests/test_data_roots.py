"""A dataset with one flag: ``--data.root DIR`` (and ``--data.annotation_root`` / ``--data.depth_root`` /
``--data.val_root``) fills the folders of every split's datasets, as each preset's header command gives it; a
folder that does not exist, a root left unset and a root no dataset reads are one-line errors (exit 2) before the
backbone is built, and a run that stops before it trains leaves no empty run folder behind."""

from __future__ import annotations

import functools
import pickle
import shlex
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import REPO
from test_hostile_inputs import assert_one_line_error, exit_code
from vggt_ft.cli import expand_recipes
from vggt_ft.data.roots import EVAL_ROOT, EVAL_SPLITS, MODULE_ROOTS
from vggt_ft.errors import InputError
from vggt_ft.lightning_cli import (SPLITS, VGGTLightningCLI, _dataset_nodes, _get, build_lightning, fill_data_roots,
                                   new_folders, remove_empty_folders)

DATA_PRESETS = sorted((REPO / "configs" / "data").glob("*.yaml"))


def _fit_command(preset: Path) -> list[str]:
    """The words of a preset's first ``# vggt-ft fit ...`` header line, its ``\\`` continuations joined."""
    lines = [line.lstrip("#").strip() for line in preset.read_text().splitlines() if line.startswith("#")]
    for i, line in enumerate(lines):
        if line.split()[:2] == ["vggt-ft", "fit"]:
            text = line
            while text.endswith("\\"):
                i += 1
                text = text[:-1] + " " + lines[i]
            return shlex.split(text.split("  # ")[0])[1:]
    raise AssertionError(f"{preset} has no '# vggt-ft fit' header line")


def _names_data(preset: Path) -> bool:
    return any(word.startswith("--data.") for word in _fit_command(preset))


PRESETS = DATA_PRESETS + sorted(p for p in (REPO / "configs" / "paper").glob("*.yaml") if _names_data(p))
IDS = [f"{p.parent.name}/{p.stem}" for p in PRESETS]


def _split_command(words: list[str]) -> tuple[list[str], dict[str, str]]:
    """``(["fit", recipe, yaml, ...], {module root: the header's value})``: the header's data flags, the rest
    dropped (``--trainer.devices 8``)."""
    positional, flags, i = [], {}, 0
    while i < len(words):
        word = words[i]
        if not word.startswith("--"):
            positional.append(str(REPO / word) if word.endswith(".yaml") else word)
            i += 1
            continue
        name, _, value = word[2:].partition("=")
        if not value:
            value, i = words[i + 1], i + 1
        if name.startswith("data."):
            flags[name[len("data."):]] = value
        i += 1
    return positional, flags


class _Parsed(Exception):
    def __init__(self, config) -> None:
        self.config = config


def parsed(argv: list[str], monkeypatch) -> object:
    """The config ``vggt-ft`` would build from, after its preflight checks (nothing is built)."""
    def stop(cli):
        raise _Parsed(cli.config[cli.subcommand])

    monkeypatch.setattr(VGGTLightningCLI, "instantiate_classes", stop)
    with pytest.raises(_Parsed) as info:
        build_lightning(expand_recipes(argv))
    return info.value.config


def _readers(data) -> list[tuple[str, str, object, type]]:
    """``(split, key, init_args, class)`` of every dataset that declares data roots and names no folders itself."""
    out = []
    for split in SPLITS:
        for where, node, cls in _dataset_nodes(_get(_get(data, "init_args"), split), f"data.init_args.{split}"):
            args = _get(node, "init_args")
            if getattr(cls, "data_roots", None) and not any(_get(args, a) is not None
                                                            for a in getattr(cls, "own_folders", ())):
                out.append((split, where, args, cls))
    return out


@pytest.fixture
def no_backbone(monkeypatch):
    """Building the backbone (and fetching its weights) fails the command with another error than the one the test
    expects: the data checks must come first."""
    from vggt_ft.backbone.module import VGGTBackbone

    @functools.wraps(VGGTBackbone.__init__)  # the signature stays: jsonargparse reads the arguments from it
    def refuse(*args, **kwargs):
        raise AssertionError("the backbone was built before the data was checked")

    monkeypatch.setattr(VGGTBackbone, "__init__", refuse)


@pytest.mark.parametrize("preset", PRESETS, ids=IDS)
def test_the_header_command_fills_every_splits_folders(preset, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    argv, flags = _split_command(_fit_command(preset))
    assert "root" in flags, f"{preset}'s header command gives no --data.root"
    assert set(flags) <= {*MODULE_ROOTS, EVAL_ROOT}, flags
    folders = {}
    for name in flags:
        folders[name] = tmp_path / name
        folders[name].mkdir()
        argv += [f"--data.{name}", str(folders[name])]
    data = parsed(argv, monkeypatch)["data"]
    readers = _readers(data)
    assert readers, f"no dataset of {preset} reads a folder"
    for split, where, args, cls in readers:
        for arg, source in cls.data_roots.items():
            if source == "root" and split in EVAL_SPLITS and EVAL_ROOT in folders:
                source = EVAL_ROOT
            expected = str(folders[source]) if source in folders else None
            assert _get(args, arg) == expected, f"{where}.init_args.{arg} ({cls.__name__}): {_get(args, arg)!r}"
            assert expected is not None or not MODULE_ROOTS[source][1], f"{where}.init_args.{arg} left unset"


@pytest.mark.parametrize("preset", PRESETS, ids=IDS)
def test_a_missing_root_folder_is_one_line_before_the_backbone_and_leaves_no_run_folder(preset, tmp_path, capsys,
                                                                                       monkeypatch, no_backbone):
    monkeypatch.chdir(tmp_path)
    argv, _ = _split_command(_fit_command(preset))
    missing = tmp_path / "no" / "such" / "folder"
    assert exit_code([*argv, "--data.root", str(missing)]) == 2
    captured = capsys.readouterr()
    assert_one_line_error(captured.err, f"--data.root {missing}: the folder does not exist")
    assert "vggt-ft backbone:" not in captured.out
    assert list(tmp_path.iterdir()) == [], "the failed run left folders behind"


@pytest.mark.parametrize("preset", DATA_PRESETS, ids=lambda p: p.stem)
def test_an_unset_root_names_the_flag_before_the_backbone(preset, tmp_path, capsys, monkeypatch, no_backbone):
    """The README's Co3D example set one of four fields: each preset without its roots says which flag is missing."""
    monkeypatch.chdir(tmp_path)
    argv, _ = _split_command(_fit_command(preset))
    assert exit_code(argv) == 2
    captured = capsys.readouterr()
    assert_one_line_error(captured.err, "is not set: give the folder with --data.root DIR")
    assert "vggt-ft backbone:" not in captured.out
    assert list(tmp_path.iterdir()) == []


def test_the_long_and_the_short_flag_are_the_same(tmp_path, monkeypatch):
    preset = str(REPO / "configs" / "data" / "scannetpp.yaml")
    roots = []
    for flag in ("--data.root", "--data.init_args.root"):
        data = parsed(["fit", "fisheye", preset, flag, str(tmp_path)], monkeypatch)["data"]
        roots.append([_get(args, "root") for _, _, args, _ in _readers(data)])
    assert roots[0] == roots[1] == [str(tmp_path)] * 2


def test_a_splits_own_folder_wins(tmp_path, monkeypatch):
    (tmp_path / "val").mkdir()
    data = parsed(["fit", "fisheye", str(REPO / "configs" / "data" / "scannetpp.yaml"), "--data.root", str(tmp_path),
                   f"--data.init_args.val.init_args.root={tmp_path / 'val'}"], monkeypatch)["data"]
    assert [_get(args, "root") for _, _, args, _ in _readers(data)] == [str(tmp_path), str(tmp_path / "val")]


def test_a_splits_own_missing_folder_is_named_before_the_backbone(tmp_path, capsys, monkeypatch, no_backbone):
    monkeypatch.chdir(tmp_path)
    missing = tmp_path / "missing"
    assert exit_code(["fit", "fisheye", str(REPO / "configs" / "data" / "scannetpp.yaml"), "--data.root",
                      str(tmp_path), f"--data.init_args.train.init_args.root={missing}"]) == 2
    assert_one_line_error(capsys.readouterr().err, f"data.init_args.train.init_args.root {missing}: the folder does "
                                                   "not exist")


def test_a_root_no_dataset_reads_is_an_error(tmp_path, capsys, monkeypatch, no_backbone):
    """`vggt-ft fit fisheye --data.root /data/scannetpp` without the preset would train on synthetic scenes."""
    monkeypatch.chdir(tmp_path)
    assert exit_code(["fit", "fisheye", "--data.root", str(tmp_path)]) == 2
    assert_one_line_error(capsys.readouterr().err, f"--data.root {tmp_path}: no dataset of this run takes it",
                          "configs/data")
    assert exit_code(["fit", "geometry", str(REPO / "configs" / "data" / "co3d.yaml"), "--data.root", str(tmp_path),
                      "--data.annotation_root", str(tmp_path), "--data.depth_root", str(tmp_path)]) == 2
    assert_one_line_error(capsys.readouterr().err, "--data.depth_root", "no dataset of this run takes it")


def test_a_data_error_after_the_model_leaves_no_empty_run_folder(tmp_path, capsys, monkeypatch):
    """The loggers create the run folder when they are built; a dataset that fails then removes it again (only
    what this run created, only if empty)."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "empty").mkdir()
    colmap = str(REPO / "configs" / "data" / "colmap.yaml")
    assert exit_code(["fit", "geometry", colmap, "--data.root", "empty"]) == 2
    assert_one_line_error(capsys.readouterr().err, "neither a COLMAP scene")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty"]
    (tmp_path / "runs" / "geometry").mkdir(parents=True)  # an earlier run's folder stays
    assert exit_code(["fit", "geometry", colmap, "--data.root", "empty"]) == 2
    assert (tmp_path / "runs" / "geometry").is_dir()


def test_only_empty_folders_this_run_created_are_removed(tmp_path):
    (tmp_path / "old").mkdir()
    tops = new_folders([str(tmp_path / "old" / "run"), str(tmp_path / "new" / "run" / "checkpoints"),
                        str(tmp_path / "new" / "run")])
    assert tops == [tmp_path / "old" / "run", tmp_path / "new"]
    for top in ("old/run/csv", "new/run/checkpoints", "new/kept"):
        (tmp_path / top).mkdir(parents=True)
    (tmp_path / "new" / "kept" / "metrics.csv").write_text("step\n")
    remove_empty_folders(tops)
    assert not (tmp_path / "old" / "run").exists() and (tmp_path / "old").is_dir()
    assert not (tmp_path / "new" / "run").exists() and (tmp_path / "new" / "kept" / "metrics.csv").is_file()


def _node(cls: str, **init_args) -> dict:
    return {"class_path": cls, "init_args": init_args}


def test_wrapped_and_mixed_datasets_are_filled_and_own_folders_are_left_alone(tmp_path):
    for name in ("root", "anno", "val"):
        (tmp_path / name).mkdir()
    scannetpp = "vggt_ft.data.scannetpp.ScanNetPPDslrScenes"
    co3d = "vggt_ft.data.co3d.Co3dScenes"
    data = _node("vggt_ft.data.SceneDataModule", root=str(tmp_path / "root"), annotation_root=str(tmp_path / "anno"),
                 val_root=str(tmp_path / "val"),
                 train=_node("vggt_ft.data.SceneMixture", datasets=[
                     _node(scannetpp, split="a"), _node("vggt_ft.data.FisheyeViews", dataset=_node(co3d)),
                     _node("vggt_ft.data.colmap.ColmapScenes", roots=["/elsewhere"])]),
                 val=_node(scannetpp, split="b"), test=_node("vggt_ft.data.SyntheticScenes", num_scenes=1))
    fill_data_roots(data)
    mixed = data["init_args"]["train"]["init_args"]["datasets"]
    assert mixed[0]["init_args"]["root"] == str(tmp_path / "root")
    assert mixed[1]["init_args"]["dataset"]["init_args"] == {"co3d_dir": str(tmp_path / "root"),
                                                             "annotation_dir": str(tmp_path / "anno")}
    assert mixed[2]["init_args"] == {"roots": ["/elsewhere"]}  # names its scenes itself
    assert data["init_args"]["val"]["init_args"]["root"] == str(tmp_path / "val")
    assert "render_root" not in mixed[0]["init_args"]  # optional (depth inside root): left to its default
    del data["init_args"]["annotation_root"], mixed[1]["init_args"]["dataset"]["init_args"]["annotation_dir"]
    with pytest.raises(InputError, match=r"data\.init_args\.train\.init_args\.datasets\[1\]\.init_args\.dataset\."
                                         r"init_args\.annotation_dir \(Co3dScenes\) is not set: give the folder with "
                                         r"--data\.annotation_root DIR"):
        fill_data_roots(data)


# -- the datasets' own side ---------------------------------------------------------------------------------------
def test_a_dataset_built_without_its_folder_names_the_flag():
    from vggt_ft.data import PointOdysseyScenes
    from vggt_ft.data.co3d import Co3dScenes

    with pytest.raises(InputError, match=r"Co3dScenes: co3d_dir is not set: give the folder with --data\.root DIR"):
        Co3dScenes()
    with pytest.raises(InputError, match=r"annotation_dir is not set: give the folder with --data\.annotation_root"):
        Co3dScenes("/data/co3d")
    with pytest.raises(InputError, match=r"PointOdysseyScenes: root is not set"):
        PointOdysseyScenes()


def test_colmap_root_is_a_scene_or_a_folder_of_them(tmp_path):
    from test_colmap import S, _write_scene
    from vggt_ft.data import SceneConfig, render_scene
    from vggt_ft.data.colmap import ColmapScenes

    scene = render_scene(SceneConfig(num_frames=S, height=28, width=28, num_tracks=0, seed=5))
    for name in ("b", "a"):
        _write_scene(tmp_path / "scenes" / name, scene, binary=False, mvs=False)
    (tmp_path / "scenes" / "notes").mkdir()  # no sparse/: not a scene
    assert ColmapScenes(root=tmp_path / "scenes").roots == [tmp_path / "scenes" / "a", tmp_path / "scenes" / "b"]
    assert ColmapScenes(root=tmp_path / "scenes", scenes=["b"]).roots == [tmp_path / "scenes" / "b"]
    assert ColmapScenes(root=tmp_path / "scenes" / "a").roots == [tmp_path / "scenes" / "a"]
    with pytest.raises(InputError, match="not both"):
        ColmapScenes([tmp_path / "scenes" / "a"], root=tmp_path / "scenes")
    with pytest.raises(FileNotFoundError, match=r"neither a COLMAP scene"):
        ColmapScenes(root=tmp_path / "scenes" / "notes")
    with pytest.raises(FileNotFoundError, match=r"COLMAP scene folder does not exist: .*missing"):
        ColmapScenes([tmp_path / "missing"])


def test_image_folders_and_tapvid_take_a_root(tmp_path):
    from vggt_ft.data import ImageFolders
    from vggt_ft.tasks.tracking import TapVidDataset

    for scene in ("s2", "s1"):
        (tmp_path / "photos" / scene).mkdir(parents=True)
        cv2.imwrite(str(tmp_path / "photos" / scene / "0.png"), np.zeros((28, 28, 3), np.uint8))
    assert ImageFolders(root=str(tmp_path / "photos"), size=28).names == ["s1", "s2"]
    assert len(ImageFolders(root=str(tmp_path / "photos" / "s1"), size=28)) == 1  # a folder of photos: one scene
    davis = tmp_path / "tapvid" / "tapvid_davis"
    davis.mkdir(parents=True)
    video = {"video": np.zeros((2, 8, 8, 3), np.uint8), "points": np.full((1, 2, 2), 0.5, np.float32),
             "occluded": np.zeros((1, 2), bool)}
    (davis / "tapvid_davis.pkl").write_bytes(pickle.dumps({"bear": video}))
    assert TapVidDataset(root=tmp_path / "tapvid", kind="davis").path == davis / "tapvid_davis.pkl"
    with pytest.raises(FileNotFoundError, match=r"tapvid_rgb_stacking\.pkl"):
        TapVidDataset(root=tmp_path / "tapvid", kind="rgb_stacking")
