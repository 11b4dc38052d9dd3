"""Atomic file writes: every output goes through a temporary file in its folder and an ``os.replace``, so a
crash or a full disk never leaves a half-written checkpoint, cache or prediction behind."""

from __future__ import annotations

import os
import re
import socket
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from vggt_ft.errors import InputError


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_TMP_TAG = ".vggt-ft-tmp."
_HOST = re.sub(r"[^A-Za-z0-9-]", "-", socket.gethostname())[:64] or "host"
_TMP_NAME = re.compile(r"^\.(?P<target>.+)\.(?P<host>[A-Za-z0-9-]+)\.(?P<pid>\d+)" + re.escape(_TMP_TAG) + r"[^/]*$")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def parse_temporary(name: str) -> tuple[str, str, int] | None:
    """``(target name, host, pid)`` of an :func:`atomic_write` temporary file named ``name``, else ``None``."""
    match = _TMP_NAME.match(name)
    return None if match is None else (match["target"], match["host"], int(match["pid"]))


def temporary_is_stale(host: str, pid: int) -> bool:
    """Whether an :func:`atomic_write` temporary of writer ``(host, pid)`` was left by a killed write: this host's,
    with its pid gone or this process's own (a restarted container often gets the same pid, and a caller has no
    write in flight when it asks). Another host's (a shared filesystem) is never judged stale."""
    return host == _HOST and (pid == os.getpid() or not _pid_alive(pid))


def temporary_name(target: str, token: str) -> str:
    """The name of a temporary (file or staging folder) for ``target`` in the same folder, written by this process:
    what :func:`remove_stale_temporaries` recognises once its writer is gone."""
    return f".{target}.{_HOST}.{os.getpid()}{_TMP_TAG}{token}"


def remove_stale_temporaries(folder: str | Path) -> list[Path]:
    """Remove the temporary files :func:`atomic_write` left in ``folder`` when its process was killed (``kill -9``
    mid-write): those of this host whose pid is gone, or is this process's own (a restarted container often gets
    the same pid; this process has nothing in flight when it calls this). Other hosts' files (a shared
    filesystem) are never touched. A staging folder of such a name (a sharded checkpoint being written) goes
    too, if it holds plain files only. Returns what was removed."""
    folder = Path(folder)
    removed = []
    if not folder.is_dir():
        return removed
    for entry in folder.iterdir():
        temporary = parse_temporary(entry.name)
        if temporary is None or entry.is_symlink() or not temporary_is_stale(*temporary[1:]):
            continue
        if entry.is_file():
            entry.unlink(missing_ok=True)
            removed.append(entry)
        elif entry.is_dir():
            inside = list(entry.iterdir())
            if all(e.is_file() and not e.is_symlink() for e in inside):
                for e in inside:
                    e.unlink(missing_ok=True)
                entry.rmdir()
                removed.append(entry)
    return removed


def atomic_write(path: str | Path, write: Callable[[str], None], suffix: str = ".tmp") -> Path:
    """Call ``write(tmp_path)``, then move the result to ``path``; on any error, remove the temporary file.

    ``suffix`` ends the temporary name: writers that pick the format from the extension (OpenCV) need the real one.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # The writer's host and pid in the name let remove_stale_temporaries tell a killed writer's file from a live one's.
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.{_HOST}.{os.getpid()}{_TMP_TAG}",
                               suffix=suffix)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes files private (0600); give them the usual permissions
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def read_utf8(path: str | Path, why: str) -> str:
    """A user's text file, decoded as UTF-8; otherwise an InputError naming the file, the line and byte of the
    first undecodable byte, and ``why`` (what the file's format says about its encoding)."""
    path = Path(path)
    data = path.read_bytes()
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        line = data[:err.start].count(b"\n") + 1
        raise InputError(f"{path}:{line}: not UTF-8 text (byte 0x{data[err.start]:02x} at byte {err.start}); "
                         f"{why}") from None


def predictions_dir(output_dir: str | Path | None, trainer) -> Path:
    """A prediction writer's folder: as given, else ``<trainer.default_root_dir>/predictions`` (the run folder)."""
    return Path(output_dir) if output_dir is not None else Path(trainer.default_root_dir) / "predictions"


def save_npz_atomic(path: str | Path, arrays: dict[str, np.ndarray]) -> Path:
    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)

    return atomic_write(path, write)


