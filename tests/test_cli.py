"""The ``vggt-ft`` command line."""

from __future__ import annotations

import re
import shutil

import numpy as np
import pytest
import trimesh
from plyfile import PlyData

from conftest import need_shared
from vggt_ft.cli import main


def _by_hand(data) -> tuple[np.ndarray, np.ndarray]:
    """World points of every pixel from the npz's depth and cameras, by hand (z-depth, pixel centres at integer
    coordinates, world = R^T (camera - t)), and the input's uint8 colours; both ``[S, H, W, 3]``."""
    depth = data["depth"][..., 0].astype(np.float64)
    S, H, W = depth.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    K, E = data["intrinsics"].astype(np.float64), data["extrinsics"].astype(np.float64)
    camera = np.stack([(u - K[:, 0, 2, None, None]) * depth / K[:, 0, 0, None, None],
                       (v - K[:, 1, 2, None, None]) * depth / K[:, 1, 1, None, None], depth], -1)
    world = np.einsum("sji,shwj->shwi", E[:, :, :3], camera - E[:, None, None, :, 3])
    colours = (data["images"].transpose(0, 2, 3, 1) * 255 + 0.5).astype(np.uint8)
    return world, colours


def _vertices(path) -> tuple[np.ndarray, np.ndarray]:
    vertex = PlyData.read(str(path))["vertex"].data
    return (np.stack([vertex["x"], vertex["y"], vertex["z"]], -1),
            np.stack([vertex["red"], vertex["green"], vertex["blue"]], -1))


def test_infer_writes_predictions_point_cloud_cameras_and_maps(tmp_path, capsys):
    out = tmp_path / "preds" / "kitchen.npz"
    assert main(["infer", str(need_shared("images", "kitchen")), "--config", "tiny", "--size", "112", "--out", str(out)]) == 0
    data = np.load(out)
    S, _, H, W = data["images"].shape
    assert S == 8 and W == 112 and H % 14 == 0
    assert data["depth"].shape == (S, H, W, 1) and data["world_points"].shape == (S, H, W, 3)
    assert data["extrinsics"].shape == (S, 3, 4) and data["intrinsics"].shape == (S, 3, 3)
    folder = out.parent
    assert {p.name for p in folder.iterdir()} == {"kitchen.npz", "kitchen.ply", "kitchen_cameras.ply", "kitchen.glb",
                                                  "kitchen"}
    assert sorted(p.name for p in (folder / "kitchen").iterdir()) == sorted(
        [f"depth_{s:04d}.png" for s in range(S)] + [f"depth_conf_{s:04d}.png" for s in range(S)])
    assert not [p for p in folder.rglob("*") if ".vggt-ft-tmp." in p.name], "temporary file left behind"

    # The cloud: pixels above the scene's median depth confidence (the default 50th percentile), unprojected with
    # the predicted cameras, in the input's colours.
    world, colours = _by_hand(data)
    conf = data["depth_conf"]
    keep = conf > np.percentile(conf, 50)
    points, ply_colours = _vertices(folder / "kitchen.ply")
    assert len(points) == keep.sum() == pytest.approx(S * H * W / 2, abs=1)
    np.testing.assert_allclose(points, world[keep], rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(ply_colours, colours[keep])
    cameras = trimesh.load(str(folder / "kitchen_cameras.ply"), process=False)
    assert cameras.vertices.shape == (5 * S, 3) and cameras.faces.shape == (6 * S, 3)
    assert len(trimesh.load(str(folder / "kitchen.glb")).geometry["points"].vertices) == keep.sum()

    captured = capsys.readouterr()
    assert "random weights" in captured.err
    # The progress bar over the VGGT pass, one tick per aggregator block and head, finished.
    done = re.findall(r"VGGT on kitchen \(8 images\).*?(\d+)/(\d+)", captured.err)
    assert done and done[-1][0] == done[-1][1], captured.err[-500:]
    assert f"vggt-ft view {out}" in captured.out


def test_infer_a_folder_of_scenes_and_the_point_map(tmp_path, capsys):
    kitchen = need_shared("images", "kitchen")
    for name, frames in (("a", ["00.jpg", "01.jpg"]), ("b", ["02.jpg", "03.jpg", "04.jpg"])):
        (tmp_path / name).mkdir()
        for frame in frames:
            shutil.copy(kitchen / frame, tmp_path / name / frame)
    out = tmp_path / "out"
    assert main(["infer", str(tmp_path / "a"), str(tmp_path / "b"), "--config", "tiny", "--size", "56", "--out",
                 str(out), "--points", "point_map", "--conf-percentile", "0", "--no-glb", "--no-maps"]) == 0
    assert {p.name for p in out.iterdir()} == {f"{n}{s}" for n in "ab" for s in (".npz", ".ply", "_cameras.ply")}
    for name, S in (("a", 2), ("b", 3)):
        data = np.load(out / f"{name}.npz")
        assert data["images"].shape[0] == S
        points, _ = _vertices(out / f"{name}.ply")
        np.testing.assert_allclose(points, data["world_points"].reshape(-1, 3), atol=1e-6)  # every pixel
    assert "scene 2/2: b" in capsys.readouterr().err


@pytest.mark.parametrize("args,needle", [
    (["IMAGE", "--out", "OUT/folder"], "every input must be a folder"),
    (["DIR", "--out", "OUT/x.ply"], "--out must be a file ending in .npz"),
    (["DIR", "--out", "OUT/x.npz", "--conf-percentile", "100"], "--conf-percentile must be in [0, 100)"),
])
def test_infer_bad_arguments_exit_2_before_the_model(args, needle, tmp_path, capsys):
    kitchen = need_shared("images", "kitchen")
    args = [a.replace("IMAGE", str(kitchen / "00.jpg")).replace("DIR", str(kitchen)).replace("OUT", str(tmp_path))
            for a in args]
    assert main(["infer", *args, "--config", "tiny", "--size", "56"]) == 2
    err = capsys.readouterr().err
    assert needle in err and "random weights" not in err  # nothing was built
    assert not list(tmp_path.iterdir())


def test_infer_bad_input_exits_nonzero_with_the_file_name(tmp_path, capsys):
    out = tmp_path / "x.npz"
    assert main(["infer", str(tmp_path / "missing.jpg"), "--config", "tiny", "--out", str(out)]) == 2
    assert "missing.jpg" in capsys.readouterr().err
    assert not out.exists()


def test_help_lists_every_command(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    for command in ("fit", "validate", "test", "predict", "infer", "view", "export", "cache"):
        assert f"    {command} " in out, f"{command} missing from vggt-ft --help:\n{out}"


@pytest.mark.parametrize("command", ["fit", "validate"])
def test_a_mistyped_option_is_one_line_first_with_the_nearest_key(command, tmp_path, capsys, monkeypatch):
    """No prefix matching (`max_step` is not `max_steps`), and the error before anything else, not after the
    usage of every option."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as info:
        main([command, "geometry", "--trainer.max_step=2"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.splitlines()[0] == (f"vggt-ft {command}: error: unrecognized arguments: --trainer.max_step=2; did you "
                                   "mean --trainer.max_steps?"), err[:2000]
    assert len(err.splitlines()) <= 3
    assert not (tmp_path / "runs").exists()
