"""Peak memory and wall time of one training step of each paper preset at VGGT-1B size, on this machine's CPU.

The commands are tests/test_presets_full_size.py's (each preset's documented fit, random VGGT-1B weights from one
shared file, fixtures in the datasets' released layouts read small, CPU float32, one step, no checkpoint), each in
a process of its own. Printed beside each peak: the ratio to the bytes of the model's float32 parameters (AdamW
on every parameter needs at least 4x: weights, gradients and two moments), so a policy's cost reads at a glance.

    python benchmarks/presets_full_size.py                 # every preset, about 4 minutes on 2 cores
    python benchmarks/presets_full_size.py nvs-gso         # presets whose name contains a word
"""

from __future__ import annotations

import argparse
import re
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))  # the test's fixture writers and command builder

from test_presets_full_size import PRESETS, full_size_argv, run_full_size, write_random_vggt_1b  # noqa: E402
from test_documented_commands import Runner  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("words", nargs="*", help="only presets whose file name contains one of these")
    args = parser.parse_args()
    presets = {k: v for k, v in PRESETS.items() if not args.words or any(w in k for w in args.words)}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        weights = write_random_vggt_1b(Path(tmp) / "model.safetensors")
        runner = Runner(Path(tmp) / "runs")
        for name, described in presets.items():
            folder = runner.folder(name)
            start = time.perf_counter()
            done, peak = run_full_size(full_size_argv(runner, described, weights), folder)
            seconds = time.perf_counter() - start
            if done.returncode != 0:
                print(f"{name}: failed\n{done.stderr[-2000:]}", file=sys.stderr)
                return 1
            counts = re.search(r"backbone: ([\d,]+) of ([\d,]+) parameters train", done.stdout + done.stderr)
            total = re.search(r"Total params: ([\d.]+) ([KMB])", done.stdout)
            params = float(total.group(1)) * {"K": 1e3, "M": 1e6, "B": 1e9}[total.group(2)] if total else float("nan")
            rows.append((name, described.command.where, counts.group(1) if counts else "?", params, peak, seconds))
            print(f"{name}: peak {peak:.1f} GB, {seconds:.0f} s", flush=True)
    print("\none training step at VGGT-1B size, CPU float32 (process wall time includes building the model and "
          "loading 2.5 GB of weights):")
    print(f"{'preset':42s} {'backbone trains':>16s} {'all params':>11s} {'peak GB':>8s} {'peak / fp32 params':>19s} "
          f"{'wall s':>7s}")
    for name, _, trains, params, peak, seconds in rows:
        print(f"{name:42s} {trains:>16s} {params / 1e9:10.2f}B {peak:8.1f} {peak * 1e9 / (4 * params):19.2f} "
              f"{seconds:7.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
