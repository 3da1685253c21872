"""Image decoding, resizing and 8-bit conversion: the one place that turns bytes or files
into ``[3, H, W]`` float32 tensors in [0, 1] (RGBA composited onto white) and back.

``size`` arguments are an int (the width, aspect kept, rounded as
:meth:`core.geometry.Camera.scaled` rounds) or ``(width, height)``.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Union

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")

Size = Union[int, tuple[int, int], None]
PathLike = Union[str, Path]


class DatasetError(ValueError):
    """Malformed or incomplete data; the message names the offending file."""


def target_size(width: int, height: int, size: Size) -> tuple[int, int]:
    """``(width, height)`` after resizing to ``size`` (int = width, aspect kept, the same
    rounding as :meth:`Camera.scaled`)."""
    if size is None:
        return width, height
    if isinstance(size, (int, np.integer)):
        if size <= 0:
            raise ValueError(f"size must be positive, got {size}")
        return int(size), max(1, round(height * int(size) / width))
    w, h = (int(s) for s in size)
    if w <= 0 or h <= 0:
        raise ValueError(f"size must be positive, got {size}")
    return w, h


def decode_rgb(data: bytes, source: str, max_side: int | None = None) -> np.ndarray:
    """Bytes of an image file -> ``[H, W, 3]`` float32 RGB in [0, 1], alpha onto white.
    With ``max_side``, a larger image is shrunk (area filter, aspect kept) while its pixels
    are still integers, before any float copy exists."""
    buf = np.frombuffer(data, dtype=np.uint8)
    arr = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
    if arr is None:
        raise DatasetError(f"{source}: cannot decode image data ({len(data)} bytes; "
                           f"expected PNG, JPEG or another format OpenCV reads)")
    if max_side is not None and max(arr.shape[:2]) > max_side:
        h0, w0 = arr.shape[:2]
        s = max_side / max(h0, w0)
        arr = resize_array(arr, max(1, round(w0 * s)), max(1, round(h0 * s)))
    if arr.dtype == np.uint8:
        img = arr.astype(np.float32) / 255.0
    elif arr.dtype == np.uint16:
        img = arr.astype(np.float32) / 65535.0
    elif arr.dtype in (np.float32, np.float64):
        img = np.clip(arr.astype(np.float32), 0.0, 1.0)
    else:
        raise DatasetError(f"{source}: unsupported pixel type {arr.dtype}")
    if img.ndim == 2:
        img = img[:, :, None]
    channels = img.shape[2]
    if channels == 1:
        rgb, alpha = np.repeat(img, 3, axis=2), None
    elif channels == 2:
        rgb, alpha = np.repeat(img[:, :, :1], 3, axis=2), img[:, :, 1:2]
    elif channels in (3, 4):
        rgb = img[:, :, 2::-1]  # BGR -> RGB
        alpha = img[:, :, 3:4] if channels == 4 else None
    else:
        raise DatasetError(f"{source}: unsupported number of channels {channels}")
    if alpha is not None:
        rgb = rgb * alpha + (1.0 - alpha)  # composite onto white
    return np.ascontiguousarray(rgb, dtype=np.float32)


def resize_array(img: np.ndarray, width: int, height: int, nearest: bool = False) -> np.ndarray:
    h0, w0 = img.shape[:2]
    if (w0, h0) == (width, height):
        return img
    if nearest:
        interp = cv2.INTER_NEAREST
    elif width <= w0 and height <= h0:
        interp = cv2.INTER_AREA
    else:
        interp = cv2.INTER_LINEAR
    out = cv2.resize(img, (width, height), interpolation=interp)
    return out.reshape(height, width, *img.shape[2:])


def read_bytes(path: Path) -> bytes:
    if not path.is_file():
        raise DatasetError(f"{path}: image not found")
    try:
        return path.read_bytes()
    except OSError as e:
        raise DatasetError(f"{path}: cannot read image ({e})") from e


def load_rgb(path: Path) -> np.ndarray:
    return decode_rgb(read_bytes(path), str(path))


def to_tensor(img: np.ndarray) -> Tensor:
    return torch.from_numpy(np.clip(img, 0.0, 1.0).transpose(2, 0, 1).copy())


def decode_image(data: bytes, size: Size = None, source: str = "image data",
                 max_side: int | None = None) -> Tensor:
    """Decode the bytes of an image file (e.g. an upload) to ``[3, H, W]`` float32 in [0, 1];
    RGBA is composited onto white; ``max_side`` shrinks a larger image early (see
    :func:`decode_rgb`). Raises :class:`DatasetError` (a ``ValueError``) when the bytes are
    not an image."""
    img = decode_rgb(bytes(data), source, max_side)
    w, h = target_size(img.shape[1], img.shape[0], size)
    return to_tensor(resize_array(img, w, h))


def read_image(source: PathLike | bytes, size: Size = None) -> Tensor:
    """An image file (path) or its bytes -> ``[3, H, W]`` float32 in [0, 1], RGBA onto white,
    resized to ``size`` (int: width with aspect kept, or ``(width, height)``)."""
    if isinstance(source, (bytes, bytearray, memoryview)):
        return decode_image(bytes(source), size)
    path = Path(source)
    img = load_rgb(path)
    w, h = target_size(img.shape[1], img.shape[0], size)
    return to_tensor(resize_array(img, w, h))


def read_soft_mask(path: Path, image_hw: tuple[int, int]) -> np.ndarray:
    """A mask file ``[H, W]`` float32 in [0, 1] (grey levels kept: anti-aliased edges);
    it must have its image's size."""
    data = read_bytes(path)
    arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if arr is None:
        raise DatasetError(f"{path}: cannot decode mask image")
    if arr.ndim == 3:
        arr = arr[:, :, :3].max(axis=2) if arr.shape[2] >= 3 else arr[:, :, 0]
    if arr.shape[:2] != image_hw:
        raise DatasetError(f"{path}: mask is {arr.shape[1]}x{arr.shape[0]} but its image is "
                           f"{image_hw[1]}x{image_hw[0]}")
    scale = float(np.iinfo(arr.dtype).max) if np.issubdtype(arr.dtype, np.integer) else 1.0
    return np.clip(arr.astype(np.float32) / scale, 0.0, 1.0)


