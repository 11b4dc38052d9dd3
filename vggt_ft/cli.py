"""The ``vggt-ft`` command.

- ``vggt-ft fit|validate|test|predict RECIPE [MORE.yaml ...] [--key.path=value ...]``: LightningCLI on a
  recipe (a built-in name such as ``geometry`` or ``nvs``, or a YAML file); later files and flags override
  earlier ones. Everything LightningCLI offers works (``--print_config``, ``--ckpt_path last``, ...).
- ``vggt-ft export CKPT --out model.safetensors``: a plain VGGT checkpoint from a fine-tuning checkpoint.
- ``vggt-ft infer IMAGES --out preds.npz``: run a VGGT on a folder (or list) of images; writes the arrays, a
  coloured point cloud, camera frusta, a GLB and depth / confidence PNGs (``--out FOLDER``: a scene per folder).
- ``vggt-ft colmap PREDICTIONS --out DIR``: an ``.npz`` of ``vggt-ft infer`` as a COLMAP workspace (``images/``,
  ``sparse/0/``), cameras in the photos' own pixels, optionally bundle-adjusted (``--ba``; :mod:`vggt_ft.colmap`).
- ``vggt-ft view PREDICTIONS``: the reconstruction in the browser (viser): an ``.npz`` of ``vggt-ft infer`` or a
  predictions folder of ``vggt-ft predict geometry|fisheye|dynamic``.
- ``vggt-ft cache info|clean DIR``: a feature cache folder's namespaces (what each was keyed on, entries, bytes);
  remove old namespaces and killed writes' temporaries. ``vggt-ft cache warm RECIPE [MORE.yaml ...] [--key=value
  ...]``: fill a recipe's feature cache before ``vggt-ft fit`` (:mod:`vggt_ft.backbone.cache_tools`).
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from pathlib import Path

import numpy as np
import torch

from vggt_ft.errors import InputError


def infer(args: argparse.Namespace) -> int:
    from vggt_ft.backbone import VGGT, load_and_preprocess_images
    from vggt_ft.scene_outputs import SceneOutputs

    # Everything that can be checked before the model runs: the device, the outputs, the inputs.
    check_device(args.device)
    if args.max_image_pixels is not None:
        from vggt_ft.images import set_max_image_pixels

        set_max_image_pixels(args.max_image_pixels)
    if args.size < 14 or args.size % 14:
        raise ValueError(f"--size must be a positive multiple of 14 (the patch size), got {args.size}")
    if not 0 <= args.conf_percentile < 100:
        raise ValueError(f"--conf-percentile must be in [0, 100), got {args.conf_percentile}")
    if not 0 <= args.merge_ratio <= 1:
        raise ValueError(f"--merge-ratio must be in [0, 1] (the share of mergeable tokens merged), got {args.merge_ratio}")
    outputs = SceneOutputs(ply=args.ply, cameras=args.cameras, glb=args.glb, maps=args.maps,
                           conf_percentile=args.conf_percentile, max_points=args.max_points)
    scenes = infer_scenes(args.images, args.out)
    # The first scene's images before the model is built: a bad file fails in seconds, not after loading VGGT-1B.
    first = load_and_preprocess_images(scenes[0][2], mode=args.mode, target_size=args.size, return_maps=True)
    given = {"intrinsics": args.intrinsics, "poses": args.poses, "depth": args.depth}
    scene_priors = None
    if any(v is not None for v in given.values()) or args.depth_scale is not None:
        from vggt_ft.tasks.priors.inference import read_scene_priors

        if len(scenes) > 1:
            raise ValueError("--intrinsics / --poses / --depth name one scene's images: give --out X.npz (one scene)")
        if args.prior_encoder is None and (args.weights is None or not Path(args.weights).is_file()):
            raise ValueError("priors need the prior encoder of a `vggt-ft fit priors` checkpoint: give --weights the "
                             "file `vggt-ft export` wrote (its <stem>.task.safetensors beside it), or --prior-encoder")
        scene_priors = read_scene_priors(first[1], **given, depth_scale=args.depth_scale)
    if args.colmap is not None:
        if len(scenes) > 1:
            raise ValueError("--colmap writes one COLMAP workspace: give --out X.npz (one scene), not a folder")
        from vggt_ft.colmap.export import check_out

        check_tracks_flag(args)
        check_out(Path(args.colmap), args.overwrite, first[1])
    if args.colmap is None and args.tracks == "head":
        raise ValueError("--tracks head chooses the observations of --colmap's bundle adjustment: give --colmap DIR "
                         "--ba with it")
    head_tracks = args.colmap is not None and args.tracks == "head"
    if head_tracks and scene_priors is not None:
        raise ValueError("--tracks head is not combined with --intrinsics / --poses / --depth; use --tracks photos")
    if args.weights:
        model = VGGT.from_pretrained(args.weights, config=args.config, enable_track=head_tracks)
    else:
        print("vggt-ft: no --weights given: the model has random weights (a smoke test, not predictions)",
              file=sys.stderr)
        model = VGGT(args.config, enable_track=head_tracks)
    model = model.to(args.device).eval()
    if args.merge_ratio > 0:
        from vggt_ft.backbone import TokenMerging

        model.set_token_merging(TokenMerging(args.merge_ratio))
    encoder = None
    if scene_priors is not None:
        from vggt_ft.tasks.priors.inference import load_prior_encoder, prior_encoder_path, priors_batch

        source = args.prior_encoder or prior_encoder_path(args.weights)
        encoder, density = load_prior_encoder(source, model.config.embed_dim, model.config.patch_size)
        missing = [p for p in scene_priors if p not in encoder.priors]
        if missing:
            raise InputError(f"{source}: this prior encoder was trained on {list(encoder.priors)}, not {missing}")
        encoder = encoder.to(args.device)
        prior_batch = priors_batch(first[1], first[2], tuple(first[0].shape[-2:]), scene_priors.get("intrinsics"),
                                   scene_priors.get("pose"), scene_priors.get("depth"), density)
    for i, (folder, name, inputs) in enumerate(scenes):
        images, files, maps = first if i == 0 else load_and_preprocess_images(inputs, mode=args.mode,
                                                                               target_size=args.size, return_maps=True)
        if len(scenes) > 1:
            print(f"scene {i + 1}/{len(scenes)}: {name}", file=sys.stderr)
        label = f"VGGT on {name} ({len(images)} images)"
        extra = None
        with torch.no_grad(), layer_progress(model, label):
            if encoder is None:
                # With --tracks head, the track head's layers too: its tracker runs on them below.
                out = model(images.to(args.device), extra_layers=model.required_layers() if head_tracks else ())
            else:
                from vggt_ft.tasks.priors.inference import predict_with_priors

                out, extra = predict_with_priors(model, encoder, images.to(args.device), prior_batch)
        check_finite_outputs(out, name, args.weights)
        if head_tracks:
            from vggt_ft.colmap.head_tracks import predict_head_tracks
            from vggt_ft.tasks.priors.inference import unit_arrays

            tracks = predict_head_tracks(model, images.to(args.device), out.pop("aggregated_tokens"),
                                         out["depth_conf"][0].cpu().numpy())
            extra = {**unit_arrays(None), **tracks.as_arrays()}
        written = write_inference(folder, name, images, out, outputs, args.points, files=files, maps=maps,
                                  merge_ratio=args.merge_ratio, extra=extra)
        print_written(written)
        print(f"open it in the browser: vggt-ft view {folder / (name + '.npz')}")
        if args.colmap is not None:
            args.predictions, args.out = str(folder / f"{name}.npz"), args.colmap
            colmap(args)
    return 0


def colmap(args: argparse.Namespace) -> int:
    """One workspace for an ``.npz``; for a predictions folder, ``OUT/<scene>/`` per ``.npz`` in it."""
    from vggt_ft.colmap import export_colmap, read_predictions

    source = Path(args.predictions)
    if source.is_dir():
        files = sorted(source.glob("*.npz"))
        if not files:
            raise InputError(f"{source}: no .npz predictions in this folder (expected `vggt-ft predict geometry|"
                             "fisheye` outputs or `vggt-ft infer` npz files)")
        jobs = [(f, Path(args.out) / f.stem) for f in files]
    else:
        jobs = [(source, Path(args.out))]
    check_tracks_flag(args)
    scenes = [(read_predictions(f), out) for f, out in jobs]  # every file checked before anything is written
    if args.tracks == "head":
        from vggt_ft.colmap.head_tracks import require_head_tracks

        for scene, _ in scenes:
            require_head_tracks(scene)
    for scene, out in scenes:
        report = export_colmap(scene, out, camera_model=args.camera_model, shared_camera=args.shared_camera,
                               conf_percentile=args.colmap_conf_percentile, max_points=args.colmap_max_points,
                               mask_dir=args.mask_dir, ba=args.ba, refine_distortion=args.refine_distortion,
                               text=args.text, overwrite=args.overwrite, tracks=args.tracks)
        if report.pixels_past_85_deg:
            print(f"vggt-ft colmap: {scene.source.name}: {report.pixels_past_85_deg} pixels see 85 degrees or more "
                  "from the optical axis (COLMAP's OPENCV_FISHEYE has no pixel past 90, and is ill-conditioned near "
                  "it): they give no point",
                  file=sys.stderr)
        if report.bundle:
            b = report.bundle
            print(f"bundle adjustment over tracks {'of the track head' if b['tracks'] == 'head' else 'matched on the photos'}: "
                  f"reprojection error {b['error_before_px']:.3f} -> {b['error_after_px']:.3f} px; "
                  f"kept {b['observations_after']} of {b['observations_before']} observations, {b['points_after']} "
                  f"of {b['points_before']} points ({b['observations_retriangulated']} observations re-triangulated)")
            if b["photos_not_adjusted"]:
                print(f"vggt-ft colmap: {scene.source.name}: {len(b['photos_not_adjusted'])} photos kept too few "
                      f"observations in every round to be adjusted, and keep their predicted pose: "
                      f"{', '.join(b['photos_not_adjusted'])}", file=sys.stderr)
        print(f"wrote {report.out}/sparse/0 ({report.num_images} images, {report.num_points} points, "
              f"{report.num_observations} observations) and {report.out}/images/")
    return 0


def check_tracks_flag(args: argparse.Namespace) -> None:
    if args.tracks == "head" and not args.ba:
        raise ValueError("--tracks head chooses bundle adjustment's observations: give --ba with it")


def add_colmap_arguments(p: argparse.ArgumentParser, prefix: str = "") -> None:
    """The export's options, shared by ``vggt-ft colmap`` and ``vggt-ft infer --colmap``."""
    from vggt_ft.colmap import CAMERA_MODELS
    from vggt_ft.colmap.export import TRACK_SOURCES

    p.add_argument("--camera-model", default=None, choices=CAMERA_MODELS,
                   help="COLMAP camera model (default PINHOLE, OPENCV_FISHEYE for `predict fisheye` outputs; "
                        "SIMPLE_RADIAL and OPENCV start with zero distortion)")
    p.add_argument("--shared-camera", action="store_true", help="one camera for every photo (photos of one size)")
    p.add_argument(f"--{prefix}conf-percentile", dest="colmap_conf_percentile", type=float, default=50.0,
                   help="points above this percentile of the scene's depth confidence, in [0, 100) (default 50)")
    p.add_argument(f"--{prefix}max-points", dest="colmap_max_points", type=_positive_int_or_none, default=200_000,
                   help="cap on the model's points without --ba, drawn uniformly ('none': no cap; default 200000)")
    p.add_argument("--mask-dir", default=None,
                   help="masks named <image name>.png or <image stem>.png, the photo's size; zero = no point there")
    p.add_argument("--ba", action="store_true",
                   help="bundle-adjust poses, focal lengths and points over tracks matched on the photos (pycolmap)")
    p.add_argument("--refine-distortion", action="store_true",
                   help="with --ba: fit the camera model's distortion too (SIMPLE_RADIAL, OPENCV)")
    p.add_argument("--tracks", default="photos", choices=TRACK_SOURCES,
                   help="with --ba, where the observations come from: 'photos' (default) matches each photo's "
                        "corners in the others (Lucas-Kanade from the predicted reprojection); 'head' takes VGGT's "
                        "track head's (`infer` runs it; the weights need its tracker), for a fine-tuned head")
    p.add_argument("--text", action="store_true", help="write the .txt model beside the .bin one")


