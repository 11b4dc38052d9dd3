"""Train, evaluate and ship ``tiny-synthetic``, the package's stand-in for VGGT-1B.

The embedded recipes fine-tune it as a user fine-tunes ``facebook/VGGT-1B``: the tiny VGGT (2.9 M parameters, all
four heads) trained from random init on synthetic static rooms with cameras, depth, point maps and tracks
(``configs/pretrain/tiny-synthetic.yaml`` over ``recipes/geometry.yaml``, seed 0). Steps:

1. ``vggt-ft fit geometry configs/pretrain/tiny-synthetic.yaml`` (skipped with ``--ckpt``);
2. ``vggt-ft export`` of its last checkpoint, cast to float16 (5.8 MB) into ``vggt_ft/backbone/pretrained/``
   with the architecture beside it (``tiny-synthetic.config.json``);
3. held-out evaluation on scenes of a seed neither training nor any recipe uses, shipped weights against random
   init, and a finite-output check on the photos of ``../shared/images`` when present; all of it, with the
   command, the seed and the file's SHA-256, goes to ``tiny-synthetic.card.json``.

    python tools/make_tiny_synthetic.py                      # 1000 steps: 48 min on 2 busy CPU cores
    python tools/make_tiny_synthetic.py --ckpt runs/pretrain-tiny-synthetic/checkpoints/last.ckpt   # 2-3 only

Training on the CPU repeats bit for bit on one machine and thread count; elsewhere float rounding gives other
weights of the same quality (the card's metrics, within noise).
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
PRESET = ROOT / "configs" / "pretrain" / "tiny-synthetic.yaml"
NAME = "tiny-synthetic"
HEADS = ["camera", "depth", "point", "track"]
#: held-out scenes: a seed that neither the pretraining (7, its validation 200000) nor a recipe (0, 100000) uses
EVAL_SEED, EVAL_SCENES = 300000, 32


def train(run: Path) -> Path:
    from vggt_ft.cli import main

    command = ["fit", "geometry", str(PRESET), f"--trainer.default_root_dir={run}"]
    print("vggt-ft " + " ".join(command), flush=True)
    if main(command) != 0:
        raise SystemExit("training failed")
    return run / "checkpoints" / "last.ckpt"


def export_float16(ckpt: Path, out_dir: Path) -> Path:
    """The checkpoint's VGGT as float16 safetensors plus its config.json in ``out_dir``."""
    from safetensors.torch import load_file

    from vggt_ft.cli import main
    from vggt_ft.io import save_safetensors_atomic, write_text_atomic

    with tempfile.TemporaryDirectory() as tmp:
        full = Path(tmp) / "full.safetensors"
        if main(["export", str(ckpt), "--out", str(full)]) != 0:
            raise SystemExit("export failed")
        tensors = {k: v.half() if v.is_floating_point() else v for k, v in load_file(str(full)).items()}
        out_dir.mkdir(parents=True, exist_ok=True)
        out = save_safetensors_atomic(out_dir / f"{NAME}.safetensors", tensors,
                                      {"format": "pt", "name": NAME, "dtype": "float16"})
        write_text_atomic(out_dir / f"{NAME}.config.json", (Path(tmp) / "full.config.json").read_text())
    return out


def held_out_metrics(weights: str | None) -> dict[str, float]:
    """Geometry metrics of the tiny VGGT with ``weights`` on :data:`EVAL_SCENES` held-out 4-frame scenes."""
    import lightning as L

    from vggt_ft.backbone import VGGTBackbone
    from vggt_ft.data import SceneDataModule, SyntheticScenes
    from vggt_ft.data.synthetic import SceneConfig
    from vggt_ft.tasks.geometry import GeometryLoss, GeometryTask

    L.seed_everything(0, verbose=False)
    cfg = SceneConfig(num_frames=4, height=112, width=112, num_objects=4, motion="static", num_tracks=64)
    scenes = SyntheticScenes(EVAL_SCENES, cfg, seed=EVAL_SEED)
    task = GeometryTask(VGGTBackbone("tiny", weights=weights, heads=HEADS, verbose=False),
                        loss=GeometryLoss(track_weight=0.05), log_images_every_n_epochs=0)
    trainer = L.Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, accelerator="cpu", devices=1)
    out = trainer.validate(task, datamodule=SceneDataModule(val=scenes, frames=None, batch_size=4), verbose=False)[0]
    keep = ("val/abs_rel", "val/delta<1.25", "val/auc@30", "val/rra@15", "val/accuracy", "val/completeness",
            "val/loss/loss_track_l1")
    return {k: round(float(v), 4) for k, v in out.items() if k in keep or k.startswith("val/auc")}


