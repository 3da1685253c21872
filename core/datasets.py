"""Readers for the two benchmark layouts: MAD-Sim and NeRF-synthetic.

MAD-Sim (one folder per object class)::

    <class>/transforms.json                  NeRF format: camera_angle_x, frames[file_path,
                                             transform_matrix]; cameras of train/good
    <class>/train/good/*.png                 defect-free training views
    <class>/test/<type>/*.png                <type> = good, Burrs, Missing, Stains (any name)
    <class>/ground_truth/<type>/<n>_mask.png masks of the defective test images
    <class>/test_poses.json                  optional: true test poses (written by core.synth)

NeRF-synthetic (one folder per scene)::

    <scene>/transforms_{train,val,test}.json  file_path like "./train/r_0" (no extension)

Images are paired with their poses by ``file_path``, never by sort order. A ``file_path``
is resolved relative to the JSON's folder, with or without a leading ``./`` and with or
without an image extension. RGBA images are composited onto white. Everything is resized on
load to the requested ``size`` (an int: the width, aspect kept; or ``(width, height)``) with
``cv2.INTER_AREA`` when shrinking, and each camera is scaled to match
(:meth:`core.camera.Camera.scaled`). NeRF/Blender camera-to-world OpenGL matrices become
OpenCV world-to-camera matrices here, once (:meth:`core.camera.Camera.from_nerf`).

Problems with the data raise :class:`DatasetError` (a ``ValueError``) naming the file.
"""

from __future__ import annotations

import argparse
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Union

import cv2
import numpy as np
import torch
from torch import Tensor

from .camera import Camera

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
NERF_SPLITS = ("train", "val", "test")
GOOD = "good"

Size = Union[int, tuple[int, int], None]
PathLike = Union[str, Path]


class DatasetError(ValueError):
    """Malformed or incomplete data; the message names the offending file."""


@dataclass(eq=False)
class View:
    """A posed image: ``image`` ``[3, H, W]`` float32 in [0, 1] and its camera."""

    image: Tensor  # [3, H, W]
    camera: Camera
    name: str  # path relative to the dataset folder, e.g. "train/good/0.png"


@dataclass(eq=False)
class TestItem:
    """A test image with its label (0 good, 1 defective), defect type and ground-truth mask.

    ``camera`` is the true pose when it is known (NeRF test split, or the ``test_poses.json``
    that :mod:`core.synth` writes) and ``None`` otherwise; detection must not use it."""

    __test__ = False  # not a pytest test class

    image: Tensor  # [3, H, W] float32 in [0, 1]
    label: int
    defect_type: str  # the test/ sub-folder name: "good", "Burrs", ...
    mask: Tensor  # [1, H, W] bool, all False for good images
    name: str  # e.g. "test/Burrs/3.png"
    camera: Camera | None = None


# --- images -----------------------------------------------------------------------------
def _target_size(width: int, height: int, size: Size) -> tuple[int, int]:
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


def _decode(data: bytes, source: str) -> np.ndarray:
    """Bytes of an image file -> ``[H, W, 3]`` float32 RGB in [0, 1], alpha onto white."""
    buf = np.frombuffer(data, dtype=np.uint8)
    arr = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
    if arr is None:
        raise DatasetError(f"{source}: cannot decode image data ({len(data)} bytes; "
                           f"expected PNG, JPEG or another format OpenCV reads)")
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


def _resize(img: np.ndarray, width: int, height: int, nearest: bool = False) -> np.ndarray:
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


def _read_bytes(path: Path) -> bytes:
    if not path.is_file():
        raise DatasetError(f"{path}: image not found")
    try:
        return path.read_bytes()
    except OSError as e:
        raise DatasetError(f"{path}: cannot read image ({e})") from e


def _load_rgb(path: Path) -> np.ndarray:
    return _decode(_read_bytes(path), str(path))


def _to_tensor(img: np.ndarray) -> Tensor:
    return torch.from_numpy(np.clip(img, 0.0, 1.0).transpose(2, 0, 1).copy())


def decode_image(data: bytes, size: Size = None, source: str = "image data") -> Tensor:
    """Decode the bytes of an image file (e.g. an upload) to ``[3, H, W]`` float32 in [0, 1];
    RGBA is composited onto white. Raises :class:`DatasetError` (a ``ValueError``) when the
    bytes are not an image."""
    img = _decode(bytes(data), source)
    w, h = _target_size(img.shape[1], img.shape[0], size)
    return _to_tensor(_resize(img, w, h))


def read_image(source: PathLike | bytes, size: Size = None) -> Tensor:
    """An image file (path) or its bytes -> ``[3, H, W]`` float32 in [0, 1], RGBA onto white,
    resized to ``size`` (int: width with aspect kept, or ``(width, height)``)."""
    if isinstance(source, (bytes, bytearray, memoryview)):
        return decode_image(bytes(source), size)
    path = Path(source)
    img = _load_rgb(path)
    w, h = _target_size(img.shape[1], img.shape[0], size)
    return _to_tensor(_resize(img, w, h))