def check_finite_outputs(out: dict, scene: str, weights: str | None) -> None:
    """Cameras and depth a model predicted are finite before anything is written: with ``weights`` an error
    naming what is not (NaN weights give NaN everywhere), without (random init: a smoke test, whose focal
    lengths are often infinite) a warning."""
    from vggt_ft.errors import InputError

    bad = []
    for key in ("pose_enc", "depth", "world_points"):
        value = out.get(key)
        if isinstance(value, torch.Tensor) and not torch.isfinite(value).all():
            frames = (~torch.isfinite(value)).flatten(2).any(-1)[0] if value.ndim > 2 else None
            share = f"{int(frames.sum())} of {frames.numel()} frames" if frames is not None else "some values"
            bad.append(f"{key} ({share})")
    if not bad:
        return
    what = f"the model's outputs for {scene} are non-finite (NaN or infinity): {', '.join(bad)}"
    if weights:
        raise InputError(f"{what}; are the weights {weights} finite and of this config? Nothing was written")
    print(f"vggt-ft: {what}: random weights predict no usable cameras", file=sys.stderr)


def print_written(written: list[Path]) -> None:
    """Each file, but the per-frame PNGs as one line per folder."""
    pngs: dict[Path, int] = {}
    for path in written:
        if path.suffix == ".png":
            pngs[path.parent] = pngs.get(path.parent, 0) + 1
        else:
            print(f"wrote {path}")
    for folder, count in pngs.items():
        print(f"wrote {count} PNGs (depth, confidence) in {folder}/")