def read_mask(path: Path, image_hw: tuple[int, int], out_wh: tuple[int, int]) -> Tensor:
    """A 0/255 mask (any channels; non-zero = defect) -> ``[1, H, W]`` bool, nearest resize."""
    mask = (read_soft_mask(path, image_hw) > 0.5).astype(np.uint8)
    mask = resize_array(mask, out_wh[0], out_wh[1], nearest=True)
    return torch.from_numpy(mask.astype(bool))[None]


def natural_key(path: Path):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]


def list_images(folder: Path) -> list[Path]:
    return sorted((p for p in folder.iterdir() if p.is_file() and not p.name.startswith(".")
                   and p.suffix.lower() in IMAGE_EXTS), key=natural_key)


def to_uint8(image: Tensor) -> np.ndarray:
    """``[3, H, W]`` float in [0, 1] (clamped) -> ``[H, W, 3]`` uint8 RGB (rounded)."""
    return (image.detach().clamp(0, 1).permute(1, 2, 0).cpu().numpy() * 255 + 0.5).astype(np.uint8)


def write_png(path: str | Path, image: Tensor | np.ndarray) -> None:
    """Write ``[3, H, W]`` float in [0, 1], or an ``[H, W, 3]`` RGB / ``[H, W]`` grey array
    (uint8, or float in [0, 1]) as a PNG."""
    arr = to_uint8(image) if isinstance(image, Tensor) else np.asarray(image)
    if arr.dtype != np.uint8:
        arr = (np.clip(arr, 0, 1) * 255 + 0.5).astype(np.uint8)
    if arr.ndim == 3:
        arr = cv2.cvtColor(np.ascontiguousarray(arr), cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(path), arr):
        raise OSError(f"{path}: could not write the PNG")


def png_bytes(rgb: np.ndarray) -> bytes:
    """An ``[H, W, 3]`` uint8 RGB array as PNG bytes."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 array
        raise ValueError("could not encode the PNG")
    return buf.tobytes()


def resize_image(image: Tensor, width: int, height: int) -> Tensor:
    """``[3, H, W] -> [3, height, width]`` (bilinear, antialiased when shrinking)."""
    if image.shape[-1] == width and image.shape[-2] == height:
        return image
    return F.interpolate(image[None], size=(height, width), mode="bilinear",
                         antialias=True, align_corners=False)[0]
