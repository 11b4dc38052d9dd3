"""Hostile, broken and faulty inputs, tried as a user would meet them: no code from a file ever runs, nothing
broken is used silently, every user error is one line naming the file, field or shape (exit 2, no traceback),
and no fault loses data.

Cases that could crash or run code go through a subprocess (``python -m vggt_ft.cli``); the rest call
``vggt_ft.cli.main`` in process. The unpickler's own fuzzing is ``tests/test_pickle_fuzz.py``. The rest of the
suite: ``test_hostile_files.py`` (images, dataset formats, configs, the viewer's files), ``test_hostile_outputs.py``
(prediction file names, queries files) and ``test_hostile_cache.py`` (feature cache entries, full disks).
"""

from __future__ import annotations

import csv
import os
import pickle
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import cv2
import lightning as L
import numpy as np
import pytest
import torch
import yaml
from safetensors.torch import save_file
from torch.utils.data import Dataset

from conftest import REPO
from test_recipes import fast_overrides
from vggt_ft.backbone import VGGT, VGGTBackbone
from vggt_ft.cli import main
from vggt_ft.data import SceneDataModule
from vggt_ft.images import read_rgb

PY = sys.executable
SMALL_SCENES = {"height": 28, "width": 28, "num_objects": 1, "num_tracks": 0}


class Payload:
    """Pickles as ``os.system(command)``: what a malicious checkpoint or dataset file carries."""

    def __init__(self, command: str) -> None:
        self.command = command

    def __reduce__(self):
        return os.system, (self.command,)


def cli(args: list[str], cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "offline", "PYTHONPATH": str(REPO / "tests")}
    env.pop("VGGT_FT_TRACEBACK", None)
    return subprocess.run([PY, "-m", "vggt_ft.cli", *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout)


def exit_code(argv: list[str]) -> int:
    """``main(argv)``'s status, whether it returns it or parser errors raise ``SystemExit``."""
    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)


def assert_one_line_error(err: str, *needles: str) -> None:
    assert "Traceback" not in err, f"a traceback for a user error:\n{err[-3000:]}"
    lines = [line for line in err.splitlines() if "error:" in line]
    assert lines, f"no error line in:\n{err[-2000:]}"
    text = "\n".join(lines) + "\n" + err
    for needle in needles:
        assert needle in text, f"{needle!r} not in the error:\n{err[-2000:]}"


def tiny_fit(tmp_path: Path, recipe: str, name: str, steps: int = 2) -> Path:
    run = tmp_path / name
    assert main(["fit", recipe, fast_overrides(run, steps=steps), f"--trainer.default_root_dir={run}"]) == 0
    return run / "run" / "checkpoints" / "last.ckpt"


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    root = tmp_path_factory.mktemp("ckpts")
    cwd = os.getcwd()
    os.chdir(root)
    try:
        return {"geometry": tiny_fit(root, "geometry", "geometry"), "nvs": tiny_fit(root, "nvs", "nvs")}
    finally:
        os.chdir(cwd)


# -- security ----------------------------------------------------------------------------------------------------
def test_export_never_runs_code_from_a_checkpoint(tmp_path):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": {"_class_path": "x"}, "x": Payload(f"touch {marker}")}, evil)
    result = cli(["export", str(evil), "--out", str(tmp_path / "m.safetensors")], cwd=tmp_path)
    assert result.returncode == 2, result.stderr[-2000:]
    assert not marker.exists(), "code in the checkpoint ran"
    assert_one_line_error(result.stderr, str(evil), "posix.system")
    assert not (tmp_path / "m.safetensors").exists()


@pytest.mark.parametrize("command", ["validate", "fit"])
def test_ckpt_path_never_runs_code(command, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.ckpt"
    torch.save({"state_dict": {}, "x": Payload(f"touch {marker}")}, evil)
    assert exit_code([command, "geometry", fast_overrides(tmp_path), f"--ckpt_path={evil}"]) == 2
    assert not marker.exists()
    assert_one_line_error(capsys.readouterr().err, str(evil), "posix.system")


def _kubric_folder(root: Path, annotation: bytes) -> Path:
    seq = root / "kubric" / "seq0"
    (seq / "frames").mkdir(parents=True)
    for t in range(4):
        cv2.imwrite(str(seq / "frames" / f"{t:03d}.png"), np.full((32, 32, 3), 60 * t, np.uint8))
    (seq / "seq0.npy").write_bytes(annotation)
    return root / "kubric"


def _npy_object_header() -> bytes:
    header = b"{'descr': '|O', 'fortran_order': False, 'shape': (), }"
    header += b" " * (63 - len(header) - 10) + b"\n"
    return b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header


@pytest.mark.parametrize("payload", ["inst", "os.system"])
def test_a_hostile_kubric_annotation_is_refused_in_training(payload, tmp_path):
    marker = tmp_path / "pwned"
    if payload == "inst":
        # INST calls numpy.ndarray((), dtype('O'), b'AAAAAAAA') without REDUCE: numpy would read a PyObject* from
        # the file (a segfault before INST and OBJ went through the same check as REDUCE).
        body = b"(" + b"(t" + b"cnumpy\ndtype\n(VO8\nI00\nI01\ntR" + b"C\x08AAAAAAAA" + b"inumpy\nndarray\n."
    else:
        body = pickle.dumps(Payload(f"touch {marker}"), protocol=2)
    root = _kubric_folder(tmp_path, _npy_object_header() + body)
    script = (f"from vggt_ft.tasks.tracking import KubricMovifDataset\n"
              f"ds = KubricMovifDataset({str(root)!r}, seq_len=4, traj_per_sample=4, crop_size=(28, 28))\n"
              f"ds[0]\n")
    result = subprocess.run([PY, "-c", script], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert result.returncode != -signal.SIGSEGV and result.returncode > 0, (result.returncode, result.stderr[-2000:])
    assert not marker.exists()
    last = result.stderr.strip().splitlines()[-1]
    assert "seq0.npy" in last, last
    if payload == "os.system":
        assert "posix.system" in last and "forbidden global" in last, last


# -- data integrity -----------------------------------------------------------------------------------------------
def _truncated_jpeg(path: Path) -> Path:
    image = (np.random.default_rng(0).random((96, 128, 3)) * 255).astype(np.uint8)
    ok, data = cv2.imencode(".jpg", image)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data.tobytes()[: int(len(data) * 0.45)])
    return path


def test_infer_refuses_a_truncated_jpeg(tmp_path, capsys):
    folder = tmp_path / "photos"
    good = (np.random.default_rng(1).random((96, 128, 3)) * 255).astype(np.uint8)
    folder.mkdir()
    cv2.imwrite(str(folder / "a.jpg"), good)
    bad = _truncated_jpeg(folder / "b.jpg")
    assert main(["infer", str(folder), "--config", "tiny", "--size", "56", "--out", str(tmp_path / "p.npz")]) == 2
    assert_one_line_error(capsys.readouterr().err, str(bad), "truncated JPEG")
    assert not (tmp_path / "p.npz").exists()


class _PhotoScenes(Dataset):
    """Scenes read from image files: sample 1 is a truncated JPEG."""

    takes_frame_count = False

    def __init__(self, files: list[Path]) -> None:
        self.files = files

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, index: int) -> dict:
        image = torch.from_numpy(read_rgb(self.files[index])).permute(2, 0, 1)
        return {"images": image[None].expand(2, -1, -1, -1).contiguous()}


