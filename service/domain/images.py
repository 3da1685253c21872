"""Checks on uploaded image bytes before they are decoded.

PNG and JPEG are told apart by their signatures (not by what the client claims); a file
that is neither is a 415. A truncated file is caught by its missing trailer (PNG ``IEND``
chunk; JPEG end-of-image marker after the last scan), which a decoder would otherwise paper
over with grey. The size is read from the header (PNG ``IHDR``, JPEG ``SOFn``) so that an
image too small or too big for the limits is refused before it is decoded.
"""

from __future__ import annotations

import struct

from .errors import BadInput, UnsupportedMedia

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
JPEG_SIGNATURE = b"\xff\xd8\xff"
_SOF_MARKERS = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def image_format(data: bytes) -> str | None:
    if data.startswith(PNG_SIGNATURE):
        return "png"
    if data.startswith(JPEG_SIGNATURE):
        return "jpeg"
    return None


def _png_size(data: bytes) -> tuple[int, int] | None:
    if len(data) < 24 or data[12:16] != b"IHDR":
        return None
    w, h = struct.unpack(">II", data[16:24])
    return w, h


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0x01,) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        (length,) = struct.unpack(">H", data[i + 2:i + 4])
        if marker in _SOF_MARKERS:
            if i + 9 > n:
                return None
            h, w = struct.unpack(">HH", data[i + 5:i + 9])
            return w, h
        if marker == 0xDA:  # scan before any frame header
            return None
        i += 2 + length
    return None


def check_image(data: bytes, name: str, *, min_side: int,
                max_pixels: int) -> tuple[str, int, int]:
    """``(format, width, height)`` of ``data`` from its header; :class:`BadInput` /
    :class:`UnsupportedMedia` unless it is a complete PNG or JPEG of an acceptable size."""
    fmt = image_format(data)
    if fmt is None:
        raise UnsupportedMedia(f"{name}: not a PNG or JPEG image (the first bytes are "
                          f"{data[:8].hex() or 'missing'})")
    size = _png_size(data) if fmt == "png" else _jpeg_size(data)
    if size is None:
        raise BadInput(f"{name}: {fmt.upper()} header is damaged or truncated",
                        kind="invalid-image")
    w, h = size
    if fmt == "png":
        end = data.rfind(b"IEND")
        complete = end != -1 and end >= len(data) - 64
    else:
        complete = data.rfind(b"\xff\xd9") > data.rfind(b"\xff\xda") > 0
    if not complete:
        raise BadInput(f"{name}: {fmt.upper()} data is truncated (its end marker is "
                        f"missing)", kind="invalid-image")
    if min(w, h) < min_side:
        raise BadInput(f"{name}: image is {w}x{h}; each side must be at least {min_side} "
                        f"pixels", kind="invalid-image-size")
    if w * h > max_pixels:
        raise BadInput(f"{name}: image is {w}x{h} = {w * h} pixels; the limit is "
                        f"{max_pixels}", kind="invalid-image-size")
    return fmt, w, h


def decode(data: bytes, name: str, max_side: int | None = None):
    """``[3, H, W]`` float32 in [0, 1] (alpha composited onto white; shrunk to ``max_side``
    when larger), or :class:`BadInput`."""
    from core.io import decode_image

    try:
        return decode_image(data, source=name, max_side=max_side)
    except ValueError as exc:
        raise BadInput(f"{exc}", kind="invalid-image") from exc
