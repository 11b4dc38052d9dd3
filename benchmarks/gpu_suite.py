"""Issue 29's GPU checks as one prepared run, written to one JSON; sized for the issue's 8 minutes on one H100 /
H200 (``--budget-s 480`` stops starting rows there). Not yet run on a GPU: no session has had one; its plumbing
runs on the CPU (``--device cpu``, below).

Parts, in this order (each part's rows go into the JSON as soon as they are measured, so a run cut short keeps
what it did; ``--budget-s`` skips the rows that would start after it, marking them skipped):

1. ``table9``: VGGT-1B inference (camera, depth and point heads), ours against the reference implementation,
   bf16 autocast, 336 x 518, S = 1, 10, 50, 100, 200 (the paper's Table 9 shapes): time, peak memory (total and
   above the weights), output difference; ``benchmarks/backbone_vs_reference.py``'s fresh-process children.
2. ``train_step``: the training step against the reference trainer's (aggregator frozen, camera + depth heads,
   bf16 autocast on both sides), 518 x 518, S = 8 and 24; ``benchmarks/train_step_vs_reference.py``'s children.
3. ``presets``: one training step of each paper preset at VGGT-1B (random weights, the preset's own policy,
   heads, optimiser and precision, on the GPU), as tests/test_presets_full_size.py runs them on the CPU (the
   same fixtures, read small): peak GPU memory and wall time per preset.

The GPU machine has PyTorch and Lightning but no registry. Before the run, here (where pip works), from the
repository root::

    bash benchmarks/gpu_suite_prepare.sh /path/to/vggt-checkout   # wheels into .whl/, the reference into .bench/

then, as one device call carrying ``.whl`` and ``.bench``::

    python3 -m pip install -q --no-index --no-deps --target /tmp/site .whl/*.whl && export PYTHONPATH=/tmp/site:$PWD
    PYTHONUNBUFFERED=1 python3 benchmarks/gpu_suite.py --reference .bench/vggt-ref --out $OUT/gpu_suite.json

``--device cpu`` runs the same parts on the CPU in float32 (a check of the plumbing, with small ``--table9-frames``
/ ``--train-frames`` / ``--train-size`` and ``--presets`` naming one preset).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path[:0] = [str(HERE), str(REPO / "tests")]
PARTS = ("table9", "train_step", "presets")
# The preset child reports its peak memory as its last stderr line: the GPU allocator's, else the resident set.
_PRESET_CHILD = (
    "import resource, sys, torch; from vggt_ft.cli import main; code = main(sys.argv[1:]); "
    "peak = torch.cuda.max_memory_allocated() if torch.cuda.is_available() else "
    "resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024; "
    "print('peak_bytes', peak, file=sys.stderr); sys.exit(code)")


class Report:
    """The JSON, rewritten atomically after every row."""

    def __init__(self, path: Path, args) -> None:
        self.path = path
        self.start = time.perf_counter()
        self.budget = args.budget_s
        self.data = {"device": torch.cuda.get_device_name() if args.device == "cuda" else "cpu",
                     "torch": torch.__version__, "argv": sys.argv[1:], "parts": {p: [] for p in args.parts}}
        self.save()

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def over_budget(self, part: str, what: dict) -> bool:
        if self.elapsed() <= self.budget:
            return False
        self.add(part, {**what, "skipped": f"--budget-s {self.budget} spent"})
        return True

    def add(self, part: str, row: dict) -> None:
        row["at_s"] = round(self.elapsed(), 1)
        self.data["parts"][part].append(row)
        print(f"{part}: {json.dumps(row)}", flush=True)
        self.save()

    def save(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        part = self.path.with_name(self.path.name + ".part")
        part.write_text(json.dumps(self.data, indent=1))
        os.replace(part, self.path)


def ratio(a: float, b: float) -> float | None:
    return round(a / b, 4) if b else None


def table9(args, report: Report, tmp: Path) -> None:
    import backbone_vs_reference as bvr

    dtype = "bfloat16" if args.device == "cuda" else "float32"
    ns = argparse.Namespace(reference=str(args.reference), weights=args.inference_weights, device=args.device,
                            height=336, width=518, repeats=args.repeats, profile=False, compile=False,
                            ours_weights_dtype="float32", ours_frames_chunk_size=8)
    for S in args.table9_frames:
        if report.over_budget("table9", {"S": S}):
            continue
        row: dict = {"S": S, "dtype": dtype, "size": [336, 518]}
        try:
            got = {impl: bvr.run_child(ns, impl, S, dtype, tmp / f"{impl}.safetensors") for impl in ("reference", "ours")}
        except RuntimeError as error:  # e.g. out of memory at S = 200 on one side: say so, go on
            row["error"] = str(error)[-1500:]
            report.add("table9", row)
            continue
        row.update(got)
        row["time_ratio"] = ratio(got["ours"]["time_s"], got["reference"]["time_s"])
        row["peak_total_ratio"] = ratio(got["ours"]["peak_total"], got["reference"]["peak_total"])
        row["peak_above_ratio"] = ratio(got["ours"]["peak_above"], got["reference"]["peak_above"])
        row["max_rel_diff"] = bvr.max_rel_diff(tmp / "ours.safetensors", tmp / "reference.safetensors")
        report.add("table9", row)


def train_step(args, report: Report, tmp: Path) -> None:
    import train_step_vs_reference as tsv

    ns = argparse.Namespace(reference=str(args.reference), weights=args.inference_weights, steps=args.train_steps,
                            rounds=1, only=None, device=args.device, ours_flag=[])
    for S in args.train_frames:
        if report.over_budget("train_step", {"S": S}):
            continue
        try:
            row = tsv.measure(ns, "frozen", args.train_size, S, tmp)
        except RuntimeError as error:
            report.add("train_step", {"S": S, "size": args.train_size, "error": str(error)[-1500:]})
            continue
        row["time_ratio"] = ratio(row["time_s"]["ours"], row["time_s"]["reference"])
        row["above_ratio"] = ratio(row["above_gib"]["ours"], row["above_gib"]["reference"])
        report.add("train_step", row)


def presets(args, report: Report, tmp: Path) -> None:
    from test_documented_commands import Context, Runner, phase_flags, small_flags, yaml_value
    from test_presets_full_size import ONE_STEP, PRESETS, full_size_flags, write_random_vggt_1b

    weights = write_random_vggt_1b(tmp / "vggt-1b-all-heads.safetensors")
    runner = Runner(tmp / "runs")
    where = (["--trainer.accelerator=gpu", "--trainer.devices=1"] if args.device == "cuda" else
             ["--trainer.accelerator=cpu", "--trainer.devices=1", "--trainer.precision=32-true"])
    for name, described in PRESETS.items():
        if args.presets and not any(word in name for word in args.presets):
            continue
        if report.over_budget("presets", {"preset": name}):
            continue
        ctx = Context()
        ctx.data_roots = runner._fixture_roots(described)
        extra = {**small_flags(described), **phase_flags(described), **full_size_flags(described, weights), **ONE_STEP}
        argv = runner.documented_argv(described, ctx) + [f"--{k}={yaml_value(v)}" for k, v in extra.items()] + where
        folder = runner.folder(name)
        start = time.perf_counter()
        done = subprocess.run([sys.executable, "-c", _PRESET_CHILD, *argv], cwd=folder, capture_output=True, text=True)
        peak = re.findall(r"^peak_bytes (\d+)$", done.stderr, re.M)
        row = {"preset": name, "command": described.command.where, "returncode": done.returncode,
               "wall_s": round(time.perf_counter() - start, 1),
               "peak_gib": round(int(peak[-1]) / 2 ** 30, 2) if peak else None}
        if done.returncode != 0:
            row["stderr"] = done.stderr[-1500:]
        report.add("presets", row)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--reference", type=Path, required=True, help="facebookresearch/vggt (its vggt/ and training/)")
    p.add_argument("--out", type=Path, required=True, help="the JSON to write (rewritten after every row)")
    p.add_argument("--parts", nargs="+", default=list(PARTS), choices=PARTS)
    p.add_argument("--device", default="cuda", choices=["cuda", "cpu"])
    p.add_argument("--budget-s", type=float, default=480.0, help="rows that would start later are skipped")
    p.add_argument("--table9-frames", type=int, nargs="+", default=[1, 10, 50, 100, 200])
    p.add_argument("--repeats", type=int, default=2, help="timed inference runs after the cold one")
    p.add_argument("--train-frames", type=int, nargs="+", default=[8, 24])
    p.add_argument("--train-size", type=int, default=518)
    p.add_argument("--train-steps", type=int, default=3)
    p.add_argument("--presets", nargs="*", default=[], help="only presets whose file name contains a word")
    args = p.parse_args()
    if args.device == "cuda" and not torch.cuda.is_available():
        p.error("--device cuda: torch sees no GPU here (--device cpu checks the plumbing)")
    for part in ("vggt/models/vggt.py", "training/loss.py"):
        if not (args.reference / part).is_file():
            p.error(f"--reference {args.reference}: no {part} there; pass a facebookresearch/vggt checkout")
    report = Report(args.out, args)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if {"table9", "train_step"} & set(args.parts):
            from backbone_vs_reference import make_weights

            args.inference_weights = tmp / "vggt-1b-no-track.safetensors"
            make_weights(args.inference_weights)
        for part in args.parts:
            {"table9": table9, "train_step": train_step, "presets": presets}[part](args, report, tmp)
    print(f"wrote {args.out} in {report.elapsed():.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
