"""Reading image files, for every loader of the toolkit (backbone inputs, datasets, prediction inputs).

Files are read as bytes, checked for truncation by their format's structure (:func:`incomplete_image`) and
decoded with OpenCV; a file that is missing, truncated or undecodable is a ``ValueError`` naming it.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

__all__ = ["IMAGE_EXTENSIONS", "decode_image", "incomplete_image", "read_image_file", "read_rgb"]

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".webp")


def _jpeg_problem(data: bytes) -> str | None:
    """Walk the marker segments to the first scan, then require an EOI marker after it.

    libjpeg decodes a truncated JPEG without an error (it warns "Premature end of JPEG file" on stderr and fills the
    rest of the frame with grey), and OpenCV passes no warning on, so the structure is checked here. Inside scan
    data 0xFF is always followed by 0x00 or a marker, so an ``FF D9`` after the scan starts is the real EOI; an EXIF
    thumbnail's own EOI lies in an APP segment before it and is skipped.
    """
    pos, n = 2, len(data)
    while True:
        while pos < n and data[pos] == 0xFF and pos + 1 < n and data[pos + 1] == 0xFF:
            pos += 1  # fill bytes
        if pos < n and data[pos] != 0xFF:
            # Stray bytes between segments: libjpeg skips to the next marker (with a warning), and so do we.
            nxt = data.find(b"\xff", pos)
            pos = n if nxt < 0 else nxt
            continue
        if pos + 4 > n:
            return f"truncated JPEG: the file ends inside its headers (at byte {pos} of {n})"
        marker = data[pos + 1]
        if marker == 0xD9:
            return "corrupt JPEG: end of image before any scan"
        if 0xD0 <= marker <= 0xD7 or marker == 0x01:
            pos += 2
            continue
        length = int.from_bytes(data[pos + 2:pos + 4], "big")
        if length < 2 or pos + 2 + length > n:
            return f"truncated JPEG: segment 0x{marker:02x} at byte {pos} runs past the end of the file ({n} bytes)"
        if marker == 0xDA:  # start of scan
            break
        pos += 2 + length
    if data.find(b"\xff\xd9", pos + 2 + length) < 0:
        return (f"truncated JPEG: no end-of-image marker after the scan data ({n} bytes); the decoder would fill the "
                "missing rows with grey")
    return None


def incomplete_image(data: bytes) -> str | None:
    """Why ``data`` (an image file's bytes) is truncated or structurally broken, or ``None`` when it looks whole.

    Checked by format (by magic bytes, not extension): JPEG (segments and end-of-image marker), PNG (IEND chunk),
    BMP and WebP (their declared file size). Other formats are left to the decoder, which fails on what it
    cannot read.
    """
    if not data:
        return "empty file (0 bytes)"
    if data[:2] == b"\xff\xd8":
        return _jpeg_problem(data)
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        if data.rfind(b"IEND\xaeB`\x82") < 0:  # the IEND chunk type and its fixed CRC; data may follow it
            return f"truncated PNG: no IEND chunk at the end of the file ({len(data)} bytes)"
        return None
    if data[:2] == b"BM" and len(data) >= 6:
        declared = int.from_bytes(data[2:6], "little")
        if declared > len(data):
            return f"truncated BMP: header declares {declared} bytes, the file has {len(data)}"
        return None
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        declared = int.from_bytes(data[4:8], "little") + 8
        if declared > len(data):
            return f"truncated WebP: header declares {declared} bytes, the file has {len(data)}"
    return None


def decode_image(data: bytes, where: str, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """Encoded image bytes -> OpenCV array (BGR order), refusing truncated or undecodable data; ``where`` names
    the file (or the file and frame) in the error."""
    problem = incomplete_image(data)
    if problem:
        raise ValueError(f"{where}: {problem}")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if image is None:
        raise ValueError(f"{where}: cannot decode the image data ({len(data)} bytes)")
    return image


def read_image_file(path: str | Path, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """An image file as OpenCV reads it (BGR order, ``flags`` as ``cv2.imread``), checked by :func:`decode_image`:
    every loader of the toolkit reads images through here, so a truncated file is an error naming it."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"image file not found: {path}")
    try:
        data = path.read_bytes()
    except OSError as err:
        raise ValueError(f"cannot read image file {path}: {err}") from None
    return decode_image(data, str(path), flags)


def read_rgb(path: str | Path, background: float = 1.0) -> np.ndarray:
    """Read an image file as ``[H, W, 3]`` float32 RGB in [0, 1] (8- or 16-bit, grey or colour), any alpha
    channel composited onto ``background`` (white by default): ``rgb * a + background * (1 - a)``."""
    image = read_image_file(path)
    if np.issubdtype(image.dtype, np.integer):
        # Covers 8- and 16-bit files alike.
        image = image.astype(np.float32) / np.iinfo(image.dtype).max
    else:
        image = image.astype(np.float32)
    if image.ndim == 2:
        image = image[..., None]
    channels = image.shape[-1]
    if channels not in (1, 2, 3, 4):
        raise ValueError(f"{path}: expected 1 to 4 channels (grey, grey + alpha, colour, colour + alpha), got {channels}")
    alpha = image[..., -1:] if channels in (2, 4) else None
    color = image[..., :-1] if alpha is not None else image
    # OpenCV stores colour as BGR.
    color = np.repeat(color, 3, axis=-1) if color.shape[-1] == 1 else color[..., ::-1]
    if alpha is not None:
        color = color * alpha + background * (1.0 - alpha)
    return np.ascontiguousarray(np.clip(color, 0.0, 1.0))
