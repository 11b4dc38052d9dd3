"""Predictions with a known truth, and the errors they are scored with: what tests/test_colmap_export.py and
benchmarks/colmap_ba.py measure the export and its bundle adjustment on.

:func:`predictions_from_truth` writes a synthetic scene's renders as photos (optionally larger than the model's
input, so the loader's resize is in the path), reads them back through the loader as ``vggt-ft infer`` does, and
saves an ``.npz`` of ``vggt-ft infer``'s fields holding the true depth and the true cameras with controlled noise
on every frame but the first.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from vggt_ft.backbone.images import load_and_preprocess_images

__all__ = ["add_head_tracks", "fisheye_predictions_from_truth", "focal_error", "head_tracks_from_truth",
           "predictions_from_truth", "relative_rotation_error_deg", "relative_translation_error_deg"]


def predictions_from_truth(scene: dict, folder: str | Path, photo_scale: int = 1, pose_deg: float = 0.0,
                           shift: float = 0.0, focal: float = 0.0, seed: int = 0,
                           depth_scale: float = 0.0) -> tuple[Path, np.ndarray, np.ndarray]:
    """``scene``: a :func:`~vggt_ft.data.synthetic.render_scene` dict (pinhole). Frames 1.. get a rotation of
    ``pose_deg`` degrees (normal per axis), a translation of ``shift`` scene units (normal per axis), a focal
    length scaled by ``1 + focal * N(0, 1)`` and a depth map scaled by ``1 + depth_scale * N(0, 1)`` (each frame's
    depth out of scale with the others', as a feed-forward model's per-frame depth is). Returns the npz path and
    the noisy ``extrinsics [S, 3, 4]`` and ``intrinsics [S, 3, 3]`` (input pixels) it holds."""
    folder = Path(folder)
    photos = folder / "photos"
    photos.mkdir(parents=True, exist_ok=True)
    S, _, H, W = scene["images"].shape
    rgb = (scene["images"].permute(0, 2, 3, 1).numpy() * 255 + 0.5).astype(np.uint8)
    for s in range(S):
        big = cv2.resize(rgb[s], (W * photo_scale, H * photo_scale), interpolation=cv2.INTER_CUBIC)
        cv2.imwrite(str(photos / f"{s:03d}.png"), cv2.cvtColor(big, cv2.COLOR_RGB2BGR))
    images, files, maps = load_and_preprocess_images(photos, mode="crop", target_size=W, return_maps=True)
    if images.shape[-2:] != (H, W):
        raise ValueError(f"the scene's {W}x{H} frames come back from the loader as {images.shape[-1]}x"
                         f"{images.shape[-2]}: give a height that is a multiple of 14 and at most the width")
    E, K, rng = _noisy_cameras(scene, pose_deg, shift, focal, seed)
    depth = scene["depth"].numpy().copy()
    conf = 1 + rng.random(depth.shape)
    # Drawn last, so a scene's cameras and confidences do not change with ``depth_scale``.
    depth[1:] *= (1 + depth_scale * rng.normal(size=S - 1))[:, None, None]
    path = folder / "pred.npz"
    np.savez(path, images=images.numpy(), extrinsics=E, intrinsics=K, depth=depth[..., None],
             depth_conf=conf, image_paths=np.array([str(f) for f in files]),
             pixel_maps=np.stack([m.as_array() for m in maps]))
    return path, E, K


def head_tracks_from_truth(scene: dict, query_frames: int = 4, queries_per_frame: int = 256, noise_px: float = 0.3,
                           seed: int = 0):
    """What a track head that tracked perfectly up to ``noise_px`` (normal, per axis, input pixels) would give for
    a pinhole :func:`~vggt_ft.data.synthetic.render_scene` dict: queries on a grid of ``query_frames`` frames, each
    tracked to its true projection in every frame, visible (1) where that frame's true depth there agrees within
    2 %, else 0."""
    from .head_tracks import HeadTracks, _query_frames

    rng = np.random.default_rng(seed)
    world = scene["world_points"].double().numpy()
    E, K = scene["extrinsics"].double().numpy(), scene["intrinsics"].double().numpy()
    depth = scene["depth"].double().numpy()
    S, H, W = depth.shape
    step = max(1, int(np.sqrt(H * W / queries_per_frame)))
    ys, xs = np.mgrid[step // 2:H:step, step // 2:W:step]
    frames, xys, viss = [], [], []
    for a in _query_frames(S, query_frames):
        points = world[a, ys.ravel(), xs.ravel()]
        xy = np.zeros((len(points), S, 2))
        vis = np.zeros((len(points), S))
        for s in range(S):
            camera = points @ E[s, :, :3].T + E[s, :, 3]
            z = camera[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                uv = (camera @ K[s].T)[:, :2] / z[:, None]
            inside = (z > 0) & np.isfinite(uv).all(1) & (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & \
                (uv[:, 1] <= H - 1)
            uv = np.where(inside[:, None], uv, 0.0)
            seen = depth[s, np.rint(uv[:, 1]).astype(int), np.rint(uv[:, 0]).astype(int)]
            vis[:, s] = inside & (np.abs(seen - z) <= 0.02 * z)
            xy[:, s] = uv + (rng.normal(size=uv.shape) * noise_px if s != a else 0.0)
        xy[:, a] = np.stack([xs.ravel(), ys.ravel()], 1)
        frames.append(np.full(len(points), a, np.int64))
        xys.append(np.clip(xy, 0, [W - 1, H - 1]))
        viss.append(vis)
    return HeadTracks(np.concatenate(frames), np.concatenate(xys), np.concatenate(viss))


def add_head_tracks(path: str | Path, tracks) -> None:
    """Add ``tracks`` (:class:`~vggt_ft.colmap.head_tracks.HeadTracks`) to the predictions ``.npz`` at ``path``,
    as ``vggt-ft infer --tracks head`` writes them."""
    with np.load(path, allow_pickle=False) as arrays:
        merged = dict(arrays)
    merged.update(tracks.as_arrays())
    np.savez(path, **merged)


def _noisy_cameras(scene: dict, pose_deg: float, shift: float, focal: float, seed: int):
    rng = np.random.default_rng(seed)
    E = scene["extrinsics"].double().numpy().copy()
    K = scene["intrinsics"].double().numpy().copy()
    for s in range(1, len(E)):
        E[s, :, :3] = cv2.Rodrigues(rng.normal(size=3) * np.deg2rad(pose_deg))[0] @ E[s, :, :3]
        E[s, :, 3] += rng.normal(size=3) * shift
        K[s, :2, :2] *= 1 + focal * rng.normal()
    return E, K, rng


def fisheye_predictions_from_truth(scene: dict, folder: str | Path, pose_deg: float = 0.0, shift: float = 0.0,
                                   focal: float = 0.0, seed: int = 0) -> tuple[Path, np.ndarray, np.ndarray]:
    """As :func:`predictions_from_truth` for a fisheye scene (``SceneConfig(camera="fisheye")``), written as
    ``vggt-ft predict fisheye`` writes its npz (``colors``, ``ray_depth``, ``distortion``, ``ray_valid``, no photo
    files: the input images are the photos)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    E, K, rng = _noisy_cameras(scene, pose_deg, shift, focal, seed)
    ray_depth = scene["ray_depth"].numpy()
    colors = (scene["images"].permute(0, 2, 3, 1).numpy() * 255 + 0.5).astype(np.uint8)
    path = folder / "fisheye.npz"
    np.savez(path, colors=colors, extrinsics=E, intrinsics=K, distortion=scene["distortion"].double().numpy(),
             ray_depth=ray_depth, ray_depth_conf=1 + rng.random(ray_depth.shape), ray_valid=scene["valid"].numpy())
    return path, E, K