def _read_mask(path: Path, image_hw: tuple[int, int], out_wh: tuple[int, int]) -> Tensor:
    """A 0/255 mask (any channels; non-zero = defect) -> ``[1, H, W]`` bool, nearest resize."""
    data = _read_bytes(path)
    arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if arr is None:
        raise DatasetError(f"{path}: cannot decode mask image")
    if arr.ndim == 3:
        arr = arr[:, :, :3].max(axis=2) if arr.shape[2] >= 3 else arr[:, :, 0]
    if arr.shape[:2] != image_hw:
        raise DatasetError(f"{path}: mask is {arr.shape[1]}x{arr.shape[0]} but its image is "
                           f"{image_hw[1]}x{image_hw[0]}")
    half = 0.5 * (np.iinfo(arr.dtype).max if np.issubdtype(arr.dtype, np.integer) else 1.0)
    mask = (arr > half).astype(np.uint8)
    mask = _resize(mask, out_wh[0], out_wh[1], nearest=True)
    return torch.from_numpy(mask.astype(bool))[None]


def _natural_key(path: Path):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]


def _list_images(folder: Path) -> list[Path]:
    return sorted((p for p in folder.iterdir() if p.is_file() and not p.name.startswith(".")
                   and p.suffix.lower() in IMAGE_EXTS), key=_natural_key)


# --- transforms files -------------------------------------------------------------------
@dataclass(frozen=True)
class _Frame:
    index: int
    file_path: str
    matrix: np.ndarray  # [4, 4] camera-to-world, OpenGL axes


def _read_transforms(path: Path) -> tuple[float, list[_Frame]]:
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
        out.append(_Frame(i, fr["file_path"], m))
    return angle, out


def _candidates(root: Path, file_path: str) -> list[Path]:
    rel = file_path.replace("\\", "/")
    while rel.startswith("./"):
        rel = rel[2:]
    p = root / rel
    if p.suffix.lower() in IMAGE_EXTS:
        return [p]
    return [p] + [p.with_name(p.name + ext) for ext in IMAGE_EXTS]


def _resolve(root: Path, file_path: str) -> Path | None:
    for p in _candidates(root, file_path):
        if p.is_file():
            return p
    return None


def _frames_by_image(json_path: Path) -> tuple[float, dict[Path, _Frame]]:
    """Every frame mapped to its (resolved) image file; a frame without an image is an error."""
    angle, frames = _read_transforms(json_path)
    root = json_path.parent
    by_image: dict[Path, _Frame] = {}
    for fr in frames:
        p = _resolve(root, fr.file_path)
        if p is None:
            raise DatasetError(f"{json_path}: frame {fr.index} file_path {fr.file_path!r}: "
                               f"image not found (looked for "
                               f"{', '.join(str(c) for c in _candidates(root, fr.file_path)[:2])}"
                               f"{', ...' if len(_candidates(root, fr.file_path)) > 2 else ''})")
        key = p.resolve()
        if key in by_image:
            raise DatasetError(f"{json_path}: frames {by_image[key].index} and {fr.index} "
                               f"both point to {p}")
        by_image[key] = fr
    return angle, by_image


def _camera(fr: _Frame, angle: float, w0: int, h0: int, w: int, h: int) -> Camera:
    return Camera.from_nerf(torch.from_numpy(fr.matrix), angle, w0, h0).scaled(w, h)


def _view(path: Path, fr: _Frame, angle: float, size: Size, root: Path) -> View:
    img = _load_rgb(path)
    h0, w0 = img.shape[:2]
    w, h = _target_size(w0, h0, size)
    return View(_to_tensor(_resize(img, w, h)), _camera(fr, angle, w0, h0, w, h),
                _rel(path, root))


def _rel(path: Path, root: Path) -> str:
    try:
        return path.relative_to(root).as_posix()
    except ValueError:
        return path.as_posix()


# --- layouts ----------------------------------------------------------------------------
def detect_layout(path: PathLike) -> str:
    """``"mad"`` for a MAD-Sim class folder, ``"nerf"`` for a NeRF-synthetic scene folder."""
    root = Path(path)
    if not root.is_dir():
        raise DatasetError(f"{root}: not a directory")
    if (root / "train" / "good").is_dir() and (root / "transforms.json").is_file():
        return "mad"
    if any((root / f"transforms_{s}.json").is_file() for s in NERF_SPLITS):
        return "nerf"
    if (root / "train" / "good").is_dir():
        return "mad"  # loading will report the missing transforms.json
    raise DatasetError(f"{root}: neither a MAD-Sim class folder (train/good/ + "
                       f"transforms.json) nor a NeRF-synthetic scene (transforms_train.json)")


def load_mad_train(path: PathLike, size: Size = None) -> list[View]:
    """The views in ``<class>/train/good``, each with its pose from ``transforms.json``."""
    root = Path(path)
    tj = root / "transforms.json"
    good = root / "train" / "good"
    if not good.is_dir():
        raise DatasetError(f"{good}: training folder not found")
    if not tj.is_file():
        raise DatasetError(f"{tj}: not found (MAD-Sim keeps the training poses there)")
    angle, by_image = _frames_by_image(tj)
    images = _list_images(good)
    if not images:
        raise DatasetError(f"{good}: no images")
    views = []
    for p in images:
        fr = by_image.get(p.resolve())
        if fr is None:
            raise DatasetError(f"{p}: no frame in {tj} has this image (its pose is missing)")
        views.append(_view(p, fr, angle, size, root))
    return views