def infer_scenes(inputs: list[str], out: str) -> list[tuple[Path, str, object]]:
    """``(folder, name, images)`` per scene: ``--out X.npz`` makes all inputs one scene ``X`` (a folder of
    images, or image files); ``--out FOLDER`` makes each input folder a scene named after it."""
    from vggt_ft.lightning_cli import check_writable_dir
    from vggt_ft.scene_outputs import SCENE_STEMS, OutputNames

    path = Path(out)
    if path.suffix == ".npz":
        check_out_file(out, ".npz")
        scenes = [(path.parent, path.stem, inputs[0] if len(inputs) == 1 else inputs)]
        check_outputs_outside_inputs(scenes, inputs, out)
        return scenes
    if path.suffix:
        raise ValueError(f"--out must be a file ending in .npz (one scene) or a folder (a scene per input folder), "
                         f"got {out}")
    not_folders = [p for p in inputs if not Path(p).is_dir()]
    if not_folders:
        raise ValueError(f"--out {out} is a folder, so every input must be a folder of images (one scene each); "
                         f"not a folder: {', '.join(not_folders[:5])}")
    # The predict writers' rule: the same name twice, names that differ only in case, or a + a_cameras are refused.
    names = OutputNames(SCENE_STEMS).claim([Path(p).resolve().name for p in inputs], folder=path)
    check_writable_dir(path, "--out folder")
    scenes = [(path, name, folder) for name, folder in zip(names, inputs)]
    check_outputs_outside_inputs(scenes, inputs, out)
    return scenes


