"""The ``vggt-ft`` command.

- ``vggt-ft fit|validate|test|predict RECIPE [MORE.yaml ...] [--key.path=value ...]``: LightningCLI on a
  recipe (a built-in name such as ``geometry`` or ``nvs``, or a YAML file); later files and flags override
  earlier ones. Everything LightningCLI offers works (``--print_config``, ``--ckpt_path last``, ...).
- ``vggt-ft export CKPT --out model.safetensors``: a plain VGGT checkpoint from a fine-tuning checkpoint.
- ``vggt-ft infer IMAGES --out preds.npz``: run a VGGT on a folder (or list) of images.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import torch

from vggt_ft.io import save_npz_atomic


def infer(args: argparse.Namespace) -> int:
    from vggt_ft.backbone import VGGT, load_and_preprocess_images, pose_encoding_to_extri_intri
    # Everything that can be checked before the model runs: the device, the output, the images.
    check_device(args.device)
    check_out_file(args.out, ".npz")
    if args.size < 14 or args.size % 14:
        raise ValueError(f"--size must be a positive multiple of 14 (the patch size), got {args.size}")
    paths = args.images[0] if len(args.images) == 1 else args.images
    images = load_and_preprocess_images(paths, mode=args.mode, target_size=args.size)
    if args.weights:
        model = VGGT.from_pretrained(args.weights, config=args.config, enable_track=False)
    else:
        print("vggt-ft: no --weights given: the model has random weights (a smoke test, not predictions)",
              file=sys.stderr)
        model = VGGT(args.config, enable_track=False)
    model = model.to(args.device).eval()
    with torch.no_grad():
        out = model(images.to(args.device))
    extrinsics, intrinsics = pose_encoding_to_extri_intri(out["pose_enc"], images.shape[-2:])
    arrays = {
        "images": images.numpy(),
        "extrinsics": extrinsics[0].cpu().numpy(),
        "intrinsics": intrinsics[0].cpu().numpy(),
        "pose_enc": out["pose_enc"][0].cpu().numpy(),
        "depth": out["depth"][0].cpu().numpy(),
        "depth_conf": out["depth_conf"][0].cpu().numpy(),
        "world_points": out["world_points"][0].cpu().numpy(),
        "world_points_conf": out["world_points_conf"][0].cpu().numpy(),
    }
    save_npz_atomic(Path(args.out), arrays)
    for name, value in arrays.items():
        print(f"{name:18s} {tuple(value.shape)}")
    print(f"wrote {args.out}")
    return 0


def check_out_file(out: str, suffix: str) -> None:
    """``--out`` is a file name ending in ``suffix`` whose folder is, or can be made, writable."""
    from vggt_ft.lightning_cli import check_writable_dir

    path = Path(out)
    if path.suffix != suffix:
        raise ValueError(f"--out must end in {suffix}, got {out}")
    if path.is_dir():
        raise ValueError(f"--out {out} is a folder; give a file name ending in {suffix}")
    check_writable_dir(path.parent, "--out folder")


def check_device(device: str) -> None:
    """``--device`` names a device this machine has (``cuda`` without CUDA is an error here, not mid-run)."""
    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError) as err:
        raise ValueError(f"--device {device!r} is not a torch device: {err}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {device}: CUDA is not available on this machine (torch {torch.__version__}); use "
                         "--device cpu")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ValueError(f"--device {device}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"--device {device}: MPS is not available on this machine")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vggt-ft", description="Fine-tune and run VGGT.",
                                     epilog="Training: vggt-ft {fit,validate,test,predict} RECIPE [MORE.yaml ...] "
                                            "[--key=value ...]; built-in recipes: " + ", ".join(builtin_recipes()))
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("infer", help="predict cameras, depth and points for a set of images")
    p.add_argument("images", nargs="+", help="a folder of images, or image files")
    p.add_argument("--out", required=True, help="output .npz")
    p.add_argument("--config", default="vggt-1b", help="backbone preset (vggt-1b, small, tiny) or config file")
    p.add_argument("--weights", default=None, help="checkpoint file / folder, or a Hub id such as facebook/VGGT-1B")
    p.add_argument("--mode", default="crop", choices=["crop", "pad"], help="image preprocessing")
    p.add_argument("--size", type=int, default=518, help="target width (crop) or longest side (pad), multiple of 14")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.set_defaults(func=infer)
    p = sub.add_parser("export", help="write a fine-tuning checkpoint as a plain VGGT state dict (.safetensors)")
    p.add_argument("checkpoint", help="a Lightning checkpoint written by vggt-ft fit")
    p.add_argument("--out", required=True, help="output .safetensors (task-only heads go to <out stem>.task.safetensors)")
    p.set_defaults(func=export)
    return parser


def export(args: argparse.Namespace) -> int:
    from vggt_ft.export import export_checkpoint

    check_out_file(args.out, ".safetensors")
    written = export_checkpoint(args.checkpoint, args.out)
    for kind, path in written.items():
        print(f"{kind:8s} {path}")
    return 0


LIGHTNING_COMMANDS = ("fit", "validate", "test", "predict")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in LIGHTNING_COMMANDS:
        from vggt_ft.lightning_cli import run_lightning

        if len(argv) == 1 or (len(argv) > 1 and argv[1] in ("-h", "--help")):
            print(f"built-in recipes: {', '.join(builtin_recipes())} (or any YAML file); e.g. vggt-ft {argv[0]} nvs "
                  "--help shows every option of a recipe\n")
        try:
            argv = expand_recipes(argv)
        except (FileNotFoundError, ValueError) as err:
            print(f"vggt-ft {argv[0]}: error: {err}", file=sys.stderr)
            return 2
        return run_lightning(argv)
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, OSError) as err:
        if os.environ.get("VGGT_FT_TRACEBACK"):
            raise
        print(f"vggt-ft {args.command}: error: {err}", file=sys.stderr)
        return 2


# Package data: in a checkout these are links to the top-level recipes/ and configs/ (one copy of each file).
PACKAGE_DIR = Path(__file__).resolve().parent
RECIPES_DIR = PACKAGE_DIR / "recipes"


def builtin_recipes() -> list[str]:
    return sorted(p.stem for p in RECIPES_DIR.glob("*.yaml")) if RECIPES_DIR.is_dir() else []


def resolve_recipe(name: str) -> Path:
    """A YAML path as given; else the name of a built-in recipe (``recipes/<name>.yaml``), or a path the README
    uses (``recipes/nvs.yaml``, ``configs/paper/nvs-gso.yaml``), found in the installed package from any folder."""
    path = Path(name).expanduser()
    if path.is_file():
        return path
    parts = Path(name).parts
    if len(parts) > 1 and parts[0] in ("recipes", "configs") and not path.is_absolute():
        shipped = PACKAGE_DIR.joinpath(*parts)
        if shipped.is_file():
            return shipped
    if path.suffix in (".yaml", ".yml") or "/" in name:
        raise FileNotFoundError(f"recipe file not found: {name}")
    builtin = RECIPES_DIR / f"{name}.yaml"
    if builtin.is_file():
        return builtin
    raise FileNotFoundError(f"{name!r} is neither a YAML file nor a built-in recipe ({', '.join(builtin_recipes())})")


def check_yaml(path: Path) -> None:
    """A recipe's YAML syntax, with the file, line and column (jsonargparse would say ``<unicode string>``)."""
    import yaml

    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: cannot be read as a YAML text file: {err}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f"{path}:{mark.line + 1}:{mark.column + 1}" if mark is not None else str(path)
        problem = getattr(err, "problem", None) or str(err).splitlines()[0]
        raise ValueError(f"{where}: YAML syntax error: {problem}") from None
    if data is not None and not isinstance(data, dict):
        raise ValueError(f"{path}: a recipe must be a YAML mapping (model, data, trainer), got a "
                         f"{type(data).__name__}")


