"""NeRF / MAD-Sim / nerfstudio / instant-ngp ``transforms*.json`` files: parsing,
validation, and pairing each frame's ``file_path`` with its image file.

The camera is ``camera_angle_x`` (NeRF: a horizontal field of view, principal point at the
centre) or nerfstudio's intrinsics ``fl_x``, ``fl_y``, ``cx``, ``cy``, ``w``, ``h`` with
``camera_model`` (``PINHOLE``, ``OPENCV`` with ``k1 k2 p1 p2`` [``k3``], ``OPENCV_FISHEYE``
with ``k1..k4``), given once for the file or per frame (a frame's own keys win). A frame may
name a ``mask_path``. ``applied_transform`` (the change nerfstudio already applied to every
``transform_matrix``) and ``aabb_scale`` are accepted and not needed.

A ``file_path`` is resolved relative to the JSON's folder, with or without a leading ``./``
and with or without an image extension (:func:`frame_key` is the one normalisation).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np
import torch

from ..geometry.camera import Camera
from ..geometry.distortion import Distortion
from .images import IMAGE_EXTS, DatasetError
from .jsonio import parse_json

MAX_PATH_CHARS = 1024  # a file_path longer than this is refused
MAX_NAME_BYTES = 255  # and so is one with a longer part (the usual file-name limit)
MAX_COORDINATE = 1e6  # |entry| of a transform_matrix; larger ones overflow downstream


def relative_path(file_path: str) -> PurePosixPath:
    """The one confinement rule for a ``file_path`` that came from a file or a client: a
    relative path inside the dataset folder. Backslashes count as slashes and leading
    ``./`` are dropped; an absolute path, a drive, ``..``, NUL or another control character,
    a part over 255 bytes or a path over 1024 characters is a ``ValueError``.

    >>> relative_path("./train\\r_0.png")
    PurePosixPath('train/r_0.png')
    """
    p = file_path.replace("\\", "/").strip()
    while p.startswith("./"):
        p = p[2:]
    rel = PurePosixPath(p)
    if (not p or len(p) > MAX_PATH_CHARS or rel.is_absolute() or ".." in rel.parts
            or re.match(r"^[A-Za-z]:", p) or any(ord(c) < 32 for c in p)
            or any(len(part.encode("utf-8", "surrogatepass")) > MAX_NAME_BYTES
                   for part in rel.parts)):
        shown = file_path if len(file_path) <= 80 else file_path[:77] + "..."
        raise ValueError(f"file_path {shown!r} must be a relative path inside the dataset "
                         f"folder (no '..', no absolute path, no control characters, parts "
                         f"of at most {MAX_NAME_BYTES} bytes)")
    return rel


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
class Lens:
    """nerfstudio intrinsics in pixels of the file's own image size (``None``: the image's
    centre, or its size)."""

    fx: float
    fy: float
    cx: float | None
    cy: float | None
    width: int | None
    height: int | None
    distortion: Distortion


@dataclass(frozen=True)
class Frame:
    index: int
    file_path: str
    matrix: np.ndarray  # [4, 4] camera-to-world, OpenGL axes
    lens: Lens | None = None  # None: the file's camera_angle_x
    mask_path: str | None = None


INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "camera_model",
                  "k1", "k2", "k3", "k4", "p1", "p2")


def _number(where: str, key: str, value, positive: bool = False) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: {key} must be a number, got {value!r}") from None
    if not np.isfinite(x) or (positive and x <= 0) or abs(x) > MAX_COORDINATE:
        raise DatasetError(f"{where}: {key} must be a finite{' positive' if positive else ''} "
                           f"number, got {value!r}")
    return x


def _lens(where: str, keys: dict) -> Lens | None:
    """The intrinsics in ``keys`` (the file's merged with the frame's), ``None`` without
    ``fl_x``."""
    if "fl_x" not in keys:
        for k in ("fl_y", "cx", "cy"):
            if k in keys:
                raise DatasetError(f"{where}: {k} is given but fl_x is not")
        return None
    fx = _number(where, "fl_x", keys["fl_x"], positive=True)
    fy = _number(where, "fl_y", keys.get("fl_y", fx), positive=True)
    cx = _number(where, "cx", keys["cx"]) if "cx" in keys else None
    cy = _number(where, "cy", keys["cy"]) if "cy" in keys else None
    size = []
    for k in ("w", "h"):
        v = keys.get(k)
        if v is not None:
            v = _number(where, k, v, positive=True)
            if v != int(v):
                raise DatasetError(f"{where}: {k} must be a whole number of pixels, got {v}")
            v = int(v)
        size.append(v)
    k = {n: _number(where, n, keys.get(n, 0.0)) for n in ("k1", "k2", "k3", "k4", "p1", "p2")}
    model = keys.get("camera_model")
    if model is None:
        model = "OPENCV" if any(k.values()) else "PINHOLE"
    model = str(model).upper()
    if model in ("PINHOLE", "SIMPLE_PINHOLE") and any(k.values()):
        raise DatasetError(f"{where}: camera_model {model} takes no distortion, but "
                           f"{', '.join(n for n, v in k.items() if v)} are given")
    if model == "OPENCV":
        if k["k4"]:
            raise DatasetError(f"{where}: the OPENCV model has k1, k2, k3, p1, p2; k4 is "
                               f"given (use OPENCV_FISHEYE for k1..k4)")
        coeffs = (k["k1"], k["k2"], k["p1"], k["p2"]) + ((k["k3"],) if k["k3"] else ())
    elif model == "OPENCV_FISHEYE":
        if k["p1"] or k["p2"]:
            raise DatasetError(f"{where}: OPENCV_FISHEYE has no p1, p2")
        coeffs = (k["k1"], k["k2"], k["k3"], k["k4"])
    elif model in ("PINHOLE", "SIMPLE_PINHOLE"):
        coeffs = ()
    else:
        raise DatasetError(f"{where}: camera_model {model!r} is not supported (PINHOLE, "
                           f"OPENCV, OPENCV_FISHEYE)")
    return Lens(fx, fy, cx, cy, size[0], size[1], Distortion(model, coeffs))


def read_transforms(path: Path) -> tuple[float | None, list[Frame]]:
    """Parse and validate a ``transforms*.json``: (``camera_angle_x`` or ``None``, frames).
    Every frame has a camera: the file's angle or its (own or the file's) intrinsics."""
    if not path.is_file():
        raise DatasetError(f"{path}: transforms file not found")
    try:
        meta = parse_json(path.read_bytes())
    except (OSError, ValueError) as e:
        raise DatasetError(f"{path}: not a readable JSON file ({e})") from e
    if not isinstance(meta, dict):
        raise DatasetError(f"{path}: expected a JSON object with camera_angle_x and frames")
    angle = None
    if "camera_angle_x" in meta:
        try:
            angle = float(meta["camera_angle_x"])
        except (TypeError, ValueError):
            raise DatasetError(f"{path}: camera_angle_x must be a number, "
                               f"got {meta['camera_angle_x']!r}") from None
        if not (0.0 < angle < math.pi):
            raise DatasetError(f"{path}: camera_angle_x must be in (0, pi) radians, got {angle}")
    shared = {k: meta[k] for k in INTRINSIC_KEYS if k in meta}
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
        if np.abs(m).max() > MAX_COORDINATE:
            raise DatasetError(f"{where}: transform_matrix entries must lie within "
                               f"+-{MAX_COORDINATE:g}")
        if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
            raise DatasetError(f"{where}: transform_matrix last row must be [0, 0, 0, 1]")
        if abs(np.linalg.det(m[:3, :3])) < 1e-8:
            raise DatasetError(f"{where}: transform_matrix rotation part is singular")
        lens = _lens(where, {**shared, **{k: fr[k] for k in INTRINSIC_KEYS if k in fr}})
        if lens is None and angle is None:
            raise DatasetError(f"{where}: no camera: give camera_angle_x (horizontal field of "
                               f"view, rad) or fl_x (focal length, px) for the file or frame")
        mask = fr.get("mask_path")
        if mask is not None and not isinstance(mask, str):
            raise DatasetError(f"{where}: mask_path must be a string, got {mask!r}")
        out.append(Frame(i, fr["file_path"], m, lens, mask))
    return angle, out


def candidates(root: Path, file_path: str) -> list[Path]:
    """The files ``file_path`` may name under ``root`` (as given, or with an image
    extension); ``ValueError`` when it breaks :func:`relative_path`'s rule."""
    p = root / relative_path(file_path)
    if p.suffix.lower() in IMAGE_EXTS:
        return [p]
    return [p] + [p.with_name(p.name + ext) for ext in IMAGE_EXTS]


