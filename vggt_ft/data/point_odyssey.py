"""PointOdyssey sequences (moving, deforming scenes with long 3D tracks) as dynamic fine-tuning scenes.

Layout (the v1.1 / v1.2 release, as PIPs++'s ``datasets/pointodysseydataset*.py`` (aharley/pips2) reads it)::

    <root>/<split>/<seq>/rgbs/rgb_XXXXX.jpg       frame t is rgb_{t:05d}.jpg, t from 0
                         depths/depth_XXXXX.png   uint16
                         masks/mask_XXXXX.png     instance segmentation (optional here)
                         anno.npz                 trajs_2d [T, N, 2], trajs_3d [T, N, 3], visibs [T, N],
                                                  valids [T, N], intrinsics [T, 3, 3], extrinsics [T, 4, 4]
                         info.npz                 array shapes (not needed: anno.npz's headers are read instead)

The generator's own output (y-zheng18/point_odyssey ``utils/gen_tracking.py`` / ``gen_tracking_indoor.py``; PIPs++'s
loaders before v1.2 read it for the earlier releases) is ``annotations.npz`` with ``visibilities [T, N]`` (0 hidden,
1 visible, 2 invalid) instead of ``visibs`` / ``valids``; it is read too (``anno.npz`` wins when both exist).

Decode rules and where they come from:

- depth: ``metres = v / 65535 * 1000`` (gen_tracking*.py writes ``clip(depth, 0, 1000) * 65535 / 1000`` as uint16;
  utils/reprojection.py and the PIPs++ loaders decode it so). It is Blender Cycles' z-depth (reprojection.py
  unprojects it as ``depth * K^-1 [u, v, 1]``; the generator's visibility test compares it with camera z).
  ``v == 0`` and ``v == 65535`` (clipped at 1000 m: sky) are invalid.
- extrinsics: world-to-camera ``[4, 4]`` in OpenCV axes, i.e. camera-from-world: gen_tracking*.py stores
  ``R3 @ R2 @ inverse(matrix_world) @ R1`` (Blender's camera axes flipped to x right, y down, z forward) and
  projects ``K @ (RT @ X)``; reprojection.py does the same, PIPs++ calls the array ``cams_T_world``.
- trajs_3d are world points (gen_tracking*.py saves the sampled world points; reprojection.py and PIPs++'s 3D loader
  apply the extrinsics to them), trajs_2d their projections ``K @ RT @ X`` (same file, before the float16 cast).
- intrinsics: Blender's ``get_calibration_matrix_K_from_blender`` (render_human.py): ``fx = fy = W / 2 / tan(fov /
  2)``, ``cx = W / 2``, ``cy = H / 2``: the optical axis meets the image centre, which is ``W / 2`` from the left
  edge, so pixel corners are integers. Into vggt-ft's pixel-centre convention the principal point moves by -0.5,
  and so do trajs_2d (they are ``K @ ...`` with the same K; the generator's visibility test counts ``0 <= u < W`` as
  inside, the corner convention): ``tracks = trajs_2d - 0.5``. reprojection.py's
  ``inverse_projection`` puts integer pixel indices through ``K^-1`` as they are, half a pixel off; it is a
  visualisation and is not followed. The loader requires ``|cx - W / 2|, |cy - H / 2| <= 1``.
- float16 arrays (the generator casts everything to float16): non-finite entries make a track invalid at that frame;
  a camera that is not finite, not a pinhole matrix, or not rigid (rotation off orthonormal by more than 0.01, the
  float16 noise is about 1e-3) is a ``ValueError`` naming the file and frame. Rotations are re-orthonormalised.
- v1.2's ``valids`` may be true where trajs_2d is NaN / inf (PIPs++: "some data is valid in 3d but invalid in 2d"):
  ``track_valid = valids & finite(trajs_2d) & finite(trajs_3d)`` (old files: ``visibilities`` 0 or 1; the
  generator writes 2 for points behind the camera or beyond 1000 m), and in front of the camera.
- v1.0's annotations.npz used other cameras (reprojection.py: ``R2 @ extrinsics @ R1`` and a mirrored ``u``).
  With ``verify`` (default) every loaded frame checks that its cameras reproject the visible tracks' trajs_3d onto
  trajs_2d (median error <= 2 px, loose for float16) and that the depth map agrees with their camera z (median
  relative error <= 5 %); a file in another camera convention (v1.0's, say) is a ``ValueError`` saying so. Smaller
  offsets pass (trajs_2d in another pixel convention than the cameras: 0.71 px), and an offset that the cameras
  and trajs_2d share (they come from one K) cannot show at all: the ``- 0.5`` rests on the generator's code above.

Dynamic mask: PointOdyssey has no per-pixel motion mask; ``masks/`` holds instance segmentation (Cryptomatte
objects, render_*.py; characters, objects and the static environment alike). With ``dynamic_mask="tracks"`` each
instance is labelled by the tracks on it: a track moves when its world position spans more than
``motion_threshold`` metres (the diagonal of its bounding box over 32 frames spread over the whole sequence), an
instance is dynamic when at least half of its (at least 3) visible tracks move. A frame's mask is known
(``dynamic_mask_valid``) when it has a mask file and at most ``max_undecided`` of its pixels lie on instances with
too few tracks (or on label 0 of single-channel masks: fog / smoke holes, says PIPs++); those pixels are marked
static. Why not the instances alone: they include static furniture and background objects. ``dynamic_mask="unknown"`` marks every frame's mask unknown.
"""