def check_outputs_outside_inputs(scenes: list[tuple[Path, str, object]], inputs: list[str], out: str) -> None:
    """No output of ``vggt-ft infer`` (a scene's files, or the folder of its depth / confidence PNGs) lands inside
    an input folder: a later run would read those PNGs as photos."""
    from vggt_ft.errors import OutputError

    folders = [Path(p).resolve() for p in inputs if Path(p).is_dir()]
    # Images given as files: their folder must not receive the PNGs (it may hold more photos, a later run reads it).
    parents = [Path(p).resolve().parent for p in inputs if not Path(p).is_dir()]
    for folder, name, _ in scenes:
        # Every file goes to folder/<name>.* and the PNGs to folder/<name>/.
        maps = folder.resolve() / name
        for target in (folder.resolve() / f"{name}.npz", maps):
            for source in folders:
                if target == source or source in target.parents:
                    raise OutputError(f"--out {out} would write {target} inside the input folder {source}; choose an "
                                      "--out outside the inputs")
        if maps in parents:
            raise OutputError(f"--out {out} would write its depth and confidence PNGs into {maps}, the folder of the "
                              "input images; choose an --out outside it")


def write_inference(folder: Path, name: str, images: torch.Tensor, out: dict, outputs,
                    points_from: str = "depth", files: list[Path] | None = None, maps: list | None = None,
                    merge_ratio: float = 0.0, extra: dict[str, np.ndarray] | None = None) -> list[Path]:
    """One scene's ``vggt-ft infer`` files (:class:`~vggt_ft.scene_outputs.SceneOutputs`): ``<name>.npz`` with
    ``images [S, 3, H, W]`` (the model's input, [0, 1]), ``extrinsics [S, 3, 4]`` (OpenCV camera-from-world,
    frame 0's camera), ``intrinsics [S, 3, 3]``, ``pose_enc [S, 9]``, ``depth [S, H, W, 1]``, ``depth_conf``,
    ``world_points [S, H, W, 3]``, ``world_points_conf``, and where given ``image_paths [S]`` (the photos, absolute)
    and ``pixel_maps [S, 6]`` (:meth:`~vggt_ft.backbone.PixelMap.as_array`: each photo's pixels -> the input's),
    and ``token_merge_ratio`` (a scalar) when the predictions come from merged global attention; ``extra``'s arrays
    (what priors were given, each output's unit: :mod:`vggt_ft.tasks.priors.inference`; without, the units are
    ``normalised`` and the frame ``first camera``; with ``--tracks head`` also the track head's tracks,
    :class:`~vggt_ft.colmap.head_tracks.HeadTracks`); the point cloud from depth and cameras (or the point map),
    frusta, GLB and depth / confidence PNGs beside it."""
    from vggt_ft.tasks.priors.inference import unit_arrays
    from vggt_ft.backbone import pose_encoding_to_extri_intri
    from vggt_ft.scene_outputs import depth_points, images_to_uint8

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
    if files is not None and maps is not None:
        arrays["image_paths"] = np.array([str(Path(f).resolve()) for f in files])
        arrays["pixel_maps"] = np.stack([m.as_array() for m in maps])
    if merge_ratio > 0:
        arrays["token_merge_ratio"] = np.array(merge_ratio, dtype=np.float32)
    arrays.update(extra if extra is not None else unit_arrays(None))
    if points_from == "depth":
        points = depth_points(arrays["depth"], arrays["extrinsics"], arrays["intrinsics"])
        conf = arrays["depth_conf"]
    else:
        points, conf = arrays["world_points"], arrays["world_points_conf"]
    return outputs.write(folder, name, arrays, points=points, conf=conf, colors=images_to_uint8(images),
                         pinhole=(arrays["extrinsics"], arrays["intrinsics"]))