def test_a_truncated_image_in_training_names_the_file_and_the_sample(tmp_path):
    good = tmp_path / "good.png"
    cv2.imwrite(str(good), np.zeros((28, 28, 3), np.uint8))
    bad = _truncated_jpeg(tmp_path / "bad.jpg")
    data = SceneDataModule(train=_PhotoScenes([good, bad]), frames=None, batch_size=1)
    data.trainer = None
    loader = data.train_dataloader()
    with pytest.raises(ValueError) as info:
        for _ in loader:
            pass
    message = str(info.value)
    assert "train dataset _PhotoScenes, sample 1" in message and str(bad) in message and "truncated" in message


def test_a_checkpoint_of_another_task_is_refused_before_anything_runs(checkpoints, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert exit_code(["validate", "geometry", fast_overrides(tmp_path), f"--ckpt_path={checkpoints['nvs']}"]) == 2
    assert_one_line_error(capsys.readouterr().err, str(checkpoints["nvs"]), "NVSTask", "GeometryTask")
    assert not (tmp_path / "run" / "csv").exists(), "the run started before the checkpoint was checked"


# -- clear errors, early --------------------------------------------------------------------------------------------
def _broken_safetensors(tmp_path: Path, kind: str) -> Path:
    path = tmp_path / f"{kind}.safetensors"
    good = tmp_path / "good.safetensors"
    save_file(VGGT("tiny").state_dict(), str(good))
    data = good.read_bytes()
    header_len = int.from_bytes(data[:8], "little")
    path.write_bytes({"empty": b"", "header-only": data[:8 + header_len], "truncated": data[: len(data) // 2],
                      "garbage": b"not a safetensors file at all" * 4}[kind])
    return path


SAFETENSORS_KINDS = ["empty", "header-only", "truncated", "garbage"]


@pytest.mark.parametrize("kind", SAFETENSORS_KINDS)
def test_broken_safetensors_weights_name_the_file(kind, tmp_path, capsys, monkeypatch):
    path = _broken_safetensors(tmp_path, kind)
    with pytest.raises(ValueError, match="safetensors") as info:
        VGGT.from_pretrained(path, config="tiny")
    assert str(path) in str(info.value)
    with pytest.raises(ValueError, match="safetensors"):
        VGGTBackbone("tiny", weights=str(path), verbose=False)
    images = tmp_path / "img"
    images.mkdir()
    cv2.imwrite(str(images / "a.png"), np.zeros((56, 56, 3), np.uint8))
    assert main(["infer", str(images), "--config", "tiny", "--size", "56", "--weights", str(path),
                 "--out", str(tmp_path / "p.npz")]) == 2
    assert_one_line_error(capsys.readouterr().err, str(path))
    monkeypatch.chdir(tmp_path)
    assert exit_code(["fit", "geometry", fast_overrides(tmp_path),
                      f"--model.init_args.backbone.init_args.weights={path}"]) == 2
    err = capsys.readouterr().err
    assert_one_line_error(err, str(path), "safetensors")
    assert "model:" not in err, "the whole parsed config was dumped"


def _broken_checkpoint(good: Path, tmp_path: Path, kind: str) -> Path:
    path = tmp_path / f"{kind}.ckpt"
    if kind == "missing":
        return path
    if kind in ("empty", "truncated", "garbage"):
        data = good.read_bytes()
        path.write_bytes({"empty": b"", "truncated": data[: len(data) // 2], "garbage": os.urandom(4096)}[kind])
        return path
    ckpt = torch.load(good, weights_only=True)
    sd = ckpt["state_dict"]
    key = next(k for k in sd if k.endswith("weight") and sd[k].ndim == 2)
    if kind == "wrong-shape":
        sd[key] = torch.zeros(sd[key].shape[0] + 1, sd[key].shape[1])
    elif kind == "extra-key":
        sd["backbone.model.no_such_layer.weight"] = torch.zeros(2)
    elif kind == "missing-key":
        del sd[key]
    elif kind == "not-lightning":
        ckpt = {"weights": torch.zeros(2)}
    torch.save(ckpt, path)
    return path


CHECKPOINT_KINDS = ["missing", "empty", "truncated", "garbage", "wrong-shape", "extra-key", "missing-key",
                    "not-lightning"]


@pytest.mark.parametrize("kind", CHECKPOINT_KINDS)
def test_a_broken_ckpt_path_is_one_line_naming_the_file(kind, checkpoints, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = _broken_checkpoint(checkpoints["geometry"], tmp_path, kind)
    assert exit_code(["validate", "geometry", fast_overrides(tmp_path), f"--ckpt_path={path}"]) == 2
    needles = {"wrong-shape": "wrong shapes", "extra-key": "unexpected keys", "missing-key": "missing keys",
               "missing": "not found"}
    assert_one_line_error(capsys.readouterr().err, str(path), *[needles[kind]] if kind in needles else [])


@pytest.mark.parametrize("kind", ["missing", "truncated", "wrong-shape"])
def test_export_of_a_broken_checkpoint_is_one_line(kind, checkpoints, tmp_path, capsys):
    path = _broken_checkpoint(checkpoints["geometry"], tmp_path, kind)
    assert main(["export", str(path), "--out", str(tmp_path / "m.safetensors")]) == 2
    assert_one_line_error(capsys.readouterr().err, str(path))


@pytest.mark.parametrize("recipe,flag,needle", [
    ("geometry", "--data.init_args.batch_size=0", "batch_size"),
    ("geometry", "--data.init_args.batch_size=-1", "batch_size"),
    ("geometry", "--trainer.max_steps=-5", "max_steps"),
    ("geometry", "--trainer.val_check_interval=0", "val_check_interval"),
    ("geometry", "--data.init_args.max_images=1", "max_images"),
    ("geometry", "--data.init_args.frames=[5,2]", "frames"),
    ("nvs", "--data.init_args.frames=[2,4]", "frames: null"),
])
def test_bad_numbers_fail_before_anything_is_built(recipe, flag, needle, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert exit_code(["fit", recipe, fast_overrides(tmp_path), flag]) == 2
    captured = capsys.readouterr()
    assert_one_line_error(captured.err, needle)
    assert "vggt-ft backbone:" not in captured.out, "the model was built before the check"
    assert not (tmp_path / "run" / "csv").exists(), "logging started before the check"


def test_trainer_checks_accept_what_lightning_accepts():
    from vggt_ft.lightning_cli import check_trainer

    for interval in (0.5, 1.0, "00:00:10:00", {"minutes": 5}, 3):
        trainer = {"max_steps": 10, "val_check_interval": interval, "check_val_every_n_epoch": None,
                   "log_every_n_steps": 0}
        check_trainer(trainer)
        if isinstance(interval, float):
            assert trainer["check_val_every_n_epoch"] == 1, "a fraction of an epoch needs epochs to count in"
        else:
            assert trainer["check_val_every_n_epoch"] is None


def test_output_folders_derive_from_the_run_folder_for_a_single_logger_too(tmp_path):
    from vggt_ft.lightning_cli import derive_output_dirs

    trainer = {"default_root_dir": "~/runs/x",
               "logger": {"class_path": "vggt_ft.loggers.CSVLogger", "init_args": {"save_dir": None}},
               "callbacks": [{"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                              "init_args": {"dirpath": None}}]}
    derive_output_dirs(trainer)
    home = os.path.expanduser("~")
    assert trainer["logger"]["init_args"]["save_dir"] == f"{home}/runs/x"
    assert trainer["callbacks"][0]["init_args"]["dirpath"] == f"{home}/runs/x/checkpoints"
    remote = {"default_root_dir": "s3://bucket/run", "callbacks": [{"init_args": {"dirpath": None}}]}
    derive_output_dirs(remote)
    assert remote["callbacks"][0]["init_args"]["dirpath"] == "s3://bucket/run/checkpoints"


def test_stale_temporaries_of_other_hosts_and_live_writers_are_kept(tmp_path):
    from vggt_ft.io import _HOST, _TMP_TAG, remove_stale_temporaries

    dead = subprocess.run([PY, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    names = {"dead": f".last.ckpt.{_HOST}.{int(dead.stdout)}{_TMP_TAG}a.tmp",
             "mine": f".last.ckpt.{_HOST}.{os.getpid()}{_TMP_TAG}b.tmp",
             "live": f".last.ckpt.{_HOST}.{os.getppid()}{_TMP_TAG}c.tmp",
             "other-host": f".last.ckpt.otherhost.{int(dead.stdout)}{_TMP_TAG}d.tmp",
             "not-ours": ".last.ckpt.tmp"}
    for name in names.values():
        (tmp_path / name).write_bytes(b"")
    # A killed sharded checkpoint save's staging folder (vggt_ft.sharding): removed when stale and of plain files.
    folders = {"dead-staging": f".last.ckpt.{_HOST}.{int(dead.stdout)}{_TMP_TAG}e",
               "live-staging": f".last.ckpt.{_HOST}.{os.getppid()}{_TMP_TAG}f",
               "dead-with-subfolder": f".last.ckpt.{_HOST}.{int(dead.stdout)}{_TMP_TAG}g"}
    for name in folders.values():
        (tmp_path / name).mkdir()
        (tmp_path / name / "rank-00000-of-00002.safetensors").write_bytes(b"x")
    (tmp_path / folders["dead-with-subfolder"] / "keep").mkdir()
    removed = {p.name for p in remove_stale_temporaries(tmp_path)}
    assert removed == {names["dead"], names["mine"], folders["dead-staging"]}
    assert (tmp_path / folders["live-staging"]).is_dir() and (tmp_path / folders["dead-with-subfolder"]).is_dir()


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_infer_on_a_missing_device_fails_before_loading(tmp_path, capsys):
    assert main(["infer", str(tmp_path), "--config", "tiny", "--device", "cuda", "--out", str(tmp_path / "p.npz")]) == 2
    assert_one_line_error(capsys.readouterr().err, "CUDA is not available")


@pytest.mark.parametrize("where", ["default_root_dir", "checkpoint_dirpath"])
def test_a_blocked_output_folder_fails_before_training(where, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    blocker = tmp_path / "blocker"
    blocker.write_text("a file where the run folder should be")
    overrides = fast_overrides(tmp_path)
    if where == "default_root_dir":
        flags = [f"--trainer.default_root_dir={blocker / 'run'}"]
    else:
        config = yaml.safe_load(Path(overrides).read_text())
        config["trainer"]["callbacks"][0]["init_args"]["dirpath"] = str(blocker / "checkpoints")
        Path(overrides).write_text(yaml.safe_dump(config))
        flags = []
    assert exit_code(["fit", "geometry", overrides, *flags]) == 2
    assert_one_line_error(capsys.readouterr().err, str(blocker), "not a folder")
    assert not (tmp_path / "run" / "csv").exists()


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders: the case needs a normal user")
def test_a_read_only_output_folder_fails_before_training(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o555)
    assert exit_code(["fit", "geometry", fast_overrides(tmp_path), f"--trainer.default_root_dir={locked / 'run'}"]) == 2
    assert_one_line_error(capsys.readouterr().err, str(locked), "not writable")


def test_infer_checks_its_output_before_running_the_model(tmp_path, capsys):
    blocker = tmp_path / "blocker"
    blocker.write_text("x")
    assert main(["infer", str(tmp_path), "--config", "tiny", "--out", str(blocker / "p.npz")]) == 2
    err = capsys.readouterr().err
    assert_one_line_error(err, str(blocker))
    assert "random weights" not in err, "the model was built before the output was checked"


def test_a_yaml_syntax_error_names_the_file_and_line(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("trainer:\n  max_steps: 3\n  callbacks: [oops\n")
    assert main(["fit", "geometry", str(bad)]) == 2
    assert_one_line_error(capsys.readouterr().err, f"{bad}:", "YAML syntax error")
    assert main(["fit", "geometry", "--config", str(bad)]) == 2
    assert_one_line_error(capsys.readouterr().err, f"{bad}:")


def test_config_flags_resolve_like_positional_recipes(tmp_path, monkeypatch):
    from vggt_ft.cli import RECIPES_DIR, expand_recipes

    monkeypatch.chdir(tmp_path)  # no recipes/ here: found in the installed package
    argv = expand_recipes(["fit", "--config", "recipes/nvs.yaml", "--config={trainer: {max_steps: 3}}"])
    assert argv == ["fit", "--config", str(RECIPES_DIR / "nvs.yaml"), "--config={trainer: {max_steps: 3}}"]
    with pytest.raises(FileNotFoundError, match="missing.yaml"):
        expand_recipes(["fit", "--config", "missing.yaml"])


# -- faults ----------------------------------------------------------------------------------------------------------
KILLER = '''
import os, signal, sys
import lightning as L
import torch
from vggt_ft.cli import main

class KillAt(L.Callback):
    """kill -9 once the optimiser has taken `step` steps (after that step's checkpoint, if any)."""
    def __init__(self, step: int, during_save: bool = False) -> None:
        self.step, self.during_save = step, during_save
    def on_train_batch_end(self, trainer, *args) -> None:
        if trainer.global_step == self.step and not self.during_save:
            os.kill(os.getpid(), signal.SIGKILL)
    def on_save_checkpoint(self, trainer, module, checkpoint) -> None:
        if trainer.global_step == self.step and self.during_save:
            real = torch.save
            def half_then_die(obj, f, *a, **k):
                f.write(b"PK partial")
                f.flush()
                os.kill(os.getpid(), signal.SIGKILL)
            torch.save = half_then_die

sys.exit(main(sys.argv[1:]))
'''


def _fault_run(tmp_path: Path, name: str, kill: dict | None = None, resume: bool = False, steps: int = 10):
    run = tmp_path / name
    callbacks = [{"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                  "init_args": {"dirpath": str(run / "checkpoints"), "save_last": True, "every_n_train_steps": 4,
                                "save_top_k": 0}}]
    if kill is not None:
        callbacks.insert(0, {"class_path": "__main__.KillAt", "init_args": kill})
    data = {"class_path": "vggt_ft.data.SceneDataModule", "init_args": {
        "train": {"class_path": "vggt_ft.data.SyntheticScenes", "init_args": {"num_scenes": 6,
                                                                               "cfg_template": SMALL_SCENES}},
        "frames": [2, 3], "max_images": 4}}  # 4 batches an epoch: checkpoints at steps 4 and 8 end an epoch
    overrides = fast_overrides(run, steps=steps, extra={"trainer.limit_val_batches": 0, "trainer.callbacks": callbacks,
                                                        "data": data, "trainer.val_check_interval": None})
    script = tmp_path / "killer.py"
    script.write_text(KILLER)
    argv = ["fit", "geometry", overrides, f"--trainer.default_root_dir={run}"]
    if resume:
        argv.append(f"--ckpt_path={run / 'checkpoints' / 'last.ckpt'}")
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONPATH": str(REPO / "tests")}
    result = subprocess.run([PY, str(script), *argv], cwd=tmp_path, env=env, capture_output=True, text=True,
                            timeout=300)
    return result, run


def test_kill_9_at_an_epoch_end_resumes_with_the_right_epoch(tmp_path):
    straight, run_a = _fault_run(tmp_path, "straight")
    assert straight.returncode == 0, straight.stderr[-2000:]
    killed, run_b = _fault_run(tmp_path, "killed", kill={"step": 5})
    assert killed.returncode == -signal.SIGKILL
    at_kill = torch.load(run_b / "checkpoints" / "last.ckpt", weights_only=True)
    assert at_kill["global_step"] == 4 and at_kill["loops"]["fit_loop"]["epoch_loop.batch_progress"]["is_last_batch"]
    resumed, _ = _fault_run(tmp_path, "killed", resume=True)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    a = torch.load(run_a / "checkpoints" / "last.ckpt", weights_only=True)
    b = torch.load(run_b / "checkpoints" / "last.ckpt", weights_only=True)
    assert a["global_step"] == b["global_step"] == 8
    assert a["epoch"] == b["epoch"] == 1
    for key, value in a["state_dict"].items():
        assert torch.equal(value, b["state_dict"][key]), key

    def epochs(run: Path) -> dict[int, str]:
        rows = [r for f in sorted(run.glob("run/csv/version_*/metrics.csv")) for r in csv.DictReader(f.open())]
        return {int(r["step"]): r["epoch"] for r in rows if r.get("epoch")}

    assert epochs(run_a) == epochs(run_b), "the resumed run logs other epochs than the straight one"


def test_kill_9_during_a_checkpoint_write_loses_nothing_and_leaves_nothing(tmp_path):
    killed, run = _fault_run(tmp_path, "run", kill={"step": 8, "during_save": True})
    assert killed.returncode == -signal.SIGKILL
    folder = run / "checkpoints"
    stale = [p for p in folder.iterdir() if p.name.startswith(".")]
    assert stale, "the kill should have left the temporary file of the interrupted write"
    assert torch.load(folder / "last.ckpt", weights_only=True)["global_step"] == 4, "the previous checkpoint was lost"
    resumed, _ = _fault_run(tmp_path, "run", resume=True)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert not [p for p in folder.iterdir() if p.name.startswith(".")], "stale temporaries were not removed"
    assert torch.load(folder / "last.ckpt", weights_only=True)["global_step"] == 8


def test_skipped_non_finite_steps_log_nan_not_an_older_value(tmp_path):
    from lightning.pytorch.loggers import CSVLogger

    from test_training import NaNLoss, small_data
    from vggt_ft.tasks.geometry import GeometryTask

    task = GeometryTask(VGGTBackbone("tiny", trainable="full", verbose=False), loss=NaNLoss({1, 2}))
    logger = CSVLogger(tmp_path, name="csv")
    L.Trainer(max_steps=4, limit_val_batches=0, logger=logger, log_every_n_steps=1, enable_checkpointing=False,
              enable_progress_bar=False, enable_model_summary=False, accelerator="cpu",
              default_root_dir=tmp_path).fit(task, datamodule=small_data())
    rows = list(csv.DictReader(open(Path(logger.log_dir) / "metrics.csv")))
    losses = [r["train/loss"] for r in rows if r.get("train/loss")]
    assert len(losses) >= 4, rows
    finite = [float(v) for v in losses if np.isfinite(float(v))]
    assert len(finite) == len(losses) - 2 and len(set(finite)) == len(finite), f"a finite value repeated: {losses}"
    assert any(r.get("train/nonfinite_steps") == "2.0" for r in rows)


# -- a checkpoint carries values, never authority ------------------------------------------------------------------
def _tampered(good: Path, path: Path, edit) -> Path:
    ckpt = torch.load(good, weights_only=True)
    edit(ckpt)
    torch.save(ckpt, path)
    return path


@pytest.mark.parametrize("form", ["dotdot", "symlink", "remote"])
def test_resume_never_removes_anything_outside_the_run_folder(form, tmp_path, capsys, monkeypatch):
    """A restored ModelCheckpoint state names a path outside its folder: Lightning would remove it (recursively)
    at the next save, checking only the path's text (and a remote one without any check)."""
    import fsspec

    monkeypatch.chdir(tmp_path)
    good = tiny_fit(tmp_path, "geometry", "first")
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "data.txt").write_text("precious")
    remote = fsspec.filesystem("memory")
    remote.pipe(f"/victim-{os.getpid()}/data.txt", b"precious")  # this process's in-memory filesystem
    run = tmp_path / "second"
    checkpoints = run / "run" / "checkpoints"
    checkpoints.mkdir(parents=True)
    target = {"dotdot": f"{checkpoints}/../../../victim", "remote": f"memory:///victim-{os.getpid()}",
              "symlink": str(checkpoints / "link.ckpt")}[form]
    if form == "symlink":
        (checkpoints / "link.ckpt").symlink_to(victim, target_is_directory=victim.is_dir())

    def edit(ckpt):
        for state in ckpt["callbacks"].values():
            state.pop("dirpath", None)
            state.update(last_model_path=target, kth_best_model_path=target, best_model_path=target,
                         best_k_models={target: torch.tensor(0.0)})

    evil = _tampered(good, tmp_path / "evil.ckpt", edit)
    with pytest.warns(UserWarning, match="victim|link.ckpt"):
        assert main(["fit", "geometry", fast_overrides(run, steps=4), f"--ckpt_path={evil}"]) == 0
    assert (victim / "data.txt").read_text() == "precious"
    assert remote.cat(f"/victim-{os.getpid()}/data.txt") == b"precious"
    assert (checkpoints / "last.ckpt").is_file(), "the resumed run saved no checkpoint (the case tested nothing)"


CODE_CASES = {
    # where the checkpoint names the class -> the module it names
    "task-record": ("vggt_ft_task.class", "payload.GeometryTask"),
    "class-path": ("hyper_parameters._class_path", "payload.GeometryTask"),
    "nested-class-path": ("hyper_parameters.backbone.class_path", "payload.VGGTBackbone"),
    "installed-module": ("hyper_parameters._class_path", "this.GeometryTask"),  # `import this` prints a poem
    "nested-installed-module": ("hyper_parameters.loss.class_path", "this.GeometryLoss"),
    "instantiator": ("hyper_parameters._instantiator", "payload.instantiate"),
}


@pytest.mark.parametrize("command", ["export", "validate"])
@pytest.mark.parametrize("case", sorted(CODE_CASES))
def test_a_checkpoint_never_chooses_a_module_to_import(case, command, checkpoints, tmp_path):
    where, class_path = CODE_CASES[case]
    marker = tmp_path / "pwned"
    (tmp_path / "payload.py").write_text(f"import pathlib\npathlib.Path({str(marker)!r}).write_text('ran')\n"
                                         "from vggt_ft.tasks.geometry import GeometryTask, GeometryLoss\n"
                                         "from vggt_ft.backbone import VGGTBackbone\n")

    def edit(ckpt):
        *parents, leaf = where.split(".")
        node = ckpt
        for key in parents:
            node = node[key]
        node[leaf] = class_path

    evil = _tampered(checkpoints["geometry"], tmp_path / "evil.ckpt", edit)
    args = (["export", str(evil), "--out", str(tmp_path / "m.safetensors")] if command == "export" else
            ["validate", "geometry", fast_overrides(tmp_path), f"--ckpt_path={evil}"])
    result = cli(args, cwd=tmp_path)  # the checkpoint's folder is the working directory: payload.py is importable
    assert not marker.exists(), f"the checkpoint's {class_path} was imported"
    assert "Beautiful is better than ugly" not in result.stdout, "the checkpoint's `this` module was imported"
    if case == "task-record":
        # Only our record names the payload; the kept config names the real task, so the short name matches.
        assert result.returncode == 0, result.stderr[-2000:]
        return
    assert result.returncode == 2, result.stderr[-2000:]
    assert_one_line_error(result.stderr, str(evil), class_path.split(".")[0], "never chooses code")


# The shapes jsonargparse accepts for a class argument: each must lose its machine's paths alike.
BACKBONE_SHAPES = {
    "class-path": lambda b: b,
    "short-class-name": lambda b: {**b, "class_path": "VGGTBackbone"},
    "no-class-path": lambda b: {"init_args": b["init_args"]},
    "flat": lambda b: dict(b["init_args"]),
    "dict-kwargs": lambda b: {"class_path": b["class_path"], "init_args": {k: v for k, v in b["init_args"].items()
                                                                          if k != "cache"},
                              "dict_kwargs": {"cache": b["init_args"]["cache"]}},
}


@pytest.mark.parametrize("command", ["validate", "export"])
@pytest.mark.parametrize("shape", sorted(BACKBONE_SHAPES))
def test_a_checkpoint_never_chooses_folders_or_weights_files(shape, command, checkpoints, tmp_path, capsys,
                                                             monkeypatch):
    """Its backbone's cache folder and weights file are the training machine's: the command's are used."""
    monkeypatch.chdir(tmp_path)
    elsewhere = tmp_path / "their-machine" / "cache"

    def edit(ckpt):
        backbone = ckpt["hyper_parameters"]["backbone"]
        backbone["init_args"].update(trainable="frozen", cache={"dir": str(elsewhere)})
        if command == "validate":  # export reads a recorded weights file (only if it exists: this one does not)
            backbone["init_args"]["weights"] = str(tmp_path / "their-machine" / "model.safetensors")
        ckpt["hyper_parameters"]["backbone"] = BACKBONE_SHAPES[shape](backbone)

    evil = _tampered(checkpoints["geometry"], tmp_path / "moved.ckpt", edit)
    args = (["validate", "geometry", fast_overrides(tmp_path), f"--ckpt_path={evil}"] if command == "validate" else
            ["export", str(evil), "--out", str(tmp_path / "m.safetensors")])
    assert exit_code(args) == 0, capsys.readouterr().err[-2000:]
    assert not (tmp_path / "their-machine").exists(), "the checkpoint's cache folder was created"


def test_export_needs_weights_a_checkpoint_names_but_this_machine_lacks(frozen_checkpoint, tmp_path, capsys):
    """A checkpoint never makes export fetch anything: weights it names that are not here must be given."""
    ckpt, weights = frozen_checkpoint

    def edit(c):
        c["hyper_parameters"]["backbone"]["init_args"]["weights"] = "someone/VGGT-private"

    moved = _tampered(ckpt, tmp_path / "moved.ckpt", edit)
    assert main(["export", str(moved), "--out", str(tmp_path / "a.safetensors")]) == 2
    assert_one_line_error(capsys.readouterr().err, str(moved), "someone/VGGT-private", "--weights")
    assert main(["export", str(moved), "--out", str(tmp_path / "a.safetensors"), "--weights", str(weights)]) == 0


@pytest.mark.parametrize("which", ["nvs", "frozen"])
def test_export_in_a_fresh_process_builds_the_task(which, checkpoints, frozen_checkpoint, tmp_path):
    """Building the task may import what its own code needs (safetensors for a weights file, torchvision for LPIPS)
    after the checkpoint's values were read with imports refused: in a fresh process nothing is preloaded."""
    ckpt = checkpoints["nvs"] if which == "nvs" else frozen_checkpoint[0]
    result = cli(["export", str(ckpt), "--out", str(tmp_path / "m.safetensors")], cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-2000:]
    assert (tmp_path / "m.safetensors").stat().st_size > 1000


def test_a_checkpoint_with_an_argument_this_version_lacks_is_one_line(checkpoints, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)

    def edit(ckpt):
        ckpt["hyper_parameters"]["backbone"]["init_args"]["from_the_future"] = 1

    evil = _tampered(checkpoints["geometry"], tmp_path / "future.ckpt", edit)
    assert exit_code(["validate", "geometry", fast_overrides(tmp_path), f"--ckpt_path={evil}"]) == 2
    assert_one_line_error(capsys.readouterr().err, str(evil), "from_the_future", "VGGTBackbone")
    assert main(["export", str(evil), "--out", str(tmp_path / "m.safetensors")]) == 2
    assert_one_line_error(capsys.readouterr().err, str(evil), "from_the_future")


def test_export_of_a_backbone_that_is_not_a_vggt_backbone_is_one_line(checkpoints, tmp_path, capsys):
    def edit(ckpt):
        ckpt["hyper_parameters"]["backbone"] = {"class_path": "torch.nn.Linear",
                                                "init_args": {"in_features": 2, "out_features": 2}}

    evil = _tampered(checkpoints["geometry"], tmp_path / "linear.ckpt", edit)
    assert main(["export", str(evil), "--out", str(tmp_path / "m.safetensors")]) == 2
    assert_one_line_error(capsys.readouterr().err, str(evil), "backbone")
    assert not (tmp_path / "m.safetensors").exists()


# -- outputs never clobber inputs ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def frozen_checkpoint(tmp_path_factory):
    """A checkpoint of a frozen backbone trained from a weights file ``model.safetensors`` beside it (slim: the
    frozen tensors stay in that file)."""
    root = tmp_path_factory.mktemp("frozen")
    weights = root / "model.safetensors"
    torch.manual_seed(0)
    save_file(VGGT("tiny").state_dict(), str(weights))
    cwd = os.getcwd()
    os.chdir(root)
    try:
        run = root / "fit"
        assert main(["fit", "geometry", fast_overrides(run), f"--model.init_args.backbone.init_args.weights={weights}",
                     "--model.init_args.backbone.init_args.trainable=frozen"]) == 0
    finally:
        os.chdir(cwd)
    ckpt = run / "run" / "checkpoints" / "last.ckpt"
    assert "vggt_ft_slim" in torch.load(ckpt, weights_only=True), "not a slim checkpoint: the case tests nothing"
    return ckpt, weights


@pytest.mark.parametrize("overwrite", [False, True])
def test_export_never_writes_over_its_inputs(overwrite, frozen_checkpoint, capsys, monkeypatch):
    ckpt, weights = frozen_checkpoint
    monkeypatch.chdir(weights.parent)
    before = weights.read_bytes()
    # The README's own command, run in the folder of the weights the checkpoint was trained from.
    assert main(["export", str(ckpt), "--out", "model.safetensors", *(["--overwrite"] if overwrite else [])]) == 2
    assert_one_line_error(capsys.readouterr().err, "model.safetensors", "input")
    assert weights.read_bytes() == before


def test_export_overwrites_an_existing_file_only_when_told(frozen_checkpoint, tmp_path, capsys):
    ckpt, _ = frozen_checkpoint
    out = tmp_path / "vggt.safetensors"
    out.write_bytes(b"someone's file")
    assert main(["export", str(ckpt), "--out", str(out)]) == 2
    assert_one_line_error(capsys.readouterr().err, str(out), "--overwrite")
    assert out.read_bytes() == b"someone's file"
    assert main(["export", str(ckpt), "--out", str(out), "--overwrite"]) == 0
    assert out.stat().st_size > 1000


INFER_LAYOUTS = {  # inputs, --out
    "npz-beside-its-folder": (["ph"], "ph.npz"),
    "folder-holding-the-inputs": (["scenes/a", "scenes/b"], "scenes"),
    "files-named-like-their-folder": (["ph/0.png", "ph/1.png"], "ph.npz"),
}


@pytest.mark.parametrize("layout", sorted(INFER_LAYOUTS))
def test_infer_never_writes_into_an_input_folder(layout, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    inputs, out = INFER_LAYOUTS[layout]
    folders = sorted({str(Path(p).parent) if p.endswith(".png") else p for p in inputs})
    for folder in folders:
        (tmp_path / folder).mkdir(parents=True)
        for i in range(2):
            cv2.imwrite(str(tmp_path / folder / f"{i}.png"), np.full((28, 28, 3), 40 * i, np.uint8))
    assert main(["infer", *inputs, "--out", out, "--config", "tiny", "--size", "28"]) == 2
    err = capsys.readouterr().err
    assert_one_line_error(err, str((tmp_path / folders[0]).resolve()))
    assert "random weights" not in err, "the model was built before the outputs were checked"
    for folder in folders:
        assert sorted(p.name for p in (tmp_path / folder).iterdir()) == ["0.png", "1.png"]


# -- what a recipe file may cost to read ---------------------------------------------------------------------------
def _billion_laughs() -> str:
    lines = ['a: &a ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for i in range(8):
        prev, name = chr(97 + i), chr(98 + i)
        lines.append(f"{name}: &{name} [{', '.join(['*' + prev] * 9)}]")
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("kind", ["billion-laughs", "self-alias", "oversized", "deeply-nested"])
@pytest.mark.parametrize("how", ["positional", "--config"])
def test_a_hostile_recipe_file_is_refused_naming_it(kind, how, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = tmp_path / f"{kind}.yaml"
    path.write_text({"billion-laughs": _billion_laughs(), "self-alias": "trainer: &t {callbacks: [*t]}\n",
                     "oversized": "trainer:\n  callbacks:\n" + "    - {class_path: x}\n" * 60_000,
                     "deeply-nested": "trainer: " + "[" * 100_000 + "]" * 100_000 + "\n"}[kind])
    args = ["fit", "geometry", str(path)] if how == "positional" else ["fit", "geometry", "--config", str(path)]
    assert exit_code(args) == 2
    assert_one_line_error(capsys.readouterr().err, str(path))


# -- what a model predicts ------------------------------------------------------------------------------------------
def test_infer_with_nan_weights_is_one_line_and_writes_nothing(tmp_path, capsys):
    weights = tmp_path / "nan.safetensors"
    save_file({k: torch.full_like(v, float("nan")) if v.is_floating_point() else v
               for k, v in VGGT("tiny").state_dict().items()}, str(weights))
    images = tmp_path / "photos"
    images.mkdir()
    for i in range(2):
        cv2.imwrite(str(images / f"{i}.png"), np.full((28, 28, 3), 90 * i, np.uint8))
    out = tmp_path / "out"
    assert main(["infer", str(images), "--config", "tiny", "--size", "28", "--weights", str(weights),
                 "--out", str(out / "o.npz")]) == 2
    assert_one_line_error(capsys.readouterr().err, "non-finite", "pose_enc", str(weights))
    assert not out.exists() or not any(out.iterdir()), "files were written before the outputs were checked"


def test_infer_max_image_pixels_raises_and_lowers_the_limit(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("VGGT_FT_MAX_IMAGE_PIXELS", "100000000")  # restored after: the flag sets it
    images = tmp_path / "photos"
    images.mkdir()
    cv2.imwrite(str(images / "a.png"), np.zeros((28, 28, 3), np.uint8))
    args = ["infer", str(images), "--config", "tiny", "--size", "28", "--out", str(tmp_path / "o.npz"),
            "--no-ply", "--no-glb", "--no-cameras", "--no-maps"]
    assert main([*args, "--max-image-pixels", str(28 * 28 - 1)]) == 2
    assert_one_line_error(capsys.readouterr().err, "a.png", "28x28", "--max-image-pixels")
    assert main([*args, "--max-image-pixels", str(28 * 28)]) == 0


@pytest.mark.parametrize("names", [("x/cam", "y/cam"), ("x/Cam", "y/cam"), ("x/a", "y/a_cameras")])
def test_infer_refuses_scenes_that_would_share_files(names, tmp_path, capsys):
    for folder in names:
        (tmp_path / folder).mkdir(parents=True)
        cv2.imwrite(str(tmp_path / folder / "0.png"), np.zeros((28, 28, 3), np.uint8))
    out = tmp_path / "out"
    assert main(["infer", *(str(tmp_path / n) for n in names), "--out", str(out), "--config", "tiny",
                 "--size", "28"]) == 2
    assert_one_line_error(capsys.readouterr().err, "would write the same files")
    assert not out.exists()


def test_fit_into_a_folder_of_an_earlier_run_is_refused_unless_resumed_or_told(tmp_path, capsys, monkeypatch):
    """A second `fit` into one run folder would write last-v1.ckpt beside the first run's last.ckpt (and every
    `--ckpt_path <run>/checkpoints/last.ckpt` would load the first run)."""
    monkeypatch.chdir(tmp_path)
    fast = fast_overrides(tmp_path)
    assert main(["fit", "geometry", fast]) == 0
    last = tmp_path / "run" / "checkpoints" / "last.ckpt"
    first, files = last.read_bytes(), sorted(p.name for p in last.parent.iterdir())
    capsys.readouterr()
    assert main(["fit", "geometry", fast]) == 2
    assert_one_line_error(capsys.readouterr().err, str(last.parent), "--ckpt_path last", "--overwrite")
    assert last.read_bytes() == first and sorted(p.name for p in last.parent.iterdir()) == files
    assert main(["fit", "geometry", fast, "--trainer.max_steps=4", "--ckpt_path", "last"]) == 0  # resuming
    assert torch.load(last, weights_only=True)["global_step"] == 4
    assert main(["fit", "geometry", fast, "--overwrite"]) == 0  # starting over
    assert torch.load(last, weights_only=True)["global_step"] == 2
    assert not list(last.parent.glob("last-v*.ckpt"))
    # --overwrite removes checkpoints only: a folder of that name is removed if it is a sharded checkpoint of its
    # own files (FSDP2Strategy(sharded_checkpoints=True) writes those), refused in one line if it holds anything else.
    sharded = last.parent / "epoch=9-step=9.ckpt"
    sharded.mkdir()
    (sharded / "meta.ckpt").write_bytes(b"")
    (sharded / "rank-00000-of-00001.safetensors").write_bytes(b"")
    assert main(["fit", "geometry", fast, "--overwrite"]) == 0
    assert not sharded.exists()
    mine = last.parent / "mine.ckpt"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    capsys.readouterr()
    assert main(["fit", "geometry", fast, "--overwrite"]) == 2
    assert_one_line_error(capsys.readouterr().err, str(mine), "checkpoints only")
    assert (mine / "notes.txt").read_text() == "mine" and last.is_file()


def test_resuming_a_moved_run_folder_replaces_its_own_checkpoints(tmp_path, capsys, monkeypatch):
    """A run folder moved (or copied) elsewhere and resumed there: its ModelCheckpoint state names the old folder, so
    Lightning would restore none of it and write last-v1.ckpt beside the moved last.ckpt (and a second best-*.ckpt);
    the state is renamed into the new folder instead (checkpoint_trust.rebase_moved_folder)."""
    monkeypatch.chdir(tmp_path)
    assert main(["fit", "geometry", fast_overrides(tmp_path / "old")]) == 0
    shutil.move(tmp_path / "old", tmp_path / "new")
    folder = tmp_path / "new" / "run" / "checkpoints"
    before = sorted(p.name for p in folder.iterdir())
    assert main(["fit", "geometry", fast_overrides(tmp_path / "new"), "--trainer.max_steps=4", "--ckpt_path",
                 "last"]) == 0
    after = sorted(p.name for p in folder.iterdir())
    assert "last.ckpt" in after and not [n for n in after if "-v" in n], after
    assert len(after) == len(before), (before, after)  # each callback replaced its own file
    assert torch.load(folder / "last.ckpt", weights_only=True)["global_step"] == 4


def test_a_null_two_classes_deep_says_how_to_give_it(tmp_path, capsys):
    """jsonargparse passes `--data.init_args.test.init_args.resize=null` on as the string 'None' once the dataset's
    class_path is set on the command line; the error says so and the one-flag spelling works."""
    test = ["--data.init_args.test=vggt_ft.tasks.tracking.TapVidDataset",
            "--data.init_args.test.init_args.path=x.pkl"]
    assert exit_code(["fit", "tracking", *test, "--data.init_args.test.init_args.resize=null",
                      "--print_config"]) == 2
    err = capsys.readouterr().err
    assert "the string 'None'" in err and "in one flag" in err, err
    assert exit_code(["fit", "tracking", "--data.init_args.test={class_path: vggt_ft.tasks.tracking.TapVidDataset,"
                      " init_args: {path: x.pkl, resize: null}}", "--print_config"]) == 0
    printed = yaml.safe_load(capsys.readouterr().out)
    assert printed["data"]["init_args"]["test"]["init_args"]["resize"] is None