from __future__ import annotations

import os
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from ..images import read_image_file, read_rgb
from .roots import require_root
from .sequences import dynamic_views_to_scene, parse_strides, sample_window, select_tracks
from .transforms import reference_target_hw, scene_item

__all__ = [
    "DEPTH_SCALE", "NpzArrays", "PointOdysseyScenes", "check_track_geometry", "nearest_rotation",
    "read_point_odyssey_depth",
]

DEPTH_SCALE = 1000.0 / 65535.0  # metres per uint16 step (gen_tracking*.py)
_DEPTH_CLIPPED = 65535  # depth >= 1000 m was clipped to this value
_ROTATION_TOL = 1e-2  # float16 rotations are about 1e-3 off orthonormal
_REPROJECTION_PX = 2.0  # median px between projected trajs_3d and trajs_2d; float16 allows ~0.5 px
_DEPTH_REL_TOL = 0.05  # median |depth - z| / z at visible tracks (the generator's own test allows 3-5 %)
_MIN_CHECKED = 8  # tracks needed in a frame for the checks to say anything
_MOTION_FRAMES = 32  # frames spread over a sequence to measure how far each track moves
_MIN_VOTES = 3  # tracks an instance needs to be labelled moving or static


# --------------------------------------------------------------------------------------------------------------
# Helpers shared with the Dynamic Replica loader
# --------------------------------------------------------------------------------------------------------------