def save_ply_atomic(path: str | Path, points: np.ndarray, colors: np.ndarray | None = None) -> Path:
    """A point cloud as binary little-endian PLY (``plyfile``): one ``vertex`` element with float32 ``x, y, z``
    and, given ``colors``, uint8 ``red, green, blue`` (the names MeshLab, Open3D and CloudCompare read).

    Args:
        points: ``[N, 3]`` float coordinates (stored as float32).
        colors: ``[N, 3]`` uint8 RGB, or ``None`` for an uncoloured cloud.
    """
    from plyfile import PlyData, PlyElement

    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3 or not np.issubdtype(points.dtype, np.number):
        raise ValueError(f"{path}: points must be numeric [N, 3], got {points.dtype} {list(points.shape)}")
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        colors = np.asarray(colors)
        # uint8 only: a float colour in [0, 1] cast silently would come out black.
        if colors.shape != points.shape or colors.dtype != np.uint8:
            raise ValueError(f"{path}: colors must be uint8 [N, 3] matching points {list(points.shape)}, got "
                             f"{colors.dtype} {list(colors.shape)}")
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vertex = np.empty(len(points), dtype=fields)
    for i, axis in enumerate("xyz"):
        vertex[axis] = points[:, i]
    if colors is not None:
        for i, channel in enumerate(("red", "green", "blue")):
            vertex[channel] = colors[:, i]
    ply = PlyData([PlyElement.describe(vertex, "vertex")], text=False, byte_order="<")
    return atomic_write(path, lambda tmp: ply.write(tmp))


def save_safetensors_atomic(path: str | Path, tensors: dict, metadata: dict[str, str] | None = None) -> Path:
    from safetensors.torch import save_file

    return atomic_write(path, lambda tmp: save_file({k: v.contiguous() for k, v in tensors.items()}, tmp,
                                                    metadata=metadata))


def write_text_atomic(path: str | Path, text: str) -> Path:
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def write_png(path: str | Path, rgb: np.ndarray) -> Path:
    """``[H, W, 3]`` uint8 RGB -> PNG (OpenCV)."""
    import cv2

    def write(tmp: str) -> None:
        if not cv2.imwrite(tmp, np.ascontiguousarray(np.asarray(rgb)[..., ::-1])):
            raise OSError(f"{path}: OpenCV could not write the PNG")

    return atomic_write(path, write, suffix=".tmp.png")


def write_mp4(path: str | Path, frames: np.ndarray, fps: float = 10.0) -> Path:
    """``[T, H, W, 3]`` uint8 RGB frames -> MP4 (OpenCV ``VideoWriter``, ``mp4v``).

    Odd sizes are padded with black at the bottom / right to even ones: the encoder silently crops them otherwise.
    """
    import cv2

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"{path}: frames must be uint8 [T, H, W, 3], got {frames.dtype} {list(frames.shape)}")
    frames = np.pad(frames, ((0, 0), (0, frames.shape[1] % 2), (0, frames.shape[2] % 2), (0, 0)))

    def write(tmp: str) -> None:
        h, w = frames.shape[1:3]
        writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
        try:
            if not writer.isOpened():
                raise RuntimeError(f"{path}: OpenCV could not open an mp4v writer (is its FFmpeg backend missing?)")
            for frame in frames:
                writer.write(np.ascontiguousarray(frame[..., ::-1]))
        finally:
            writer.release()

    return atomic_write(path, write, suffix=".tmp.mp4")