class layer_progress:
    """A progress bar over a VGGT forward pass: one tick per aggregator block and per head (forward hooks), so a
    long pass (VGGT-1B on many images, on a CPU) shows where it is."""

    def __init__(self, model: torch.nn.Module, label: str) -> None:
        self.model, self.label = model, label

    def __enter__(self):
        from tqdm.auto import tqdm

        modules = [*self.model.aggregator.frame_blocks, *self.model.aggregator.global_blocks]
        modules += [getattr(self.model, head) for head in ("camera_head", "depth_head", "point_head")
                    if getattr(self.model, head, None) is not None]
        self.bar = tqdm(total=len(modules), desc=self.label, unit="layer", file=sys.stderr, leave=True)
        self.hooks = [m.register_forward_hook(self._tick) for m in modules]
        return self.bar

    def _tick(self, *_) -> None:
        self.bar.update(1)  # returns None: a hook's return value would replace the module's output

    def __exit__(self, *exc) -> None:
        for hook in self.hooks:
            hook.remove()
        self.bar.close()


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
    # Listed for --help; main() hands these to LightningCLI before argparse sees them.
    for command, what in LIGHTNING_HELP.items():
        sub.add_parser(command, help=what, add_help=False)
    p = sub.add_parser("infer", help="predict cameras, depth and points for a set of images",
                       description="Run VGGT on images; writes <name>.npz and beside it a coloured point cloud "
                                   "(<name>.ply), camera frusta (<name>_cameras.ply), both in <name>.glb, and "
                                   "depth / confidence PNGs (<name>/depth_*.png). Open them with `vggt-ft view`.")
    p.add_argument("images", nargs="+", help="a folder of images, or image files; with --out FOLDER, folders "
                                             "(one scene each)")
    p.add_argument("--out", required=True, help="output .npz (one scene), or a folder (one scene per input folder)")
    p.add_argument("--config", default=None,
                   help="backbone preset (vggt-1b, small, tiny) or config file (default: the <stem>.config.json "
                        "beside the weights, as `vggt-ft export` writes it, else vggt-1b)")
    p.add_argument("--weights", default=None,
                   help="checkpoint file / folder, weights the package ships (tiny-synthetic: the tiny VGGT trained "
                        "on synthetic scenes), or a Hub id such as facebook/VGGT-1B")
    p.add_argument("--mode", default="crop", choices=["crop", "pad"], help="image preprocessing")
    p.add_argument("--size", type=int, default=518, help="target width (crop) or longest side (pad), multiple of 14")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--max-image-pixels", type=int, default=None,
                   help="refuse images whose header declares more pixels than this (default 100 megapixels, or "
                        "VGGT_FT_MAX_IMAGE_PIXELS), before decoding them")
    p.add_argument("--conf-percentile", type=float, default=50.0,
                   help="drop points whose confidence is at or below this percentile of the scene's, in [0, 100) "
                        "(default 50, as VGGT's demo)")
    p.add_argument("--max-points", type=_positive_int_or_none, default=2_000_000,
                   help="cap on the point cloud's size, drawn uniformly ('none': no cap)")
    p.add_argument("--points", default="depth", choices=["depth", "point_map"],
                   help="the cloud from depth unprojected with the predicted cameras (default) or the point head")
    p.add_argument("--merge-ratio", type=float, default=0.0,
                   help="FastVGGT token merging in global attention for long sequences: the share in [0, 1] of "
                        "non-reference frames' mergeable patch tokens merged (1: FastVGGT's setting; default 0: exact "
                        "attention); written to the npz as token_merge_ratio")
    p.add_argument("--intrinsics", default=None, metavar="FILE",
                   help="known cameras of some or all images, in the photos' pixels: a COLMAP model folder, a JSON "
                        "(one 3x3 matrix, a list, or an object by image name) or a text file of 3x3 rows; needs "
                        "--weights from `vggt-ft export` of a priors checkpoint (vggt_ft.tasks.priors.files)")
    p.add_argument("--poses", default=None, metavar="FILE",
                   help="known poses: a COLMAP model folder, a TUM trajectory (name tx ty tz qx qy qz qw, "
                        "world-from-camera) or a JSON of OpenCV camera-from-world 3x4 / 4x4 matrices; the outputs "
                        "are then in the poses' world frame")
    p.add_argument("--depth", default=None, metavar="DIR",
                   help="known z-depth: <image stem>.npy (float) or .png (16-bit, with --depth-scale) per image; "
                        "given at the pixel density the encoder was trained at, and the outputs are then in its unit")
    p.add_argument("--depth-scale", type=float, default=None,
                   help="metres per unit of --depth's files (0.001 for millimetre PNGs; .npy default 1)")
    p.add_argument("--prior-encoder", default=None, metavar="FILE",
                   help="the prior encoder (default: <weights stem>.task.safetensors beside --weights)")
    for flag, what in (("ply", "the point cloud PLY"), ("cameras", "the camera frusta PLY"), ("glb", "the GLB"),
                       ("maps", "the depth / confidence PNGs")):
        p.add_argument(f"--{flag}", action=argparse.BooleanOptionalAction, default=True, help=f"write {what}")
    p.add_argument("--colmap", default=None, metavar="DIR",
                   help="also write the scene as a COLMAP workspace in DIR (as `vggt-ft colmap` does)")
    p.add_argument("--overwrite", action="store_true", help="with --colmap: replace DIR's images/ and sparse/")
    add_colmap_arguments(p, prefix="colmap-")
    p.set_defaults(func=infer)
    p = sub.add_parser("colmap", help="write predictions as a COLMAP workspace (optionally bundle-adjusted)",
                       description="Predictions (an .npz of `vggt-ft infer` or `predict geometry|fisheye`) as "
                                   "DIR/images/ (the photos at their own size) and "
                                   "DIR/sparse/0/{cameras,images,points3D}.bin, cameras in the photos' pixels.")
    p.add_argument("predictions", help="an .npz of `vggt-ft infer` or `predict geometry|fisheye`, or a folder of "
                                       "them (one workspace per scene: OUT/<scene>/)")
    p.add_argument("--out", required=True, help="the workspace folder")
    p.add_argument("--overwrite", action="store_true", help="replace the folder's images/ and sparse/")
    add_colmap_arguments(p)
    p.set_defaults(func=colmap)
    p = sub.add_parser("view", help="open predictions in the browser (viser): points, cameras, confidence, frames",
                       description="Serve a reconstruction to the browser: an .npz of `vggt-ft infer`, or a "
                                   "predictions folder of `vggt-ft predict geometry|fisheye|dynamic`. Ctrl-C stops.")
    p.add_argument("predictions", help="an .npz file or a folder of them")
    p.add_argument("--port", type=int, default=8080, help="the port to listen on (default 8080)")
    p.add_argument("--host", default="127.0.0.1",
                   help="the address to listen on (default 127.0.0.1, this machine; 0.0.0.0 for the network)")
    p.add_argument("--conf-percentile", type=float, default=50.0, help="the confidence slider's start, in [0, 100)")
    p.add_argument("--max-points", type=int, default=1_000_000, help="points sent to the browser per scene")
    p.add_argument("--points", default="depth", choices=["depth", "point_map"],
                   help="points from depth and cameras (default) or from the point head")
    p.set_defaults(func=view)
    p = sub.add_parser("export", help="write a fine-tuning checkpoint as a plain VGGT state dict (.safetensors)")
    p.add_argument("checkpoint", help="a Lightning checkpoint written by vggt-ft fit")
    p.add_argument("--out", required=True, help="output .safetensors (task-only heads go to <out stem>.task.safetensors)")
    p.add_argument("--weights", default=None,
                   help="the backbone's weights file (default: the one the checkpoint was trained from; a checkpoint "
                        "that leaves out frozen tensors checks it by SHA-256)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace existing output files (never an input: the checkpoint or a weights file)")
    p.set_defaults(func=export)
    add_cache_parser(sub)
    return parser