def nearest_rotation(matrix: np.ndarray) -> np.ndarray:
    """The rotation nearest ``matrix [3, 3]`` (Frobenius norm), by SVD; float64."""
    u, _, vt = np.linalg.svd(matrix.astype(np.float64))
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def check_track_geometry(where: str, pixels: np.ndarray, points_world: np.ndarray, visible: np.ndarray,
                         extrinsics: np.ndarray, intrinsics: np.ndarray, depth: np.ndarray | None,
                         max_px: float, hint: str = "") -> None:
    """Require the frame's cameras to reproject the visible tracks' world points onto their annotated pixels
    (median error <= ``max_px``, pixels in vggt-ft's convention) and ``depth`` (``[H, W]``, 0 = unknown) to agree
    with their camera z (median relative error <= 5 %); ``ValueError`` naming ``where`` otherwise. Frames with fewer
    than 8 such tracks are not checked."""
    sel = visible & np.isfinite(pixels).all(-1) & np.isfinite(points_world).all(-1)
    if sel.sum() < _MIN_CHECKED:
        return
    cam = points_world[sel] @ extrinsics[:, :3].T + extrinsics[:, 3]
    z = cam[:, 2]
    if np.median(z) <= 0:
        raise ValueError(f"{where}: the visible tracks lie behind the camera (median camera z {np.median(z):.3g}): "
                         f"the extrinsics are not camera-from-world for these world points{hint}")
    front = z > 1e-6
    proj = cam[front, :2] / z[front, None] * intrinsics[[0, 1], [0, 1]] + intrinsics[:2, 2]
    offset = proj - pixels[sel][front]
    error = float(np.median(np.linalg.norm(offset, axis=-1)))
    if error > max_px:
        mean = offset.mean(0)
        raise ValueError(
            f"{where}: the cameras project the visible tracks' world points {error:.3g} px (median) from their "
            f"annotated pixels (mean offset x {mean[0]:+.3g}, y {mean[1]:+.3g}; allowed {max_px:g}){hint}")
    if depth is None:
        return
    h, w = depth.shape
    xi = np.round(pixels[sel][front, 0]).astype(np.int64)
    yi = np.round(pixels[sel][front, 1]).astype(np.int64)
    ok = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    sampled = depth[yi[ok], xi[ok]]
    zt = z[front][ok]
    has = sampled > 0
    if has.sum() < _MIN_CHECKED:
        return
    rel = float(np.median(np.abs(sampled[has] - zt[has]) / zt[has]))
    if rel > _DEPTH_REL_TOL:
        ratio = float(np.median(sampled[has] / zt[has]))
        raise ValueError(
            f"{where}: the depth map disagrees with the visible tracks' camera z by {100 * rel:.3g} % (median; "
            f"median depth / z = {ratio:.4g}, allowed {100 * _DEPTH_REL_TOL:g} %): wrong depth scale, not z-depth, or "
            f"a mirrored map{hint}")


# --------------------------------------------------------------------------------------------------------------
# .npz arrays read by rows, never unpickled
# --------------------------------------------------------------------------------------------------------------


@dataclass
class _Header:
    shape: tuple[int, ...]
    dtype: np.dtype
    fortran: bool
    offset: int  # of the data inside the member


