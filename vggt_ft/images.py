"""Reading image files, for every loader of the toolkit (backbone inputs, datasets, prediction inputs).

Files are read as bytes, checked for truncation by their format's structure (:func:`incomplete_image`), checked
against a pixel limit by the size their header declares (:func:`declared_size`) and decoded with OpenCV; a file
that is missing, truncated, too large or undecodable is an :class:`~vggt_ft.errors.InputError` naming it.

The pixel limit (width x height) is :data:`DEFAULT_MAX_IMAGE_PIXELS`, 100 megapixels (phone photos are up to about
50); the environment variable ``VGGT_FT_MAX_IMAGE_PIXELS`` or :func:`set_max_image_pixels` raises it, and
``max_pixels=`` overrides it per call.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from vggt_ft.errors import InputError, first_line

__all__ = ["DEFAULT_MAX_IMAGE_PIXELS", "IMAGE_EXTENSIONS", "MAX_IMAGE_PIXELS_ENV", "declared_size", "decode_image",
           "incomplete_image", "max_image_pixels", "read_image_file", "read_rgb", "set_max_image_pixels"]

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".webp")
DEFAULT_MAX_IMAGE_PIXELS = 100_000_000
MAX_IMAGE_PIXELS_ENV = "VGGT_FT_MAX_IMAGE_PIXELS"


def _check_limit(value, what: str) -> int:
    try:
        limit = int(value)
    except (TypeError, ValueError):
        limit = 0
    if isinstance(value, bool) or limit < 1 or (isinstance(value, float) and value != limit):
        raise InputError(f"{what} must be a positive whole number of pixels (width x height), got {value!r}")
    return limit


def max_image_pixels() -> int:
    """The largest image (width x height, in pixels) the readers decode: ``VGGT_FT_MAX_IMAGE_PIXELS`` when set,
    else :data:`DEFAULT_MAX_IMAGE_PIXELS`."""
    value = os.environ.get(MAX_IMAGE_PIXELS_ENV)
    if value is None or not value.strip():
        return DEFAULT_MAX_IMAGE_PIXELS
    return _check_limit(value.strip(), f"environment variable {MAX_IMAGE_PIXELS_ENV}")


def set_max_image_pixels(pixels: int) -> None:
    """Set the pixel limit of every image reader for this process and the processes it starts.

    It is kept in ``VGGT_FT_MAX_IMAGE_PIXELS``, so DataLoader workers (forked or spawned) see the same limit."""
    os.environ[MAX_IMAGE_PIXELS_ENV] = str(_check_limit(pixels, "the image pixel limit"))


class _Broken(Exception):
    """A JPEG's segment structure is broken (the message says how)."""


def _jpeg_segments(data: bytes):
    """The ``(marker, position, length)`` of a JPEG's marker segments up to and including the first scan (SOS);
    :class:`_Broken` when the structure ends or breaks before it."""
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
            raise _Broken(f"truncated JPEG: the file ends inside its headers (at byte {pos} of {n})")
        marker = data[pos + 1]
        if marker == 0xD9:
            raise _Broken("corrupt JPEG: end of image before any scan")
        if 0xD0 <= marker <= 0xD7 or marker == 0x01:
            pos += 2
            continue
        length = int.from_bytes(data[pos + 2:pos + 4], "big")
        if length < 2 or pos + 2 + length > n:
            raise _Broken(f"truncated JPEG: segment 0x{marker:02x} at byte {pos} runs past the end of the file "
                          f"({n} bytes)")
        yield marker, pos, length
        if marker == 0xDA:  # start of scan
            return
        pos += 2 + length


def _jpeg_problem(data: bytes) -> str | None:
    """Walk the marker segments to the first scan, then require an EOI marker after it.

    libjpeg decodes a truncated JPEG without an error (it warns "Premature end of JPEG file" on stderr and fills the
    rest of the frame with grey), and OpenCV passes no warning on, so the structure is checked here. Inside scan
    data 0xFF is always followed by 0x00 or a marker, so an ``FF D9`` after the scan starts is the real EOI; an EXIF
    thumbnail's own EOI lies in an APP segment before it and is skipped.
    """
    try:
        *_, (_, pos, length) = _jpeg_segments(data)  # the last segment is the scan's: the walk ends there or raises
    except _Broken as err:
        return str(err)
    if data.find(b"\xff\xd9", pos + 2 + length) < 0:
        return (f"truncated JPEG: no end-of-image marker after the scan data ({len(data)} bytes); the decoder would "
                "fill the missing rows with grey")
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