def add_cache_parser(sub) -> None:
    p = sub.add_parser("cache", help="inspect, clean or warm a feature cache folder (backbone.cache.dir)",
                       description="The disk cache of a frozen backbone's outputs (backbone.init_args.cache): one "
                                   "namespace folder per weights / config / dtype / device, one file per sample.")
    actions = p.add_subparsers(dest="cache_command", required=True)
    q = actions.add_parser("info", help="each namespace: what it was keyed on, entries, bytes; the total")
    q.add_argument("dir", help="the cache folder (backbone.init_args.cache.dir)")
    q.set_defaults(func=cache_info, command="cache info")
    q = actions.add_parser("clean", help="remove whole namespaces and the temporaries of killed writes",
                           description="Remove whole namespaces (all files of one weights / config / dtype / device) "
                                       "and, everywhere, the temporary files of writes that were killed. Without "
                                       "--keep-newest, --namespace or --all only the temporaries go. Only files of "
                                       "the cache's own layout are deleted.")
    q.add_argument("dir", help="the cache folder (backbone.init_args.cache.dir)")
    which = q.add_mutually_exclusive_group()
    which.add_argument("--keep-newest", type=int, metavar="N",
                       help="keep the N most recently written namespaces, remove the others")
    which.add_argument("--namespace", nargs="+", default=[], metavar="PREFIX",
                       help="remove these namespaces (a prefix of each folder name, as `cache info` lists them)")
    which.add_argument("--all", action="store_true", help="remove every namespace")
    q.add_argument("--dry-run", action="store_true", help="print what would be removed, remove nothing")
    q.set_defaults(func=cache_clean, command="cache clean")
    q = actions.add_parser("warm", help="fill a recipe's feature cache before training",
                           description="Build the recipe as `vggt-ft fit` does (same files and flags), then run the "
                                       "task's forward pass without gradients over one epoch of its training data and "
                                       "its validation batches, on the trainer's device and precision, so the first "
                                       "epoch of `vggt-ft fit` with the same arguments reads every sample from disk. "
                                       "One process; the task's heads run too (forward only), since the task decides "
                                       "what the backbone sees. A dataset declaring feature_cache_variants = N gets "
                                       "epoch 0's variant; training caches the others as it meets them.")
    q.add_argument("recipe", nargs=argparse.REMAINDER, metavar="RECIPE [MORE.yaml ...] [--key=value ...]",
                   help="the arguments `vggt-ft fit` would get")
    q.set_defaults(func=cache_warm, command="cache warm")


def cache_info(args: argparse.Namespace) -> int:
    from vggt_ft.backbone.cache_tools import cache_info as lines

    print("\n".join(lines(args.dir)))
    return 0