class NpzArrays:
    """The arrays of an ``.npz`` file, read from their ``.npy`` headers and loaded by rows on demand.

    PointOdyssey's anno.npz holds every frame's tracks (hundreds of MB); a scene needs a few frames, so only those
    rows are read (a seek into a stored member; compressed members are decompressed up to the rows). Object arrays
    are refused: nothing is unpickled (``np.load(..., allow_pickle=False)`` is the fallback for Fortran order).
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"annotation file not found: {self.path}")
        self.headers: dict[str, _Header] = {}
        try:
            with zipfile.ZipFile(self.path) as archive:
                for name in archive.namelist():
                    if name.endswith(".npy"):
                        with archive.open(name) as member:
                            self.headers[name[:-4]] = self._read_header(member, name)
        except zipfile.BadZipFile as error:
            raise ValueError(f"{self.path}: not an .npz (zip) file ({error})") from None

    def _read_header(self, member, name: str) -> _Header:
        try:
            version = np.lib.format.read_magic(member)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(member)
            elif version == (2, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(member)
            else:
                raise ValueError(f"unsupported .npy format version {version}")
        except ValueError as error:
            raise ValueError(f"{self.path}: member {name}: not a readable .npy array ({error})") from None
        if dtype.hasobject or dtype.kind not in "biuf":
            raise ValueError(f"{self.path}: {name[:-4]} has dtype {dtype}; expected numbers or booleans "
                             "(object arrays are refused: they would need unpickling)")
        return _Header(tuple(int(s) for s in shape), dtype, bool(fortran), member.tell())

    def __contains__(self, key: str) -> bool:
        return key in self.headers

    def shape(self, key: str) -> tuple[int, ...]:
        return self.headers[key].shape

    def rows(self, key: str, rows: Sequence[int]) -> np.ndarray:
        """``array[rows]`` of ``key`` (rows along the first axis, any order, repeats allowed)."""
        header = self.headers[key]
        rows = [int(r) for r in rows]
        count = header.shape[0] if header.shape else 0
        if any(not 0 <= r < count for r in rows):
            raise IndexError(f"{self.path}: {key} has {count} rows, asked for rows {rows}")
        if header.fortran:
            with np.load(self.path, allow_pickle=False) as data:
                return np.asarray(data[key][rows])
        row_shape = header.shape[1:]
        row_bytes = int(np.prod(row_shape, dtype=np.int64)) * header.dtype.itemsize
        unique = sorted(set(rows))
        got = {}
        with zipfile.ZipFile(self.path) as archive, archive.open(key + ".npy") as member:
            for r in unique:  # increasing, so a compressed member is decompressed once
                member.seek(header.offset + r * row_bytes)
                data = member.read(row_bytes)
                if len(data) != row_bytes:
                    raise ValueError(f"{self.path}: {key} is truncated: row {r} of {list(header.shape)} ends the file")
                got[r] = np.frombuffer(data, dtype=header.dtype).reshape(row_shape)
        return np.stack([got[r] for r in rows]) if rows else np.zeros((0, *row_shape), header.dtype)


# --------------------------------------------------------------------------------------------------------------
# PointOdyssey
# --------------------------------------------------------------------------------------------------------------


def read_point_odyssey_depth(path: str | os.PathLike) -> np.ndarray:
    """Depth ``[H, W]`` float32 metres of a PointOdyssey ``depth_XXXXX.png`` (0 = unknown, incl. the clipped sky)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"PointOdyssey depth map missing: {path}")
    raw = read_image_file(path, cv2.IMREAD_UNCHANGED)
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise ValueError(f"{path}: expected a single-channel 16-bit PNG (metres * 65535 / 1000), got {raw.dtype} "
                         f"{list(raw.shape)}")
    depth = raw.astype(np.float32) * np.float32(DEPTH_SCALE)
    depth[(raw == 0) | (raw == _DEPTH_CLIPPED)] = 0.0
    return depth


def _instance_ids(path: Path) -> tuple[np.ndarray, bool]:
    """``(ids [H, W] int64, single_channel)`` of a mask: a single-channel label map as it is, a colour one (the
    generator's palette PNGs, which OpenCV expands to BGR) as one id per colour."""
    mask = read_image_file(path, cv2.IMREAD_UNCHANGED)
    if mask.ndim == 2:
        return mask.astype(np.int64), True
    if mask.ndim == 3 and mask.shape[2] >= 3:
        m = mask[..., :3].astype(np.int64)
        return m[..., 0] + 256 * m[..., 1] + 65536 * m[..., 2], False
    raise ValueError(f"{path}: expected a label or colour mask, got shape {list(mask.shape)}")


@dataclass
class _Sequence:
    name: str
    folder: Path
    anno: NpzArrays
    old: bool  # annotations.npz (visibilities 0 / 1 / 2) rather than anno.npz
    num_frames: int
    num_tracks: int
    motion: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)


# (key, trailing shape) of each array, T and N the sequence's frames and tracks.
_FIELDS_NEW = {"trajs_2d": ("N", 2), "trajs_3d": ("N", 3), "visibs": ("N",), "valids": ("N",),
               "intrinsics": (3, 3), "extrinsics": (4, 4)}
_FIELDS_OLD = {"trajs_2d": ("N", 2), "trajs_3d": ("N", 3), "visibilities": ("N",),
               "intrinsics": (3, 3), "extrinsics": (4, 4)}


