"""NeRF / MAD-Sim ``transforms*.json`` files: parsing, validation, and pairing each frame's
``file_path`` with its image file.

A ``file_path`` is resolved relative to the JSON's folder, with or without a leading ``./``
and with or without an image extension (:func:`frame_key` is the one normalisation).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np
import torch

from ..geometry.camera import Camera
from .images import IMAGE_EXTS, DatasetError


def frame_key(file_path: str) -> str:
    """``./train/r_0.png`` -> ``train/r_0``: the key that pairs a frame with an image file
    (backslashes as slashes, leading ``./`` and ``/`` dropped, an image extension dropped)."""
    p = file_path.replace("\\", "/").strip()
    while p.startswith("./"):
        p = p[2:]
    p = p.lstrip("/")
    low = p.lower()
    for ext in IMAGE_EXTS:
        if low.endswith(ext):
            return p[: -len(ext)]
    return p


def frame_stem(file_path: str) -> str:
    """``./test/r_7`` and ``./test/r_7.png`` both give ``r_7``."""
    return PurePosixPath(frame_key(file_path)).name


@dataclass(frozen=True)
class Frame:
    index: int
    file_path: str
    matrix: np.ndarray  # [4, 4] camera-to-world, OpenGL axes


def read_transforms(path: Path) -> tuple[float, list[Frame]]:
    """Parse and validate a NeRF ``transforms*.json``."""
    if not path.is_file():
        raise DatasetError(f"{path}: transforms file not found")
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DatasetError(f"{path}: not a readable JSON file ({e})") from e
    if not isinstance(meta, dict):
        raise DatasetError(f"{path}: expected a JSON object with camera_angle_x and frames")
    if "camera_angle_x" not in meta:
        raise DatasetError(f"{path}: missing camera_angle_x (horizontal field of view, rad)")
    try:
        angle = float(meta["camera_angle_x"])
    except (TypeError, ValueError):
        raise DatasetError(f"{path}: camera_angle_x must be a number, "
                           f"got {meta['camera_angle_x']!r}") from None
    if not (0.0 < angle < math.pi):
        raise DatasetError(f"{path}: camera_angle_x must be in (0, pi) radians, got {angle}")
    frames = meta.get("frames")
    if not isinstance(frames, list):
        raise DatasetError(f"{path}: missing a 'frames' list")
    out = []
    for i, fr in enumerate(frames):
        if not isinstance(fr, dict) or not isinstance(fr.get("file_path"), str):
            raise DatasetError(f"{path}: frame {i} has no file_path string")
        where = f"{path}: frame {i} ({fr['file_path']!r})"
        if "transform_matrix" not in fr:
            raise DatasetError(f"{where}: missing transform_matrix")
        try:
            m = np.asarray(fr["transform_matrix"], dtype=np.float64)
        except (TypeError, ValueError):
            raise DatasetError(f"{where}: transform_matrix is not a matrix of numbers") from None
        if m.shape == (3, 4):
            m = np.vstack([m, [0.0, 0.0, 0.0, 1.0]])
        if m.shape != (4, 4):
            raise DatasetError(f"{where}: transform_matrix must be 4x4, got shape {m.shape}")
        if not np.all(np.isfinite(m)):
            raise DatasetError(f"{where}: transform_matrix has non-finite entries")
        if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
            raise DatasetError(f"{where}: transform_matrix last row must be [0, 0, 0, 1]")
        if abs(np.linalg.det(m[:3, :3])) < 1e-8:
            raise DatasetError(f"{where}: transform_matrix rotation part is singular")
        out.append(Frame(i, fr["file_path"], m))
    return angle, out


def candidates(root: Path, file_path: str) -> list[Path]:
    rel = file_path.replace("\\", "/")
    while rel.startswith("./"):
        rel = rel[2:]
    p = root / rel
    if p.suffix.lower() in IMAGE_EXTS:
        return [p]
    return [p] + [p.with_name(p.name + ext) for ext in IMAGE_EXTS]


def resolve(root: Path, file_path: str) -> Path | None:
    for p in candidates(root, file_path):
        if p.is_file():
            return p
    return None


def frames_by_image(json_path: Path) -> tuple[float, dict[Path, Frame]]:
    """Every frame mapped to its (resolved) image file; a frame without an image is an error."""
    angle, frames = read_transforms(json_path)
    root = json_path.parent
    by_image: dict[Path, Frame] = {}
    for fr in frames:
        p = resolve(root, fr.file_path)
        if p is None:
            raise DatasetError(f"{json_path}: frame {fr.index} file_path {fr.file_path!r}: "
                               f"image not found (looked for "
                               f"{', '.join(str(c) for c in candidates(root, fr.file_path)[:2])}"
                               f"{', ...' if len(candidates(root, fr.file_path)) > 2 else ''})")
        key = p.resolve()
        if key in by_image:
            raise DatasetError(f"{json_path}: frames {by_image[key].index} and {fr.index} "
                               f"both point to {p}")
        by_image[key] = fr
    return angle, by_image


def frame_camera(fr: Frame, angle: float, w0: int, h0: int, w: int, h: int) -> Camera:
    """The frame's camera for its ``w0 x h0`` image, scaled to ``w x h``."""
    return Camera.from_nerf(torch.from_numpy(fr.matrix), angle, w0, h0).scaled(w, h)


def relative_name(path: Path, root: Path) -> str:
    """``path`` relative to ``root`` (posix), or whole when it lies outside."""
    try:
        return path.relative_to(root).as_posix()
    except ValueError:
        return path.as_posix()