def cache_clean(args: argparse.Namespace) -> int:
    from vggt_ft.backbone.cache_tools import clean_cache

    report = clean_cache(args.dir, keep_newest=args.keep_newest, prefixes=args.namespace, remove_all=args.all,
                         dry_run=args.dry_run)
    print("\n".join(report.lines()))
    return 0


def cache_warm(args: argparse.Namespace) -> int:
    from lightning.pytorch.utilities.model_helpers import is_overridden

    from vggt_ft.backbone.cache import check_dataset
    from vggt_ft.backbone.cache_tools import warm
    from vggt_ft.lightning_cli import build_lightning, recipe_paths

    if not args.recipe or args.recipe[0].startswith("-"):
        raise ValueError("give a recipe: vggt-ft cache warm RECIPE [MORE.yaml ...] [--key=value ...], the arguments "
                         "of the vggt-ft fit it prepares")
    argv = expand_recipes(["warm", *args.recipe])[1:]
    # run=False: the recipe built as `vggt-ft fit` builds it (seeded alike, so random-init weights are the same
    # ones and give the same namespace), without running anything.
    cli = build_lightning(argv, command="cache warm", run=False)
    if cli is None:
        return 2
    task, data, trainer = cli.model, cli.datamodule, cli.trainer
    cache = getattr(getattr(task, "backbone", None), "feature_cache", None)
    if cache is None:
        raise ValueError(f"the recipe ({', '.join(recipe_paths(argv))}) has no feature cache: set "
                         "model.init_args.backbone.init_args.cache (e.g. layer configs/cache/tracking-frozen.yaml)")
    # What training's first epoch sees: the trainer's device and precision (autocast is part of every namespace),
    # the data module's loaders unsharded (one process covers every rank's samples: entries are per sample).
    device = trainer.strategy.root_device
    precision = trainer.precision_plugin
    task = precision.convert_module(task).to(device)
    data.prepare_data()
    data.setup("fit")
    train = data.train_dataloader()
    train_set = getattr(data, "train_set", None)
    check_dataset(train.dataset if train_set is None else train_set)  # as fit refuses items that change per epoch
    world = trainer.world_size  # the limits count each rank's batches
    passes = [("train", train, _batch_limit(trainer.limit_train_batches, train, world))]
    if is_overridden("val_dataloader", data) and getattr(data, "val_set", True) is not None:
        val = data.val_dataloader()
        passes.append(("val", val, _batch_limit(trainer.limit_val_batches, val, world)))

    def step(batch, stage: str) -> None:
        task.train(stage == "train")
        batch = task._apply_batch_transfer_handler(task._on_before_batch_transfer(batch, 0), device, 0)
        with torch.no_grad(), precision.forward_context():
            task.compute_loss(batch, stage)

    for line in warm(cache, passes, step):
        print(line)
    print(f"{cache.directory}: {cache.folder_bytes():,} bytes of entries; `vggt-ft fit` with the same arguments "
          "reads them back from its first epoch")
    return 0


def _batch_limit(limit: int | float, loader, world: int = 1) -> int | None:
    """The batches of the unsharded ``loader`` that ``world`` ranks run together under ``trainer.limit_*_batches``
    (an int: that many per rank; a float: that fraction of the epoch); ``None``: all (a loader without a length).

    SceneDataModule gives rank r every world-th scene, so the first ``limit`` batches of each rank are the first
    ``limit * world`` of the whole.
    """
    try:
        total = len(loader)
    except TypeError:
        return None if limit else 0
    if isinstance(limit, float):
        return total if limit == 1.0 else int(total * limit)
    return min(int(limit) * world, total)


def view(args: argparse.Namespace) -> int:
    from vggt_ft.viewer import Viewer, find_scenes

    if not 0 < args.port < 65536:
        raise ValueError(f"--port must be in 1..65535, got {args.port}")
    paths = find_scenes(args.predictions)
    viewer = Viewer(paths, host=args.host, port=args.port, conf_percentile=args.conf_percentile,
                    max_points=args.max_points, points_from=args.points)
    # A process started in the background by a non-interactive shell inherits SIGINT as ignored: Ctrl-C (or
    # kill -INT) must stop the viewer all the same.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    print(f"vggt-ft view: {len(paths)} scene(s) from {args.predictions} at {viewer.url} (Ctrl-C stops)", flush=True)
    viewer.serve_forever()
    return 0


def _positive_int_or_none(text: str) -> int | None:
    if text.lower() == "none":
        return None
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1 or 'none', got {text}")
    return value