def _pairs(n: int):
    return [(i, j) for i in range(n) for j in range(i + 1, n)]


def relative_rotation_error_deg(extrinsics, truth) -> float:
    """Mean over frame pairs of the angle between the predicted and the true relative rotation (degrees): free of
    the world frame a reconstruction is in."""
    errors = []
    for i, j in _pairs(len(truth)):
        Ra = extrinsics[j][:, :3] @ extrinsics[i][:, :3].T
        Rb = truth[j][:, :3] @ truth[i][:, :3].T
        errors.append(np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1))))
    return float(np.mean(errors))


def relative_translation_error_deg(extrinsics, truth) -> float:
    """Mean over frame pairs of the angle between the predicted and the true relative translation directions
    (degrees): free of the world frame and of scale."""
    errors = []
    for i, j in _pairs(len(truth)):
        def direction(E):
            R = E[j][:, :3] @ E[i][:, :3].T
            t = E[j][:, 3] - R @ E[i][:, 3]
            return t / np.linalg.norm(t)

        errors.append(np.degrees(np.arccos(np.clip(direction(extrinsics) @ direction(truth), -1, 1))))
    return float(np.mean(errors))


def focal_error(intrinsics, truth) -> float:
    """Mean relative error of ``fx`` (a fraction)."""
    return float(np.mean([abs(K[0, 0] / T[0, 0] - 1) for K, T in zip(intrinsics, truth)]))
