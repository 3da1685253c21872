"""COLMAP sparse models (``cameras``, ``images``, ``points3D`` as ``.bin`` or ``.txt``), read
with ``pycolmap``::

    <scene>/sparse/0/ (or sparse/, or the scene folder itself)   the model
    <scene>/images/                                             the photos, by COLMAP name
    <scene>/masks/                                              optional: <name>.png or
                                                                <stem>.png, non-zero = part

COLMAP stores world-to-camera poses in OpenCV axes and puts pixel centres at ``+0.5``, as
:class:`core.geometry.Camera` does, so nothing is converted but the lens model: the
distortion of ``SIMPLE_RADIAL``, ``RADIAL``, ``OPENCV``, ``FULL_OPENCV`` and
``OPENCV_FISHEYE`` cameras is removed at load (:mod:`core.geometry.distortion`). Views are in
image-name order. ``points3D`` (positions and colours) can seed the Gaussians.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..geometry.camera import Camera
from ..geometry.distortion import Distortion
from .capture import CaptureFrame, folder_mask
from .images import DatasetError
from .transforms import relative_name

MODEL_DIRS = ("sparse/0", "sparse", "colmap/sparse/0", ".")
IMAGE_DIRS = ("images", "image", ".")
# COLMAP model -> (the names of its focal / centre parameters, its distortion model)
FOCALS = {"SIMPLE_PINHOLE": ("f", "f"), "SIMPLE_RADIAL": ("f", "f"), "RADIAL": ("f", "f"),
          "PINHOLE": ("fx", "fy"), "OPENCV": ("fx", "fy"), "FULL_OPENCV": ("fx", "fy"),
          "OPENCV_FISHEYE": ("fx", "fy")}


def model_dir(root: Path) -> Path | None:
    """The folder of ``root``'s COLMAP model (``cameras.bin`` or ``cameras.txt``), if any."""
    for d in MODEL_DIRS:
        p = root / d
        if any((p / f"cameras.{e}").is_file() and (p / f"images.{e}").is_file()
               for e in ("bin", "txt")):
            return p
    return None


def is_colmap(root: Path) -> bool:
    return model_dir(root) is not None


def _reconstruction(root: Path):
    import pycolmap  # a dependency only COLMAP users need at run time

    path = model_dir(root)
    if path is None:
        raise DatasetError(f"{root}: no COLMAP model (cameras.bin/.txt and images.bin/.txt "
                           f"in sparse/0/, sparse/ or the folder itself)")
    try:
        return pycolmap.Reconstruction(str(path)), path
    except Exception as e:  # pycolmap raises its own (RuntimeError, ValueError) kinds
        raise DatasetError(f"{path}: not a readable COLMAP model ({e})") from None


def _camera(cam, path: Path) -> tuple[float, float, float, float, Distortion]:
    model = cam.model.name
    if model not in FOCALS:
        raise DatasetError(f"{path}: camera {cam.camera_id} has the model {model}; supported: "
                           f"{', '.join(sorted(FOCALS))}")
    names = [n.strip() for n in cam.params_info.split(",")]
    p = dict(zip(names, (float(x) for x in cam.params), strict=True))
    fx, fy = (p[n] for n in FOCALS[model])
    if model.startswith("SIMPLE") or model == "RADIAL":
        coeffs = {"SIMPLE_PINHOLE": (), "SIMPLE_RADIAL": (p.get("k", 0.0),),
                  "RADIAL": (p.get("k1", 0.0), p.get("k2", 0.0))}[model]
    else:
        coeffs = tuple(v for n, v in p.items() if n not in ("fx", "fy", "cx", "cy"))
    return fx, fy, p["cx"], p["cy"], Distortion(model, coeffs)


def read_colmap(root: Path) -> list[CaptureFrame]:
    """Every registered image of the model at ``root``, in name order."""
    rec, path = _reconstruction(root)
    image_dir = next((root / d for d in IMAGE_DIRS
                      if (root / d).is_dir() and d != "."), root)
    frames = []
    for image in sorted(rec.images.values(), key=lambda im: im.name):
        if not image.has_pose:
            continue
        file = image_dir / image.name
        if not file.is_file():
            raise DatasetError(f"{path}: image {image.name!r} not found in {image_dir}")
        cam = rec.cameras[image.camera_id]
        fx, fy, cx, cy, distortion = _camera(cam, path)
        w2c = np.eye(4)
        w2c[:3, :] = image.cam_from_world().matrix()
        camera = Camera(fx, fy, cx, cy, int(cam.width), int(cam.height),
                        torch.tensor(w2c, dtype=torch.float32))
        frames.append(CaptureFrame(file, camera, relative_name(file, root), distortion,
                                   folder_mask(root, file)))
    if not frames:
        raise DatasetError(f"{path}: no registered images")
    return frames


def read_colmap_points(root: Path) -> tuple[np.ndarray, np.ndarray]:
    """``points3D``: positions ``[N, 3]`` float32 and colours ``[N, 3]`` float32 in [0, 1]."""
    rec, _ = _reconstruction(root)
    pts = list(rec.points3D.values())
    xyz = np.array([p.xyz for p in pts], np.float32).reshape(-1, 3)
    rgb = np.array([p.color for p in pts], np.float32).reshape(-1, 3) / 255.0
    return xyz, rgb