def load_nerf_split(path: PathLike, split: str, size: Size = None) -> list[View]:
    """The frames of ``transforms_<split>.json`` in file order, with their images."""
    root = Path(path)
    tj = root / f"transforms_{split}.json"
    angle, by_image = _frames_by_image(tj)
    if not by_image:
        raise DatasetError(f"{tj}: no frames")
    frames = sorted(by_image.items(), key=lambda kv: kv[1].index)
    return [_view(p, fr, angle, size, root) for p, fr in frames]


def load_train_views(path: PathLike, size: Size = None) -> list[View]:
    """Posed defect-free training views of either layout (MAD train/good, NeRF train)."""
    if detect_layout(path) == "mad":
        return load_mad_train(path, size)
    return load_nerf_split(path, "train", size)


def _mask_path(root: Path, defect_type: str, image: Path) -> Path:
    gt = root / "ground_truth" / defect_type
    for name in (f"{image.stem}_mask{image.suffix}", f"{image.stem}_mask.png",
                 f"{image.stem}{image.suffix}", f"{image.stem}.png"):
        if (gt / name).is_file():
            return gt / name
    return gt / f"{image.stem}_mask.png"


def load_mad_test(path: PathLike, size: Size = None) -> list[TestItem]:
    """Every image under ``<class>/test/<type>/``: label 0 for ``good`` and 1 for any other
    folder, with its mask from ``ground_truth/<type>/<n>_mask.png`` (all False for good).
    ``camera`` comes from ``test_poses.json`` when that file exists (else ``None``)."""
    root = Path(path)
    test = root / "test"
    if not test.is_dir():
        raise DatasetError(f"{test}: test folder not found")
    poses: dict[Path, _Frame] = {}
    angle = 0.0
    if (root / "test_poses.json").is_file():
        angle, poses = _frames_by_image(root / "test_poses.json")
    types = sorted((d for d in test.iterdir() if d.is_dir() and not d.name.startswith(".")),
                   key=lambda d: (d.name.lower() != GOOD, d.name))
    items = []
    for folder in types:
        label = 0 if folder.name.lower() == GOOD else 1
        for p in _list_images(folder):
            img = _load_rgb(p)
            h0, w0 = img.shape[:2]
            w, h = _target_size(w0, h0, size)
            if label:
                mp = _mask_path(root, folder.name, p)
                if not mp.is_file():
                    raise DatasetError(f"{p}: defective test image without a mask "
                                       f"(expected {mp})")
                mask = _read_mask(mp, (h0, w0), (w, h))
            else:
                mask = torch.zeros(1, h, w, dtype=torch.bool)
            fr = poses.get(p.resolve())
            cam = _camera(fr, angle, w0, h0, w, h) if fr is not None else None
            items.append(TestItem(_to_tensor(_resize(img, w, h)), label, folder.name, mask,
                                  _rel(p, root), cam))
    if not items:
        raise DatasetError(f"{test}: no test images")
    return items


def load_nerf_test(path: PathLike, size: Size = None, split: str = "test") -> list[TestItem]:
    """A NeRF split as defect-free test items with their true cameras (pose benchmarks)."""
    return [TestItem(v.image, 0, GOOD, torch.zeros(1, *v.image.shape[1:], dtype=torch.bool),
                     v.name, v.camera) for v in load_nerf_split(path, split, size)]


def load_test_items(path: PathLike, size: Size = None) -> list[TestItem]:
    """Test items of either layout (MAD test/, or the NeRF test split)."""
    if detect_layout(path) == "mad":
        return load_mad_test(path, size)
    return load_nerf_test(path, size)


# --- command line: ``splatpose dataset PATH`` -------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("path", help="a MAD-Sim class folder or a NeRF-synthetic scene folder")
    p.add_argument("--size", type=int, default=None, help="resize to this width on load")


def run(args: argparse.Namespace) -> int:
    """Check a dataset folder: read everything and print a summary."""
    try:
        layout = detect_layout(args.path)
        train = load_train_views(args.path, args.size)
        test = load_test_items(args.path, args.size)
    except DatasetError as e:
        print(f"error: {e}")
        return 2
    radii = torch.stack([v.camera.center.norm() for v in train])
    c = train[0].camera
    print(f"{args.path}: {layout} layout, {len(train)} training views "
          f"{c.width}x{c.height}, fov_x {c.fov_x:.4f} rad, camera radius "
          f"{radii.min():.3f}-{radii.max():.3f}")
    counts: dict[str, list[int]] = {}
    for t in test:
        n = counts.setdefault(t.defect_type, [0, 0, 0])
        n[0] += 1
        n[1] += int(t.mask.any())
        n[2] += int(t.camera is not None)
    for k, (n, masked, posed) in counts.items():
        print(f"  test/{k}: {n} images, {masked} with a non-empty mask, {posed} with a pose")
    return 0