class PointOdysseyScenes(Dataset):
    """PointOdyssey sequences as a dataset of dynamic scenes: one item per sequence, a temporal window of frames.

    Args:
        root: the dataset folder holding ``<split>/<seq>/``; from a recipe, ``--data.root``.
        split: ``"train"``, ``"val"``, ``"test"`` (a folder of ``root``).
        sequences: sequence names to use (each must exist); ``None``: every folder of ``<root>/<split>`` with an
            ``rgbs/`` folder (one without an annotation file is an error).
        num_frames: frames per item when the item is a plain index.
        stride: frame step of the window, or a list to draw one from per item (the largest that fits is used in
            shorter sequences).
        out_hw: fixed output ``(H, W)``; by default :func:`reference_target_hw` of the frames' size (PointOdyssey's
            960 x 540 gives 280 x 518).
        long_side: long output side when ``out_hw`` is not given (a multiple of 14).
        seed: base seed; an item's frames and tracks depend on ``(seed, epoch, index, num_frames)``.
        centre_principal_point: crop around the principal point like the reference trainer; else scale-and-crop.
        num_tracks: tracks per item (drawn among those visible in at least one frame, padded with invalid ones);
            ``None``: all of them (no padding: batches of one scene); 0: no track keys.
        dynamic_mask: ``"tracks"`` (instances of ``masks/`` labelled by their tracks' motion, see the module
            docstring) or ``"unknown"``.
        motion_threshold: metres a track's world position must span over the sequence to count as moving.
        max_undecided: largest fraction of a frame's pixels on unlabelled instances for its mask to count as known.
        max_depth: drop depths beyond this many metres (``None``: keep all below the 1000 m clip).
        verify: check every loaded frame's cameras and depth against its visible tracks (module docstring).

    Sequences whose annotations hold no 3D tracks (``trajs_3d`` missing, empty, or a placeholder of at most one
    value: PIPs++ skips those by info.npz) are skipped and listed in ``skipped``.

    Items: ``index`` or ``(index, num_frames)``. Returns (``S`` frames in time order, ``N`` tracks) float32
    ``images [S, 3, H, W]``, ``depth [S, H, W]`` metres, ``valid [S, H, W]`` bool, ``world_points`` /
    ``cam_points [S, H, W, 3]``, ``extrinsics [S, 3, 4]``, ``intrinsics [S, 3, 3]``, ``dynamic_mask [S, H, W]`` /
    ``dynamic_mask_valid [S]`` bool, ``track_points_world [S, N, 3]``, ``tracks [S, N, 2]`` pixels,
    ``track_visibility`` / ``track_valid [S, N]`` bool, ``frame_indices [S]`` int64 and ``name`` (the sequence).
    """

    takes_frame_count = True  # items may be (index, num_frames): see SceneDataModule
    data_roots = {"root": "root"}  # filled by vggt-ft from --data.root (vggt_ft.data.roots)

    def __init__(
        self,
        root: str | os.PathLike | None = None,
        split: str = "train",
        sequences: Sequence[str] | None = None,
        num_frames: int = 8,
        stride: int | Sequence[int] = 1,
        out_hw: Sequence[int] | None = None,
        long_side: int = 518,
        seed: int = 0,
        centre_principal_point: bool = True,
        num_tracks: int | None = 256,
        dynamic_mask: Literal["tracks", "unknown"] = "tracks",
        motion_threshold: float = 0.05,
        max_undecided: float = 0.05,
        max_depth: float | None = None,
        verify: bool = True,
    ) -> None:
        if dynamic_mask not in ("tracks", "unknown"):
            raise ValueError(f"PointOdysseyScenes dynamic_mask must be 'tracks' or 'unknown', got {dynamic_mask!r}")
        if num_tracks is not None and num_tracks < 0:
            raise ValueError(f"num_tracks must be >= 0 or None, got {num_tracks}")
        self.root, self.split = require_root(root, "PointOdysseyScenes", "root"), split
        self.num_frames, self.strides = int(num_frames), parse_strides(stride)
        self.out_hw, self.long_side, self.seed, self.epoch = out_hw, int(long_side), int(seed), 0
        self.centre_principal_point, self.num_tracks = centre_principal_point, num_tracks
        self.dynamic_mask, self.motion_threshold = dynamic_mask, float(motion_threshold)
        self.max_undecided, self.max_depth, self.verify = float(max_undecided), max_depth, verify
        split_dir = self.root / split
        if not split_dir.is_dir():
            raise FileNotFoundError(f"PointOdyssey split folder not found: {split_dir}")
        if sequences is None:
            folders = sorted(p for p in split_dir.iterdir() if (p / "rgbs").is_dir())
            if not folders:
                raise FileNotFoundError(f"{split_dir}: no PointOdyssey sequence (a folder with rgbs/)")
        else:
            folders = [split_dir / name for name in sequences]
            for folder in folders:
                if not (folder / "rgbs").is_dir():
                    raise FileNotFoundError(f"PointOdyssey sequence folder missing or without rgbs/: {folder}")
        self.sequences: list[_Sequence] = []
        self.skipped: dict[str, str] = {}
        for folder in folders:
            sequence = self._open(folder)
            if sequence is not None:
                self.sequences.append(sequence)
        if not self.sequences:
            raise ValueError(f"{split_dir}: no usable PointOdyssey sequence (skipped: {self.skipped})")

    def _open(self, folder: Path) -> _Sequence | None:
        """Read and check a sequence's annotation headers; ``None`` (and a ``skipped`` entry) without 3D tracks."""
        path, old = folder / "anno.npz", False
        if not path.is_file():
            path, old = folder / "annotations.npz", True
        if not path.is_file():
            raise FileNotFoundError(f"PointOdyssey sequence {folder}: no annotation file: expected anno.npz "
                                    "(v1.1+) or annotations.npz (the generator's / v1.0)")
        anno = NpzArrays(path)
        fields = _FIELDS_OLD if old else _FIELDS_NEW
        shape = anno.shape("trajs_3d") if "trajs_3d" in anno else ()
        placeholder = len(shape) != 3 and int(np.prod(shape)) <= 1
        if "trajs_3d" not in anno or placeholder or len(shape) == 3 and shape[1] == 0:
            self.skipped[folder.name] = f"{path.name} holds no 3D tracks (trajs_3d)"
            return None
        if len(shape) != 3 or shape[2] != 3:
            raise ValueError(f"{path}: trajs_3d has shape {list(shape)}, expected [T, N, 3]")
        num_frames, num_tracks = shape[:2]
        for key, trailing in fields.items():
            if key not in anno:
                raise ValueError(f"{path}: missing array {key!r} (expected {', '.join(fields)})")
            expected = (num_frames, *(num_tracks if t == "N" else t for t in trailing))
            if anno.shape(key) != expected:
                raise ValueError(f"{path}: {key} has shape {list(anno.shape(key))}, expected {list(expected)} "
                                 f"([T, {', '.join(str(t) for t in trailing)}] with T={num_frames}, N={num_tracks} "
                                 "from trajs_3d)")
        rgbs = len(list((folder / "rgbs").glob("rgb_*.jpg")))
        if rgbs != num_frames:
            raise ValueError(f"PointOdyssey sequence {folder}: rgbs/ has {rgbs} rgb_*.jpg frames, {path.name} has "
                             f"{num_frames}")
        return _Sequence(folder.name, folder, anno, old, num_frames, num_tracks)

    def __len__(self) -> int:
        return len(self.sequences)

    def set_epoch(self, epoch: int) -> None:
        """Draw different windows and tracks for the same item in a new epoch."""
        self.epoch = int(epoch)

    # -- annotations ------------------------------------------------------------------------------------------

    def _track_rows(self, seq: _Sequence, frames: Sequence[int]) -> tuple[np.ndarray, ...]:
        """``(pixels [S, N, 2] vggt-ft convention, world [S, N, 3], valid [S, N], visible [S, N])`` float64 / bool."""
        with np.errstate(invalid="ignore", over="ignore"):
            pixels = seq.anno.rows("trajs_2d", frames).astype(np.float64) - 0.5  # corner -> centre origin
            world = seq.anno.rows("trajs_3d", frames).astype(np.float64)
            if seq.old:
                v = seq.anno.rows("visibilities", frames).astype(np.float64)
                valid, visible = (v == 0) | (v == 1), v == 1
            else:
                valid = np.nan_to_num(seq.anno.rows("valids", frames).astype(np.float64)) != 0
                visible = np.nan_to_num(seq.anno.rows("visibs", frames).astype(np.float64)) != 0
        valid &= np.isfinite(pixels).all(-1) & np.isfinite(world).all(-1)
        return pixels, world, valid, visible & valid

    def _camera(self, seq: _Sequence, t: int, K: np.ndarray, E: np.ndarray,
                hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """Frame ``t``'s ``(intrinsics [3, 3], extrinsics [3, 4])`` float64 in vggt-ft's conventions, checked."""
        where, (h, w) = seq.anno.path, hw
        if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[0, 1]) > 1e-3 * K[0, 0] \
                or abs(K[1, 0]) + np.abs(K[2] - [0, 0, 1]).sum() > 1e-6:
            raise ValueError(f"{where}: intrinsics[{t}] = {K.tolist()}: expected a finite pinhole matrix "
                             "[[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
        if abs(K[0, 2] - w / 2) > 1 or abs(K[1, 2] - h / 2) > 1:
            raise ValueError(f"{where}: intrinsics[{t}] principal point ({K[0, 2]:g}, {K[1, 2]:g}) is not the centre "
                             f"(W / 2, H / 2) = ({w / 2:g}, {h / 2:g}) of the {w}x{h} frame, where Blender's "
                             "calibration puts it: intrinsics of another image size?")
        if not np.isfinite(E).all() or np.abs(E[3] - [0, 0, 0, 1]).max() > 1e-3:
            raise ValueError(f"{where}: extrinsics[{t}] = {E.tolist()}: expected a finite rigid world-to-camera "
                             "[4, 4] matrix with last row [0, 0, 0, 1]")
        R = nearest_rotation(E[:3, :3])
        off = np.abs(R - E[:3, :3]).max()
        if off > _ROTATION_TOL:
            raise ValueError(f"{where}: extrinsics[{t}] rotation is {off:.3g} off the nearest rotation (allowed "
                             f"{_ROTATION_TOL:g}): not a rigid world-to-camera transform")
        K = K.copy()
        K[:2, 2] -= 0.5  # Blender's corner-origin principal point -> integer pixel centres
        return K, np.concatenate([R, E[:3, 3:]], axis=1)

    def _motion(self, seq: _Sequence) -> tuple[np.ndarray, np.ndarray]:
        """``(moving [N], known [N])`` bool: whether each track's world position spans ``motion_threshold``."""
        if seq.motion is None:
            frames = np.unique(np.linspace(0, seq.num_frames - 1, min(seq.num_frames, _MOTION_FRAMES)).round())
            _, world, valid, _ = self._track_rows(seq, frames.astype(np.int64))
            known = valid.sum(0) >= 2
            # Bounding box of each track's valid positions; tracks with fewer than two are unknown.
            lo = np.where(valid[..., None], world, np.inf).min(0)
            hi = np.where(valid[..., None], world, -np.inf).max(0)
            span = np.linalg.norm(np.where(known[:, None], hi - lo, 0.0), axis=-1)
            seq.motion = (span > self.motion_threshold) & known, known
        return seq.motion

    def _mask(self, seq: _Sequence, t: int, hw: tuple[int, int], pixels: np.ndarray,
              visible: np.ndarray) -> tuple[np.ndarray | None, bool]:
        """``(dynamic [H, W] bool, known)`` of frame ``t`` by its instances' tracks (module docstring)."""
        path = seq.folder / "masks" / f"mask_{t:05d}.png"
        if self.dynamic_mask != "tracks" or not path.is_file():
            return None, False
        ids, single = _instance_ids(path)
        if ids.shape != hw:
            raise ValueError(f"{path}: mask is {list(ids.shape)}, the frame is {list(hw)}")
        moving, known = self._motion(seq)
        h, w = hw
        x, y = np.round(pixels[:, 0]), np.round(pixels[:, 1])
        on = visible & known & (x >= 0) & (x < w) & (y >= 0) & (y < h)
        track_ids = ids[y[on].astype(np.int64), x[on].astype(np.int64)]
        labels, inverse, votes = np.unique(track_ids, return_inverse=True, return_counts=True)
        moving_votes = np.bincount(inverse, weights=moving[on].astype(np.float64), minlength=len(labels))
        decided = votes >= _MIN_VOTES
        if single:
            decided &= labels != 0  # fog / smoke holes (PIPs++ fills them), never an instance
        dynamic_labels = labels[decided & (moving_votes >= 0.5 * votes)]
        undecided = ~np.isin(ids, labels[decided])
        if undecided.mean() > self.max_undecided:
            return None, False
        return np.isin(ids, dynamic_labels) & ~undecided, True

    # -- items ------------------------------------------------------------------------------------------------

    def load_view(self, seq: _Sequence, t: int, K: np.ndarray, E: np.ndarray, pixels: np.ndarray,
                  world: np.ndarray, visible: np.ndarray) -> dict:
        """Frame ``t`` at its own resolution (a dict for :func:`dynamic_views_to_scene`); ``K`` / ``E`` as stored,
        the tracks' ``pixels`` already in vggt-ft's convention."""
        image = read_rgb(seq.folder / "rgbs" / f"rgb_{t:05d}.jpg")
        hw = image.shape[:2]
        K, E = self._camera(seq, t, K, E, hw)
        depth_path = seq.folder / "depths" / f"depth_{t:05d}.png"
        depth = read_point_odyssey_depth(depth_path)
        if depth.shape != hw:
            raise ValueError(f"{depth_path}: depth is {list(depth.shape)}, the image is {list(hw)}")
        if self.max_depth is not None:
            depth[depth > self.max_depth] = 0.0
        if self.verify:
            check_track_geometry(
                f"PointOdyssey {seq.anno.path} frame {t}", pixels, world, visible, E, K, depth, _REPROJECTION_PX,
                hint=" (PointOdyssey v1.0's annotations.npz used other cameras, utils/reprojection.py; set "
                     "verify=False only if you are sure)")
        mask, known = self._mask(seq, t, hw, pixels, visible)
        return {
            "image": torch.from_numpy(image).permute(2, 0, 1),
            "intrinsics": torch.from_numpy(K),
            "extrinsics": torch.from_numpy(E),
            "depth": torch.from_numpy(depth),
            "dynamic_mask": None if mask is None else torch.from_numpy(mask),
            "dynamic_mask_valid": known,
            "tracks": torch.from_numpy(np.where(np.isfinite(pixels), pixels, 0.0)),
        }

    def __getitem__(self, item) -> dict:
        index, num_frames = scene_item(item, self.num_frames)
        if not 0 <= index < len(self):
            raise IndexError(f"sequence index {index} out of range for {len(self)} PointOdyssey sequences")
        seq = self.sequences[index]
        rng = np.random.default_rng([self.seed, self.epoch, index, num_frames])
        stride = self.strides[int(rng.integers(len(self.strides)))]
        frames = sample_window(seq.num_frames, num_frames, stride, rng)
        Ks = seq.anno.rows("intrinsics", frames).astype(np.float64)
        Es = seq.anno.rows("extrinsics", frames).astype(np.float64)
        pixels, world, valid, visible = self._track_rows(seq, frames)
        views = [self.load_view(seq, t, Ks[s], Es[s], pixels[s], world[s], visible[s]) for s, t in enumerate(frames)]
        out_hw = self.out_hw or reference_target_hw(*views[0]["image"].shape[1:], long_side=self.long_side)
        scene = dynamic_views_to_scene(views, out_hw, self.centre_principal_point)
        if self.num_tracks == 0:
            scene.pop("tracks", None), scene.pop("tracks_inside", None)
        else:
            scene = select_tracks(scene, world, valid, visible, self.num_tracks, rng)
        scene["frame_indices"] = torch.tensor(frames, dtype=torch.int64)
        scene["name"] = seq.name
        return scene
