"""The README's figures: one small PNG per recipe, made by the recipe itself on its embedded default.

Each recipe is fitted for ``--steps`` steps on this machine's CPU (its own data, model and loss; only the trainer's
step count, validation and logging are overridden), validated once, and the example image its task logs at
validation is kept, with a caption band on top:

- ``docs/geometry.png``: input | true depth | predicted depth, and the predicted point cloud (the PLY that
  ``vggt-ft predict geometry`` writes for that scene) drawn from an oblique viewpoint;
- ``docs/nvs.png``: input views | target views | predicted views;
- ``docs/tracking.png``: tracks on a few frames, ground truth green, prediction red (a 256-colour palette PNG:
  the video's noisy texture is over 150 KB otherwise);
- ``docs/fisheye.png``: input | true range | predicted range | ray error;
- ``docs/dynamic.png``: input | true depth | predicted depth | true mask | predicted dynamic probability.

A few CPU steps from random initialisation show what each recipe makes, not how good it gets. Regenerate with

    python docs/make_figures.py                  # all five: 4 minutes on 2 busy CPU cores, OMP_NUM_THREADS=1
    python docs/make_figures.py nvs --steps 300  # one recipe, longer
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
DOCS = REPO / "docs"
RECIPES = ("geometry", "nvs", "tracking", "fisheye", "dynamic")
# What the task logs at validation (under <run>/images/), its tiles per row (None: not a per-frame grid), how many
# rows (frames) to keep, how much to enlarge, and the labels (one per tile, or one for the whole image).
FIGURES = {
    "geometry": ("val_examples", 3, 2, 1, ["input", "true depth", "predicted depth"]),
    "nvs": ("val_examples", None, None, 2, ["rows: input views | target views | predicted views"]),
    "tracking": ("val_tracks", None, None, 1, ["tracks on 4 frames: ground truth green, prediction red"]),
    "fisheye": ("val_examples", 4, 2, 1, ["input", "true range", "predicted range", "ray error 0-10 deg"]),
    "dynamic": ("val_examples", 5, 2, 1, ["input", "true depth", "pred. depth", "true mask", "pred. dynamic"]),
}
MAX_BYTES = 150_000


def fit(recipe: str, steps: int, run: Path) -> Path:
    """``vggt-ft fit RECIPE`` for ``steps`` steps, one validation batch at the end, CSV logs; the run folder."""
    from vggt_ft.cli import main

    overrides = {"trainer": {
        "max_steps": steps, "val_check_interval": steps, "check_val_every_n_epoch": None, "limit_val_batches": 1,
        "num_sanity_val_steps": 0, "default_root_dir": str(run),
        "logger": [{"class_path": "lightning.pytorch.loggers.CSVLogger", "init_args": {"save_dir": str(run)}}],
        "callbacks": [{"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                       "init_args": {"dirpath": str(run / "checkpoints"), "save_last": True, "save_top_k": 0}}]}}
    run.mkdir(parents=True, exist_ok=True)
    (run / "figure.yaml").write_text(yaml.safe_dump(overrides))
    if main(["fit", recipe, str(run / "figure.yaml")]) != 0:
        raise SystemExit(f"vggt-ft fit {recipe} failed")
    return run


def logged_image(run: Path, key: str) -> np.ndarray:
    """The last example image the task logged under ``key``, ``[H, W, 3]`` uint8 RGB."""
    images = sorted((run / "images" / key).glob("step*.png"))
    if not images:
        raise SystemExit(f"{run}: the task logged no {key} image")
    return cv2.imread(str(images[-1]))[..., ::-1].copy()


def render_points(points: np.ndarray, colors: np.ndarray, size: int, point_px: int = 2) -> np.ndarray:
    """Points ``[N, 3]`` (frame 0's camera, OpenCV axes) seen from above and to the left of the cloud, looking
    at its median through a pinhole, fitted into ``[size, size, 3]`` (uint8, white background), far points drawn
    first (a painter's algorithm)."""
    canvas = np.full((size, size, 3), 255, np.uint8)
    if not len(points):
        return canvas
    centre = np.median(points, axis=0)
    radius = float(np.percentile(np.linalg.norm(points - centre, axis=-1), 90)) or 1.0
    # The eye: 35 degrees to the left of and 30 degrees above the cloud's centre, as frame 0's camera sees it.
    yaw, pitch = np.radians(35.0), np.radians(30.0)
    direction = np.array([-np.sin(yaw) * np.cos(pitch), -np.sin(pitch), -np.cos(yaw) * np.cos(pitch)])
    eye = centre + 2.5 * radius * direction
    forward = (centre - eye) / np.linalg.norm(centre - eye)
    right = np.cross(forward, np.array([0.0, -1.0, 0.0]))  # OpenCV: up is -y
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    camera = (points - eye) @ np.stack([right, down, forward], 1)
    front = camera[:, 2] > 1e-6
    camera, colors = camera[front], colors[front]
    plane = camera[:, :2] / camera[:, 2:]
    # Fit the 1st-99th percentile box into the canvas (5 % margin), same scale on both axes.
    lo, hi = np.percentile(plane, 1, axis=0), np.percentile(plane, 99, axis=0)
    scale = 0.9 * size / max(float((hi - lo).max()), 1e-9)
    pixels = ((plane - (lo + hi) / 2) * scale + size / 2).astype(int)
    order = np.argsort(-camera[:, 2])
    for (x, y), color in zip(pixels[order], colors[order]):
        if 0 <= x < size and 0 <= y < size:
            canvas[max(y - point_px // 2, 0): y + point_px - point_px // 2,
                   max(x - point_px // 2, 0): x + point_px - point_px // 2] = color
    return canvas


def geometry_cloud(run: Path, size: int) -> np.ndarray:
    """The point cloud ``vggt-ft predict geometry`` writes for the recipe's first validation scene, rendered."""
    import torch
    from plyfile import PlyData

    from vggt_ft.data import SceneConfig, SyntheticScenes
    from vggt_ft.export import load_task
    from vggt_ft.tasks.geometry import GeometryPredictionWriter

    val = yaml.safe_load((REPO / "recipes" / "geometry.yaml").read_text())["data"]["init_args"]["val"]["init_args"]
    scene = SyntheticScenes(1, SceneConfig(**val["cfg_template"]), seed=val["seed"])[0]
    task = load_task(run / "checkpoints" / "last.ckpt").eval()
    with torch.no_grad():
        prediction = task.predict_step({"images": scene["images"][None], "name": ["val0"]}, 0)
    writer = GeometryPredictionWriter(output_dir=str(run / "predictions"), cameras=False, glb=False, maps=False)
    writer.write_scene(run / "predictions", "val0", {k: v[0] for k, v in prediction.items() if k != "names"})
    vertex = PlyData.read(str(run / "predictions" / "val0.ply"))["vertex"].data
    points = np.stack([vertex["x"], vertex["y"], vertex["z"]], -1).astype(np.float64)
    colors = np.stack([vertex["red"], vertex["green"], vertex["blue"]], -1)
    return render_points(points, colors, size)


def caption(image: np.ndarray, labels: list[tuple[str, int, int]]) -> np.ndarray:
    """``image`` under a white band with each ``(text, x, width)`` label centred over its columns."""
    band = np.full((20, image.shape[1], 3), 255, np.uint8)
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.4
    for text, x, width in labels:
        (w, _), _ = cv2.getTextSize(text, font, scale, 1)
        cv2.putText(band, text, (x + max((width - w) // 2, 2), 14), font, scale, (40, 40, 40), 1, cv2.LINE_AA)
    return np.concatenate([band, image], axis=0)


def figure(recipe: str, steps: int, work: Path) -> np.ndarray:
    key, tiles, rows, scale, texts = FIGURES[recipe]
    run = fit(recipe, steps, work / recipe)
    image = logged_image(run, key)
    if tiles is not None:  # a row of tiles per frame; the first frames say enough
        image = image[: rows * (image.shape[1] // tiles)]
    if scale > 1:
        image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    width = image.shape[1] // tiles if tiles else image.shape[1]
    labels = [(text, i * width, width) for i, text in enumerate(texts)]
    if recipe == "geometry":
        cloud = geometry_cloud(run, image.shape[0])
        gap = np.full((image.shape[0], 8, 3), 255, np.uint8)
        labels.append(("predicted point cloud (PLY)", image.shape[1] + 8, cloud.shape[1]))
        image = np.concatenate([image, gap, cloud], axis=1)
    return caption(image, labels)


def write_palette_png(path: Path, image: np.ndarray) -> Path:
    """``image`` as an 8-bit palette PNG (256 colours, no dithering: dots would not compress), atomically."""
    from PIL import Image

    from vggt_ft.io import atomic_write

    palette = Image.fromarray(image).quantize(256, dither=Image.Dither.NONE)
    return atomic_write(path, lambda tmp: palette.save(tmp, format="PNG", optimize=True), suffix=".tmp.png")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("recipes", nargs="*", metavar="RECIPE", help=f"which figures (default: all of "
                                                                         f"{', '.join(RECIPES)})")
    parser.add_argument("--steps", type=int, default=50, help="training steps per recipe (default 50)")
    parser.add_argument("--out", type=Path, default=DOCS, help="output folder (default docs/)")
    args = parser.parse_args(argv)
    unknown = [r for r in args.recipes if r not in RECIPES]
    if unknown or args.steps < 1:
        parser.error(f"recipes are {', '.join(RECIPES)} (got {', '.join(unknown)})" if unknown else "--steps >= 1")
    from vggt_ft.io import write_png

    with tempfile.TemporaryDirectory(prefix="vggt-ft-figures-") as work:
        for recipe in args.recipes or RECIPES:
            start = time.time()
            image = figure(recipe, args.steps, Path(work))
            path = write_png(args.out / f"{recipe}.png", image)
            if path.stat().st_size > MAX_BYTES:  # noisy textures (tracking's video): a 256-colour palette instead
                path = write_palette_png(path, image)
            kb = path.stat().st_size / 1000
            print(f"{path}: {image.shape[1]}x{image.shape[0]}, {kb:.0f} KB, {time.time() - start:.0f} s", flush=True)
            if path.stat().st_size > MAX_BYTES:
                print(f"warning: {path} is over {MAX_BYTES // 1000} KB", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