def expand_recipes(argv: list[str]) -> list[str]:
    """``[cmd, a.yaml, b, --x=1]`` -> ``[cmd, --config, a.yaml, --config, recipes/b.yaml, --x=1]``.

    Positional recipes are the arguments between the subcommand and the first flag; every YAML file given
    (positionally or with ``--config``) is checked for syntax here, naming the file and line.
    """
    command, rest = argv[0], argv[1:]
    out = [command]
    i = 0
    while i < len(rest) and not rest[i].startswith("-"):
        path = resolve_recipe(rest[i])
        check_yaml(path)
        out += ["--config", str(path)]
        i += 1
    rest = list(rest[i:])
    for j, arg in enumerate(rest):
        if arg == "--config" and j + 1 < len(rest):
            rest[j + 1] = _config_file(rest[j + 1])
        elif arg.startswith("--config="):
            rest[j] = "--config=" + _config_file(arg.partition("=")[2])
    return out + rest


def _config_file(value: str) -> str:
    """A ``--config`` value: a file (checked, and found in the installed package like positional recipes), or an
    inline YAML string left to jsonargparse."""
    if any(c in value for c in "{}:\n") and not Path(value).expanduser().is_file():
        return value  # inline YAML (e.g. --config '{trainer: {max_steps: 3}}')
    path = resolve_recipe(value)
    check_yaml(path)
    return str(path)


if __name__ == "__main__":
    raise SystemExit(main())