def export(args: argparse.Namespace) -> int:
    from tqdm.auto import tqdm

    from vggt_ft.export import check_outputs, export_paths, export_task, load_task, recorded_inputs

    check_out_file(args.out, ".safetensors")
    # The inputs known before loading (the checkpoint, --weights); export_task checks the rest before it writes.
    inputs = [Path(p) for p in (args.checkpoint, args.weights) if p]
    paths = export_paths(args.out)  # the task-only file waits for the task: export_task checks it if it writes one
    check_outputs([paths["vggt"], paths["config"]], inputs + recorded_inputs(args.checkpoint), overwrite=args.overwrite)
    # Reading a VGGT-1B checkpoint and writing 5 GB take minutes: a bar over the two steps says which one runs.
    with tqdm(total=2, desc=f"reading {Path(args.checkpoint).name}", unit="step", file=sys.stderr) as bar:
        task = load_task(args.checkpoint, weights=args.weights)
        bar.update(1)
        bar.set_description(f"writing {Path(args.out).name}")
        written = export_task(task, args.out, source=str(args.checkpoint), overwrite=args.overwrite)
        bar.update(1)
    for kind, path in written.items():
        print(f"{kind:8s} {path}")
    return 0


LIGHTNING_HELP = {"fit": "train a recipe (a built-in name or a YAML file)",
                  "validate": "a recipe's validation metrics of a checkpoint (--ckpt_path)",
                  "test": "a recipe's test metrics of a checkpoint (--ckpt_path)",
                  "predict": "a recipe's predictions of a checkpoint (--ckpt_path), into <run>/predictions"}
LIGHTNING_COMMANDS = tuple(LIGHTNING_HELP)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in LIGHTNING_COMMANDS:
        from vggt_ft.lightning_cli import run_lightning

        if len(argv) == 1 or (len(argv) > 1 and argv[1] in ("-h", "--help")):
            print(f"built-in recipes: {', '.join(builtin_recipes())} (or any YAML file); e.g. vggt-ft {argv[0]} nvs "
                  "--help shows every option of a recipe\n")
        # --overwrite is ours, not LightningCLI's: fit may start over in a run folder holding an earlier run.
        overwrite = argv[0] == "fit" and "--overwrite" in argv
        argv = [a for a in argv if not (overwrite and a == "--overwrite")]
        try:
            argv = expand_recipes(argv)
        except (FileNotFoundError, ValueError) as err:
            print(f"vggt-ft {argv[0]}: error: {err}", file=sys.stderr)
            return 2
        return run_lightning(argv, overwrite=overwrite)
    from vggt_ft.errors import VggtFtError

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (VggtFtError, ValueError, OSError) as err:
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


# A recipe or preset is a few kB of YAML: these bound what one may cost to read (a 50 MB file parses for minutes,
# and a few lines of nested aliases expand to 10^9 nodes where jsonargparse copies them).
MAX_RECIPE_BYTES = 1 << 20
MAX_RECIPE_NODES = 100_000


def _expanded_nodes(root) -> int:
    """The number of YAML nodes ``root`` stands for once every alias is expanded (a shared node counted once per
    reference, as a consumer copying the data builds it; a node that contains itself counts as unbounded)."""
    import yaml

    def children(node) -> list:
        if isinstance(node, yaml.SequenceNode):
            return list(node.value)
        if isinstance(node, yaml.MappingNode):
            return [n for pair in node.value for n in pair]
        return []

    if root is None:
        return 0
    unbounded = 1 << 62
    sizes: dict[int, int] = {}
    pending: set[int] = set()
    stack = [(root, False)]
    while stack:  # post-order without recursion: a deeply nested file must not exhaust Python's stack
        node, expanded = stack.pop()
        if expanded:
            pending.discard(id(node))
            sizes[id(node)] = min(1 + sum(sizes[id(c)] for c in children(node)), unbounded)
            continue
        if id(node) in sizes:
            continue
        if id(node) in pending:
            return unbounded  # an alias to one of its own ancestors
        pending.add(id(node))
        stack.append((node, True))
        stack += [(c, False) for c in children(node) if id(c) not in sizes]
    return sizes[id(root)]


def check_yaml(path: Path) -> None:
    """A recipe's YAML syntax, with the file, line and column (jsonargparse would say ``<unicode string>``)."""
    import yaml

    if not path.is_file():
        raise InputError(f"{path}: not a regular file (a recipe or preset is a YAML file)")
    size = path.stat().st_size
    if size > MAX_RECIPE_BYTES:
        raise InputError(f"{path}: {size:,} bytes, above the {MAX_RECIPE_BYTES:,} a recipe or preset may have (they "
                         "are a few kB): not read")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"{path}: cannot be read as a YAML text file: {err}") from None
    try:
        nodes = _expanded_nodes(yaml.compose(text, Loader=yaml.SafeLoader))
        if nodes > MAX_RECIPE_NODES:
            raise InputError(f"{path}: its aliases expand to {nodes:,} YAML nodes, above the {MAX_RECIPE_NODES:,} a "
                             "recipe may have (a 'billion laughs' file?): not read")
        data = yaml.safe_load(text)
    except RecursionError:
        raise InputError(f"{path}: nested too deeply to be a recipe") from None
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f"{path}:{mark.line + 1}:{mark.column + 1}" if mark is not None else str(path)
        problem = getattr(err, "problem", None) or str(err).splitlines()[0]
        raise InputError(f"{where}: YAML syntax error: {problem}") from None
    if data is not None and not isinstance(data, dict):
        raise InputError(f"{path}: a recipe must be a YAML mapping (model, data, trainer), got a "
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
