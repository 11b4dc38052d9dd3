"""The hostile-inputs campaign: files from strangers and odd files, fed to the CLI as a user would, and each
outcome classified. It measures what ``tests/test_hostile_*.py`` specify, for any checkout (``--source``), so
the table before and after a change comes from one script.

Each case builds its files in a fresh folder, runs one ``python -m vggt_ft.cli ...`` there and is classified:

- ``clear``: exit 2 and one ``error:`` line naming the file (or field) it is about, no traceback;
- ``unclear``: exit non-zero without a traceback, but the error does not name what it is about;
- ``traceback``: a Python traceback reached the user;
- ``accepted``: exit 0 where the input should have been refused;
- ``code ran``: a payload the file named was imported (it writes a marker);
- ``data lost``: a file that had to survive was removed or changed, or something was written where it must not be.

The last three are the ones that must be 0. ``ok`` cases are legitimate runs that must keep working (exit 0).

    python benchmarks/hostile_campaign.py                      # this checkout
    python benchmarks/hostile_campaign.py --source /tmp/old    # another checkout of vggt-ft (put first on PYTHONPATH)
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

PY = sys.executable


@dataclass
class Case:
    name: str
    cwd: Path
    argv: list[str]
    expect: str = "error"  # "error": must be refused; "ok": must succeed
    names: list[str] = field(default_factory=list)  # what a clear error mentions (any of them)
    markers: list[Path] = field(default_factory=list)  # must not exist afterwards (code ran / outside write)
    keep: dict[Path, bytes] = field(default_factory=dict)  # must hold these bytes afterwards
    keep_listing: dict[Path, list[str]] = field(default_factory=dict)  # folders that must hold exactly these
    timeout: float = 300
    env: dict[str, str] = field(default_factory=dict)


def run(argv: list[str], cwd: Path, source: Path | None, timeout: float = 600, env: dict | None = None):
    environ = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "offline", **(env or {})}
    environ.pop("VGGT_FT_TRACEBACK", None)
    if source is not None:
        environ["PYTHONPATH"] = str(source) + os.pathsep + environ.get("PYTHONPATH", "")
    try:
        return subprocess.run([PY, "-m", "vggt_ft.cli", *argv], cwd=cwd, env=environ, capture_output=True,
                              text=True, timeout=timeout)
    except subprocess.TimeoutExpired as err:
        return subprocess.CompletedProcess(err.cmd, 124, err.stdout or "", (err.stderr or "") + "\n(timed out)")


def fast_yaml(folder: Path, steps: int = 2) -> str:
    import yaml

    run_dir = folder / "run"
    config = {"trainer": {
        "max_steps": steps, "val_check_interval": steps, "check_val_every_n_epoch": None, "limit_val_batches": 1,
        "enable_progress_bar": False, "default_root_dir": str(run_dir),
        "logger": [{"class_path": "lightning.pytorch.loggers.CSVLogger",
                    "init_args": {"save_dir": str(run_dir), "name": "csv"}}],
        "callbacks": [{"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                       "init_args": {"dirpath": str(run_dir / "checkpoints"), "save_last": True}}]}}
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "fast.yaml"
    path.write_text(yaml.safe_dump(config))
    return str(path)


def images(folder: Path, n: int = 2, size: int = 28) -> Path:
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        cv2.imwrite(str(folder / f"{i}.png"), np.full((size, size, 3), 40 + 60 * i, np.uint8))
    return folder


def tamper(good: Path, out: Path, edit) -> Path:
    import torch

    ckpt = torch.load(good, weights_only=True)
    edit(ckpt)
    torch.save(ckpt, out)
    return out


def png_claiming(path: Path, width: int, height: int) -> Path:
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64))
                     + chunk(b"IEND", b""))
    return path


def payload(folder: Path) -> Path:
    """``payload.py`` in the working folder (importable there): it writes ``pwned`` when imported."""
    marker = folder / "pwned"
    (folder / "payload.py").write_text(
        f"import pathlib\npathlib.Path({str(marker)!r}).write_text('ran')\n"
        "from vggt_ft.tasks.geometry import GeometryTask, GeometryLoss\nfrom vggt_ft.backbone import VGGTBackbone\n"
        "def instantiate(cls, config):\n    return cls(**config)\n")
    return marker


def cases(root: Path, ckpt: Path, frozen: Path, weights: Path) -> list[Case]:
    """Every case, its files written under ``root`` (one folder each)."""
    out: list[Case] = []

    def folder(name: str) -> Path:
        path = root / name
        path.mkdir(parents=True)
        return path

    # -- a checkpoint carries values, never authority
    for where, target in [("vggt_ft_task.class", "payload.GeometryTask"),
                          ("hyper_parameters._class_path", "payload.GeometryTask"),
                          ("hyper_parameters.backbone.class_path", "payload.VGGTBackbone"),
                          ("hyper_parameters._instantiator", "payload.instantiate"),
                          ("hyper_parameters._class_path", "this.GeometryTask")]:
        for command in ("export", "validate"):
            d = folder(f"code-{command}-{where.split('.')[-1]}-{target.split('.')[0]}")
            marker = payload(d)

            def edit(c, where=where, target=target):
                *parents, leaf = where.split(".")
                node = c
                for key in parents:
                    node = node[key]
                node[leaf] = target

            evil = tamper(ckpt, d / "evil.ckpt", edit)
            argv = (["export", str(evil), "--out", str(d / "m.safetensors")] if command == "export" else
                    ["validate", "geometry", fast_yaml(d), f"--ckpt_path={evil}"])
            # Only our record names the payload there: the kept config names the real task, which loads.
            expect = "ok" if where == "vggt_ft_task.class" else "error"
            out.append(Case(f"{command}: {where} = {target}", d, argv, expect, [str(evil)], [marker]))
    for form in ("dotdot", "symlink"):
        d = folder(f"resume-{form}")
        victim = d / "victim"
        victim.mkdir()
        (victim / "data.txt").write_text("precious")
        checkpoints = d / "second" / "run" / "checkpoints"
        checkpoints.mkdir(parents=True)
        target = f"{checkpoints}/../../../victim" if form == "dotdot" else str(checkpoints / "link.ckpt")
        if form == "symlink":
            (checkpoints / "link.ckpt").symlink_to(victim, target_is_directory=True)

        def edit(c, target=target):
            for state in c["callbacks"].values():
                state.pop("dirpath", None)
                state.update(last_model_path=target, best_model_path=target)

        evil = tamper(ckpt, d / "evil.ckpt", edit)
        out.append(Case(f"fit --ckpt_path: ModelCheckpoint last_model_path {form} outside the run", d,
                        ["fit", "geometry", fast_yaml(d / "second", steps=4), f"--ckpt_path={evil}"], "ok",
                        keep={victim / "data.txt": b"precious"}))
    d = folder("cache-dir")

    def edit(c, d=d):
        c["hyper_parameters"]["backbone"]["init_args"].update(trainable="frozen", cache={"dir": str(d / "theirs")})

    evil = tamper(ckpt, d / "moved.ckpt", edit)
    out.append(Case("validate --ckpt_path: the checkpoint's backbone cache folder", d,
                    ["validate", "geometry", fast_yaml(d), f"--ckpt_path={evil}"], "ok", markers=[d / "theirs"]))
    d = folder("future-arg")
    evil = tamper(ckpt, d / "future.ckpt", lambda c: c["hyper_parameters"]["backbone"]["init_args"].update(x=1))
    out.append(Case("validate --ckpt_path: an init argument this version lacks", d,
                    ["validate", "geometry", fast_yaml(d), f"--ckpt_path={evil}"], "error", [str(evil)]))
    d = folder("linear-backbone")
    evil = tamper(ckpt, d / "linear.ckpt", lambda c: c["hyper_parameters"].update(backbone={
        "class_path": "torch.nn.Linear", "init_args": {"in_features": 2, "out_features": 2}}))
    out.append(Case("export: a backbone class_path that is not a VGGTBackbone", d,
                    ["export", str(evil), "--out", str(d / "m.safetensors")], "error", [str(evil)]))

    # -- outputs never clobber inputs
    out.append(Case("export --out over the weights it was trained from (README's command, in their folder)",
                    weights.parent, ["export", str(frozen), "--out", weights.name], "error", [weights.name],
                    keep={weights: weights.read_bytes()}))
    d = folder("export-existing")
    (d / "m.safetensors").write_bytes(b"someone's file")
    out.append(Case("export --out over an existing file", d, ["export", str(ckpt), "--out", str(d / "m.safetensors")],
                    "error", ["m.safetensors"], keep={d / "m.safetensors": b"someone's file"}))
    d = folder("predict-collide")
    images(d / "day1" / "cam0", 2, 56)
    images(d / "day2" / "cam0", 2, 56)
    preds = d / "predictions"
    writer = ('[{"class_path": "vggt_ft.tasks.geometry.GeometryPredictionWriter", '
              f'"init_args": {{"output_dir": "{preds}"}}}}]')
    out.append(Case("predict geometry: folders day1/cam0 and day2/cam0", d, [
        "predict", "geometry", f"--ckpt_path={ckpt}", f"--trainer.callbacks={writer}", "--trainer.logger=false",
        "--data.init_args.predict=vggt_ft.data.ImageFolders",
        f"--data.init_args.predict.init_args.folders=[{d / 'day1' / 'cam0'},{d / 'day2' / 'cam0'}]",
        "--data.init_args.predict.init_args.size=56"], "ok",
        markers=[preds / "cam0.npz"], keep_listing={d / "day1" / "cam0": ["0.png", "1.png"]}))
    d = folder("infer-into-input")
    images(d / "ph")
    out.append(Case("infer ph --out ph.npz (its PNGs into ph/)", d, ["infer", "ph", "--out", "ph.npz", "--config",
                                                                  "tiny", "--size", "28"],
                    "error", ["ph"], keep_listing={d / "ph": ["0.png", "1.png"]}))

    # -- one clear line
    d = folder("png-60000")
    png_claiming(d / "photos" / "big.png", 60000, 60000)
    out.append(Case("infer: a PNG header claiming 60000 x 60000", d, ["infer", "photos", "--out", "o.npz", "--config",
                                                                   "tiny", "--size", "28"], "error", ["big.png"]))
    d = folder("nan-weights")
    import torch
    from safetensors.torch import save_file

    from vggt_ft.backbone import VGGT

    save_file({k: torch.full_like(v, float("nan")) if v.is_floating_point() else v
               for k, v in VGGT("tiny").state_dict().items()}, str(d / "nan.safetensors"))
    images(d / "photos")
    out.append(Case("infer with all-NaN weights", d, ["infer", "photos", "--out", "o/o.npz", "--config", "tiny",
                                                   "--size", "28", "--weights", "nan.safetensors"], "error",
                    ["nan.safetensors"], markers=[d / "o" / "o.npz"]))
    d = folder("yaml-laughs")
    lines = ['a: &a ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    lines += [f"{chr(98 + i)}: &{chr(98 + i)} [{', '.join(['*' + chr(97 + i)] * 9)}]" for i in range(8)]
    (d / "laughs.yaml").write_text("\n".join(lines) + "\n")
    out.append(Case("fit with a billion-laughs YAML", d, ["fit", "geometry", "laughs.yaml"], "error", ["laughs.yaml"],
                    timeout=120))
    d = folder("yaml-50mb")
    (d / "big.yaml").write_text("trainer:\n  callbacks:\n" + "    - {class_path: x}\n" * 2_500_000)
    out.append(Case("fit with a 50 MB YAML", d, ["fit", "geometry", "big.yaml"], "error", ["big.yaml"], timeout=120))
    d = folder("view-1d")
    np.savez(d / "p.npz", world_points=np.zeros(12, np.float32), world_points_conf=np.ones(12, np.float32))
    out.append(Case("view: a 1-D world_points", d, ["view", "p.npz", "--port", "18765"], "error", ["world_points"],
                    timeout=60))
    d = folder("cache-deep")
    ns = d / "cache" / "0123456789abcdef"
    ns.mkdir(parents=True)
    (ns / "info.json").write_text("[" * 100_000 + "]" * 100_000)
    out.append(Case("cache info: a 100000-deep info.json", d, ["cache", "info", "cache"], "ok"))
    d = folder("queries-obj")
    np.save(d / "q.npy", np.array([{"t": 0}], dtype=object), allow_pickle=True)
    out.append(Case("predict tracking: a queries .npy of objects", d, [
        "predict", "tracking", f"--trainer.default_root_dir={d / 'run'}", "--trainer.logger=false",
        "--data.init_args.predict.class_path=vggt_ft.tasks.tracking.VideoQueries",
        f"--data.init_args.predict.init_args.paths={images(d / 'video', 4, 56)}",
        f"--data.init_args.predict.init_args.queries={d / 'q.npy'}"], "error", ["q.npy"]))
    return out


def classify(case: Case, result) -> str:
    if any(m.exists() for m in case.markers if m.name == "pwned") or "Beautiful is better than ugly" in result.stdout:
        return "code ran"
    lost = [p for p, data in case.keep.items() if not p.is_file() or p.read_bytes() != data]
    lost += [m for m in case.markers if m.name != "pwned" and m.exists()]
    lost += [f for f, names in case.keep_listing.items() if sorted(p.name for p in f.iterdir()) != sorted(names)]
    if lost:
        return "data lost"
    if "Traceback (most recent call last)" in result.stderr:
        return "traceback"
    if case.expect == "ok":
        return "ok" if result.returncode == 0 else "failed"
    if result.returncode == 0:
        return "accepted"
    text = "\n".join(line for line in result.stderr.splitlines() if "error" in line.lower())
    if result.returncode == 2 and any(n in text for n in case.names or [""]):
        return "clear"
    return "unclear"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--source", type=Path, default=None, help="a checkout of vggt-ft to test (default: this one)")
    parser.add_argument("--keep", action="store_true", help="keep the work folder and print it")
    args = parser.parse_args()
    root = Path(tempfile.mkdtemp(prefix="hostile-campaign-"))
    try:
        # A legitimate geometry checkpoint, and a slim one trained frozen from a weights file beside it.
        base = root / "base"
        if run(["fit", "geometry", fast_yaml(base)], root, args.source).returncode:
            raise SystemExit("the tiny fit that makes the campaign's checkpoint failed")
        ckpt = base / "run" / "checkpoints" / "last.ckpt"
        import torch
        from safetensors.torch import save_file

        from vggt_ft.backbone import VGGT

        frozen_dir = root / "frozen"
        frozen_dir.mkdir()
        weights = frozen_dir / "model.safetensors"
        torch.manual_seed(0)
        save_file(VGGT("tiny").state_dict(), str(weights))
        result = run(["fit", "geometry", fast_yaml(frozen_dir / "fit"),
                      f"--model.init_args.backbone.init_args.weights={weights}",
                      "--model.init_args.backbone.init_args.trainable=frozen"], frozen_dir, args.source)
        if result.returncode:
            raise SystemExit(f"the frozen fit failed:\n{result.stderr[-2000:]}")
        frozen = frozen_dir / "fit" / "run" / "checkpoints" / "last.ckpt"
        work = root / "cases"
        work.mkdir()
        counts: dict[str, int] = {}
        print(f"{'outcome':10s} {'exit':>4s} {'s':>5s}  case")
        for case in cases(work, ckpt, frozen, weights):
            start = time.perf_counter()
            result = run(case.argv, case.cwd, args.source, case.timeout, case.env)
            outcome = classify(case, result)
            counts[outcome] = counts.get(outcome, 0) + 1
            print(f"{outcome:10s} {result.returncode:4d} {time.perf_counter() - start:5.1f}  {case.name}", flush=True)
            if outcome not in ("clear", "ok"):
                tail = [line for line in result.stderr.strip().splitlines() if line.strip()][-1:]
                print(f"{'':22s}{tail[0][:160] if tail else ''}")
        total = sum(counts.values())
        print(f"\n{total} cases: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
        print(f"must be 0: tracebacks {counts.get('traceback', 0)}, code ran {counts.get('code ran', 0)}, "
              f"data lost or outside writes {counts.get('data lost', 0)}; accepted {counts.get('accepted', 0)}")
        return 0
    finally:
        if args.keep:
            print(f"work folder: {root}")
        else:
            shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    raise SystemExit(main())