# JPEG start-of-frame markers (baseline, progressive, lossless, ...): every 0xCn but DHT (C4), JPG (C8), DAC (CC).
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def declared_size(data: bytes) -> tuple[int, int] | None:
    """``(width, height)`` as the header of an image file declares it, without decoding; ``None`` for headers too
    broken to say (the decoder refuses those) and formats Pillow does not know either.

    JPEG, PNG, BMP and WebP are read by hand because OpenCV has no header-only call, and PIL's ``Image.open``
    applies its own process-wide decompression-bomb limit (an error without the size above 179 megapixels) that
    only a global setting changes; other formats (a TIFF named ``.png``: OpenCV decodes by content) by Pillow.
    """
    if data[:2] == b"\xff\xd8":
        try:
            for marker, pos, length in _jpeg_segments(data):
                if marker in _JPEG_SOF and length >= 7:
                    return int.from_bytes(data[pos + 7:pos + 9], "big"), int.from_bytes(data[pos + 5:pos + 7], "big")
        except _Broken:
            return None
        return None
    if data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR" and len(data) >= 24:
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if data[:2] == b"BM" and len(data) >= 26:
        # BITMAPINFOHEADER and later: signed 32-bit sizes, a negative height for top-down rows; the old 12-byte
        # BITMAPCOREHEADER has 16-bit ones.
        if int.from_bytes(data[14:18], "little") == 12:
            return int.from_bytes(data[18:20], "little"), int.from_bytes(data[20:22], "little")
        width = int.from_bytes(data[18:22], "little", signed=True)
        height = int.from_bytes(data[22:26], "little", signed=True)
        return abs(width), abs(height)
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP" and len(data) >= 30:
        chunk = data[12:16]
        if chunk == b"VP8X":  # extended: 24-bit (width - 1), (height - 1)
            return int.from_bytes(data[24:27], "little") + 1, int.from_bytes(data[27:30], "little") + 1
        if chunk == b"VP8L" and data[20] == 0x2F:  # lossless: 14-bit (width - 1), (height - 1) after the signature
            bits = int.from_bytes(data[21:25], "little")
            return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
        if chunk == b"VP8 " and data[23:26] == b"\x9d\x01\x2a":  # lossy: 14-bit sizes after the key-frame start code
            return int.from_bytes(data[26:28], "little") & 0x3FFF, int.from_bytes(data[28:30], "little") & 0x3FFF
        return None
    return _size_by_pillow(data)


def _size_by_pillow(data: bytes) -> tuple[int, int] | None:
    """The size the header of any other format OpenCV may decode (TIFF, JPEG 2000, PPM, EXR, ...) declares, by
    Pillow's lazy ``Image.open`` (which reads the header only); ``None`` where Pillow does not know the format.
    Above its own bomb limit Pillow refuses without the size: then the smallest size it refuses is returned."""
    import io
    import warnings

    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(data)) as image:
                return image.size
    except Image.DecompressionBombError:
        side = int((2 * (Image.MAX_IMAGE_PIXELS or 0)) ** 0.5) + 1
        return side, side
    except Exception:  # noqa: BLE001 - any header Pillow cannot read: OpenCV decides (and its errors name the file)
        return None


def decode_image(data: bytes, where: str, flags: int = cv2.IMREAD_UNCHANGED,
                 max_pixels: int | None = None) -> np.ndarray:
    """Encoded image bytes -> OpenCV array (BGR order), refusing truncated, oversized or undecodable data;
    ``where`` names the file (or the file and frame) in the error. ``max_pixels``: the pixel limit for this call
    (default :func:`max_image_pixels`), checked against the header's size before anything is decoded."""
    problem = incomplete_image(data)
    if problem:
        raise InputError(f"{where}: {problem}")
    limit = max_image_pixels() if max_pixels is None else _check_limit(max_pixels, "max_pixels")
    size = declared_size(data)
    if size is not None and size[0] * size[1] > limit:
        width, height = size
        raise InputError(
            f"{where}: the image declares {width}x{height} pixels ({width * height / 1e6:.1f} megapixels), above the "
            f"limit of {limit} pixels ({limit / 1e6:g} megapixels); if the file is trusted, raise the limit with "
            f"{MAX_IMAGE_PIXELS_ENV}={width * height} (`vggt-ft infer --max-image-pixels`, or "
            "vggt_ft.images.set_max_image_pixels)")
    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error as err:
        # OpenCV's own checks (its CV_IO_MAX_IMAGE_PIXELS limit, 2^30 pixels, for formats not sized above).
        raise InputError(f"{where}: OpenCV cannot decode the image ({len(data)} bytes): {first_line(err)}") from None
    if image is None:
        raise InputError(f"{where}: cannot decode the image data ({len(data)} bytes)")
    return image


def read_image_file(path: str | Path, flags: int = cv2.IMREAD_UNCHANGED,
                    max_pixels: int | None = None) -> np.ndarray:
    """An image file as OpenCV reads it (BGR order, ``flags`` as ``cv2.imread``), checked by :func:`decode_image`:
    every loader of the toolkit reads images through here, so a truncated or oversized file is an error naming
    it."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"image file not found: {path}")
    try:
        data = path.read_bytes()
    except OSError as err:
        raise InputError(f"cannot read image file {path}: {err}") from None
    return decode_image(data, str(path), flags, max_pixels)


def read_rgb(path: str | Path, background: float = 1.0, max_pixels: int | None = None) -> np.ndarray:
    """Read an image file as ``[H, W, 3]`` float32 RGB in [0, 1] (8- or 16-bit, grey or colour), any alpha
    channel composited onto ``background`` (white by default): ``rgb * a + background * (1 - a)``; ``max_pixels``
    as :func:`decode_image`."""
    image = read_image_file(path, max_pixels=max_pixels)
    if np.issubdtype(image.dtype, np.integer):
        # Covers 8- and 16-bit files alike.
        image = image.astype(np.float32) / np.iinfo(image.dtype).max
    else:
        image = image.astype(np.float32)
    if image.ndim == 2:
        image = image[..., None]
    channels = image.shape[-1]
    if channels not in (1, 2, 3, 4):
        raise InputError(f"{path}: expected 1 to 4 channels (grey, grey + alpha, colour, colour + alpha), got "
                         f"{channels}")
    alpha = image[..., -1:] if channels in (2, 4) else None
    color = image[..., :-1] if alpha is not None else image
    # OpenCV stores colour as BGR.
    color = np.repeat(color, 3, axis=-1) if color.shape[-1] == 1 else color[..., ::-1]
    if alpha is not None:
        color = color * alpha + background * (1.0 - alpha)
    return np.ascontiguousarray(np.clip(color, 0.0, 1.0))
