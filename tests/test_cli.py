"""The ``vggt-ft`` command line."""

from __future__ import annotations

import numpy as np

from conftest import need_shared
from vggt_ft.cli import main


def test_infer_writes_predictions(tmp_path, capsys):
    out = tmp_path / "preds" / "kitchen.npz"
    assert main(["infer", str(need_shared("images", "kitchen")), "--config", "tiny", "--size", "112", "--out", str(out)]) == 0
    data = np.load(out)
    S, _, H, W = data["images"].shape
    assert S == 8 and W == 112 and H % 14 == 0
    assert data["depth"].shape == (S, H, W, 1) and data["world_points"].shape == (S, H, W, 3)
    assert data["extrinsics"].shape == (S, 3, 4) and data["intrinsics"].shape == (S, 3, 3)
    assert not list(out.parent.glob(".*.tmp")), "temporary file left behind"
    assert "random weights" in capsys.readouterr().err


def test_infer_bad_input_exits_nonzero_with_the_file_name(tmp_path, capsys):
    out = tmp_path / "x.npz"
    assert main(["infer", str(tmp_path / "missing.jpg"), "--config", "tiny", "--out", str(out)]) == 2
    assert "missing.jpg" in capsys.readouterr().err
    assert not out.exists()