def photos_are_finite(weights: str) -> dict[str, bool]:
    """Per folder of ``../shared/images``: whether the shipped weights give finite cameras and depth (518 px)."""
    from vggt_ft.backbone import VGGT, load_and_preprocess_images

    root = ROOT.parent / "shared" / "images"
    if not root.is_dir():
        return {}
    model = VGGT.from_pretrained(weights, enable_track=False).eval()
    finite = {}
    for folder in sorted(p for p in root.iterdir() if p.is_dir()):
        files = sorted(str(f) for f in folder.iterdir() if f.suffix.lower() in (".jpg", ".jpeg", ".png"))
        if not files:
            continue
        with torch.no_grad():
            out = model(load_and_preprocess_images(files))
        finite[folder.name] = bool(all(torch.isfinite(out[k]).all() for k in ("pose_enc", "depth", "world_points")))
    return finite


def steps_of(ckpt: Path) -> int:
    from vggt_ft.checkpointing import load_checkpoint_file

    return int(load_checkpoint_file(ckpt, mmap=True, map_location="cpu")["global_step"])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ckpt", type=Path, help="a finished pretraining checkpoint: export and evaluate only")
    parser.add_argument("--run", type=Path, default=Path("runs/pretrain-tiny-synthetic"), help="the run folder")
    parser.add_argument("--out-dir", type=Path, default=ROOT / "vggt_ft" / "backbone" / "pretrained")
    args = parser.parse_args()
    from safetensors.torch import load_file

    ckpt = args.ckpt or train(args.run)
    out = export_float16(ckpt, args.out_dir)
    shipped = held_out_metrics(str(out))
    scratch = held_out_metrics(None)
    print(f"held-out synthetic scenes ({EVAL_SCENES}, seed {EVAL_SEED}):")
    print(f"  {'metric':24s} {'random init':>12s} {NAME:>15s}")
    for key in shipped:
        print(f"  {key:24s} {scratch.get(key, float('nan')):12.4f} {shipped[key]:15.4f}")
    finite = photos_are_finite(str(out))
    print(f"finite cameras and depth on ../shared/images: {finite or 'not present here'}")
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True)
    card = {
        "name": NAME,
        "what": "the tiny VGGT (configs/backbone/tiny.yaml) trained from random init on synthetic static rooms "
                "with cameras, depth, point maps and tracks: the embedded recipes' stand-in for VGGT-1B",
        "config": "tiny",
        "parameters": sum(v.numel() for v in load_file(str(out)).values()),
        "dtype": "float16",
        "sha256": hashlib.sha256(out.read_bytes()).hexdigest(),
        "training": {"command": f"vggt-ft fit geometry configs/pretrain/{PRESET.name}", "seed": 0,
                     "preset": f"configs/pretrain/{PRESET.name}", "steps": steps_of(ckpt)},
        "evaluation": {"scenes": EVAL_SCENES, "seed": EVAL_SEED, "frames": 4, "size": [112, 112],
                       "random_init": scratch, NAME: shipped},
        "finite_on_shared_images": finite,
        "made_by": "tools/make_tiny_synthetic.py",
        "commit": commit.stdout.strip(),
        "date": datetime.date.today().isoformat(),
    }
    from vggt_ft.io import write_text_atomic

    write_text_atomic(args.out_dir / f"{NAME}.card.json", json.dumps(card, indent=2) + "\n")
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB), its config.json and card.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