def resolve(root: Path, file_path: str) -> Path | None:
    """The image file ``file_path`` names, which must lie inside ``root`` once links are
    followed; ``None`` when there is none. ``ValueError`` for a path outside the rule."""
    top = root.resolve()
    for p in candidates(root, file_path):
        try:
            if p.is_file() and p.resolve().is_relative_to(top):
                return p
        except (OSError, ValueError):  # a name the file system cannot take
            continue
    return None


def frames_by_image(json_path: Path) -> tuple[float, dict[Path, Frame]]:
    """Every frame mapped to its (resolved) image file; a frame without an image is an error."""
    angle, frames = read_transforms(json_path)
    root = json_path.parent
    by_image: dict[Path, Frame] = {}
    for fr in frames:
        try:
            p = resolve(root, fr.file_path)
        except ValueError as e:
            raise DatasetError(f"{json_path}: frame {fr.index}: {e}") from None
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


def frame_camera(fr: Frame, angle: float | None, w0: int, h0: int, w: int, h: int,
                 source: Path | str = "") -> Camera:
    """The frame's camera for its ``w0 x h0`` image, scaled to ``w x h`` (pinhole: a lens's
    distortion is ``fr.lens.distortion``, removed from the image at load)."""
    c2w = torch.from_numpy(fr.matrix)
    lens = fr.lens
    if lens is None:
        return Camera.from_nerf(c2w, angle, w0, h0).scaled(w, h)
    if (lens.width or w0, lens.height or h0) != (w0, h0):
        raise DatasetError(f"{source or fr.file_path}: image is {w0}x{h0} but its camera's "
                           f"w, h say {lens.width}x{lens.height}")
    cx = w0 / 2.0 if lens.cx is None else lens.cx
    cy = h0 / 2.0 if lens.cy is None else lens.cy
    return Camera.from_gl(c2w, lens.fx, lens.fy, cx, cy, w0, h0).scaled(w, h)


def relative_name(path: Path, root: Path) -> str:
    """``path`` relative to ``root`` (posix), or whole when it lies outside."""
    try:
        return path.relative_to(root).as_posix()
    except ValueError:
        return path.as_posix()
