"""Token merging in global attention (FastVGGT; ``VGGT.set_token_merging``) against exact attention.

Two parts, each printing one table with ratios against exact attention measured in the same run:

``speed``: VGGT-1B (the seeded random weights of ``backbone_vs_reference.py``, camera + depth heads), inference in
float32 on this machine, images ``[1, S, 3, size, size]`` seeded uniform. Per S, the exact forward and each merging
ratio run in turn in one process (weights loaded once), ``--repeats`` times, order alternating; the median time
is reported, and how far the merged outputs are from the exact ones: depth (mean ``|d' - d| / d``) and cameras
(mean rotation angle between merged and exact, degrees). Random weights: those errors say nothing of the released
model's (its tokens are far more alike across frames, which is what FastVGGT exploits); the times do.

``accuracy``: the shipped ``tiny-synthetic`` stand-in (trained, so its tokens mean something), on held-out
synthetic scenes of S frames (the seed its card's evaluation uses), through ``GeometryTask``'s validation:
depth AbsRel and pose AUC@30 against the truth, exact against merged. The stand-in is tiny (64 patches per frame
at 112 px), so this measures what merging costs in accuracy, not what it saves in time.

    python benchmarks/token_merging.py speed --frames 32 64 128 --size 112 --ratios 0.5 1.0
    python benchmarks/token_merging.py accuracy --frames 4 16 32 --ratios 0.5 1.0

Nothing else may run on the machine meanwhile (on a 2-core CPU one other busy process moves times by 10-50 %).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from backbone_vs_reference import default_weights, make_weights  # noqa: E402


def output_change(exact: dict, merged: dict, image_hw: tuple[int, int]) -> tuple[float, float]:
    """(mean relative depth change, mean rotation angle in degrees between the two predicted cameras)."""
    from vggt_ft.backbone import pose_encoding_to_extri_intri

    depth = ((merged["depth"] - exact["depth"]).abs() / exact["depth"].abs().clamp_min(1e-8)).mean()
    rot_e = pose_encoding_to_extri_intri(exact["pose_enc"], image_hw)[0][..., :3]
    rot_m = pose_encoding_to_extri_intri(merged["pose_enc"], image_hw)[0][..., :3]
    cos = (((rot_e.transpose(-1, -2) @ rot_m).diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    return float(depth), float(torch.rad2deg(torch.arccos(cos)).mean())


def speed(args) -> None:
    from vggt_ft.backbone import VGGT, TokenMerging

    weights = Path(args.weights)
    if not weights.is_file():
        print(f"writing seeded random VGGT-1B weights to {weights}", flush=True)
        make_weights(weights)
    torch.set_num_threads(args.threads)
    model = VGGT.from_pretrained(weights, "vggt-1b", enable_track=False, enable_point=False).eval()
    print(f"VGGT-1B (random weights, camera + depth heads), float32, {torch.get_num_threads()} threads, "
          f"{args.size} x {args.size} px, median of {args.repeats} run(s)", flush=True)
    print("| S | tokens | exact s | ratio | merged s | time ratio | depth change | rotation change (deg) |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    settings = [0.0] + list(args.ratios)
    for S in args.frames:
        images = torch.rand(1, S, 3, args.size, args.size, generator=torch.Generator().manual_seed(S))
        times: dict[float, list[float]] = {r: [] for r in settings}
        outputs: dict[float, dict] = {}
        for repeat in range(args.repeats):
            for ratio in settings if repeat % 2 == 0 else settings[::-1]:
                model.set_token_merging(TokenMerging(ratio) if ratio > 0 else None)
                start = time.perf_counter()
                with torch.inference_mode():
                    outputs[ratio] = model(images)
                times[ratio].append(time.perf_counter() - start)
        model.set_token_merging(None)
        exact_s = statistics.median(times[0.0])
        tokens = S * (5 + (args.size // 14) ** 2)
        for ratio in args.ratios:
            merged_s = statistics.median(times[ratio])
            depth, rotation = output_change(outputs[0.0], outputs[ratio], (args.size, args.size))
            print(f"| {S} | {tokens} | {exact_s:.1f} | {ratio} | {merged_s:.1f} | {merged_s / exact_s:.3f} | "
                  f"{depth:.2e} | {rotation:.3f} |", flush=True)


def accuracy(args) -> None:
    import lightning as L

    from vggt_ft.backbone import TokenMerging, VGGTBackbone
    from vggt_ft.data import SceneDataModule, SyntheticScenes
    from vggt_ft.data.synthetic import SceneConfig
    from vggt_ft.tasks.geometry import GeometryLoss, GeometryTask

    torch.set_num_threads(args.threads)
    print(f"tiny-synthetic on {args.scenes} held-out synthetic scenes (seed {args.seed}), 112 x 112 px")
    print("| S | tokens | ratio | AbsRel exact | AbsRel merged | AUC@30 exact | AUC@30 merged | exact s | merged s |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for S in args.frames:
        L.seed_everything(0, verbose=False)
        cfg = SceneConfig(num_frames=S, height=112, width=112, num_objects=4, motion="static", num_tracks=64)
        scenes = SyntheticScenes(args.scenes, cfg, seed=args.seed)
        task = GeometryTask(VGGTBackbone("tiny", weights="tiny-synthetic", heads=["camera", "depth"], verbose=False),
                            loss=GeometryLoss(), log_images_every_n_epochs=0)
        results = {}
        for ratio in [0.0] + list(args.ratios):
            task.backbone.model.set_token_merging(TokenMerging(ratio) if ratio > 0 else None)
            trainer = L.Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False,
                                enable_model_summary=False, accelerator="cpu", devices=1)
            start = time.perf_counter()
            out = trainer.validate(task, datamodule=SceneDataModule(val=scenes, frames=None, batch_size=1),
                                   verbose=False)[0]
            results[ratio] = (float(out["val/abs_rel"]), float(out["val/auc@30"]), time.perf_counter() - start)
        exact = results[0.0]
        for ratio in args.ratios:
            merged = results[ratio]
            print(f"| {S} | {S * 69} | {ratio} | {exact[0]:.4f} | {merged[0]:.4f} | {exact[1]:.4f} | {merged[1]:.4f} | "
                  f"{exact[2]:.1f} | {merged[2]:.1f} |", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="part", required=True)
    p = sub.add_parser("speed")
    p.add_argument("--frames", type=int, nargs="+", default=[32, 64, 128])
    p.add_argument("--size", type=int, default=112, help="square image side in pixels, a multiple of 14")
    p.add_argument("--ratios", type=float, nargs="+", default=[0.5, 1.0])
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--weights", default=str(default_weights()))
    p.add_argument("--threads", type=int, default=torch.get_num_threads())
    p.set_defaults(func=speed)
    p = sub.add_parser("accuracy")
    p.add_argument("--frames", type=int, nargs="+", default=[4, 16, 32])
    p.add_argument("--ratios", type=float, nargs="+", default=[0.5, 1.0])
    p.add_argument("--scenes", type=int, default=16)
    p.add_argument("--seed", type=int, default=300000, help="held-out scenes (tools/make_tiny_synthetic.py's)")
    p.add_argument("--threads", type=int, default=torch.get_num_threads())
    p.set_defaults(func=accuracy)
    args = parser.parse_args()
    args.func(args)


if __name__ == "__main__":
    main()
