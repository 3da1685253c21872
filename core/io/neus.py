"""The NeuS / IDR layout (DTU and BlendedMVS as NeuS ships them)::

    <scene>/cameras_sphere.npz    world_mat_i: the 3x4 (or 4x4) projection K [R | t] of
                                  view i; scale_mat_i: maps the unit sphere onto the object
    <scene>/image/ or images/     the photos, in view order
    <scene>/mask/ or masks/       optional: one mask per photo (non-zero = the object)

Photos and masks are paired with views by the number in their file names (``000012.png``
and ``012.png`` are view 12), or by sort order when the names carry none.

The world is NeuS's normalised one: ``P = world_mat @ scale_mat`` is decomposed
(``cv2.decomposeProjectionMatrix``) into intrinsics and a world-to-camera pose, so the object
lies in the unit sphere around the origin. NeuS's ``K`` puts pixel centres at integers
(OpenCV); :class:`core.geometry.Camera` at ``+0.5``, hence the half-pixel shift.
"""

from __future__ import annotations

import re
import zipfile
from pathlib import Path

import cv2
import numpy as np
import torch

from ..geometry.camera import Camera
from .capture import CaptureFrame
from .images import DatasetError, list_images
from .transforms import relative_name

CAMERAS = "cameras_sphere.npz"
IMAGE_DIRS = ("image", "images")
MASK_DIRS = ("mask", "masks")


def is_neus(root: Path) -> bool:
    return (root / CAMERAS).is_file() and any((root / d).is_dir() for d in IMAGE_DIRS)


def _by_index(files: list[Path]) -> dict[int, Path]:
    nums = [re.findall(r"\d+", p.stem) for p in files]
    if all(nums) and len({int(n[-1]) for n in nums}) == len(files):
        return {int(n[-1]): p for n, p in zip(nums, files, strict=True)}
    return dict(enumerate(files))


def camera_from_projection(P: np.ndarray, width: int, height: int) -> Camera:
    """A ``[3, 4]`` projection ``K [R | t]`` (OpenCV pixel convention) as a Camera."""
    K, R, c, *_ = cv2.decomposeProjectionMatrix(P[:3, :4])
    K = K / K[2, 2]
    # decomposeProjectionMatrix may return a K with negative focal lengths; flip into R
    signs = np.diag(np.sign(np.diag(K)))
    K, R = K @ signs, signs @ R
    if np.linalg.det(R) < 0:
        raise ValueError("the projection matrix is mirrored (det R < 0)")
    center = c[:3, 0] / c[3, 0]
    w2c = np.eye(4)
    w2c[:3, :3] = R
    w2c[:3, 3] = -R @ center
    return Camera(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]) + 0.5,
                  float(K[1, 2]) + 0.5, width, height, torch.tensor(w2c, dtype=torch.float32))


def read_neus(root: Path) -> list[CaptureFrame]:
    """Every view of a NeuS scene folder, in view order."""
    path = root / CAMERAS
    try:
        with np.load(path) as npz:
            mats = {k: np.asarray(npz[k], np.float64) for k in npz.files}
    except (OSError, ValueError, zipfile.BadZipFile) as e:
        raise DatasetError(f"{path}: not a readable .npz file ({e})") from e
    image_dir = next(root / d for d in IMAGE_DIRS if (root / d).is_dir())
    images = _by_index(list_images(image_dir))
    mask_dir = next((root / d for d in MASK_DIRS if (root / d).is_dir()), None)
    masks = _by_index(list_images(mask_dir)) if mask_dir is not None else {}
    views = sorted(int(k[len("world_mat_"):]) for k in mats
                   if re.fullmatch(r"world_mat_\d+", k))
    if not views:
        raise DatasetError(f"{path}: no world_mat_<i> arrays")
    frames = []
    for i in views:
        if i not in images:
            raise DatasetError(f"{path}: view {i} has no image in {image_dir}")
        if masks and i not in masks:
            raise DatasetError(f"{path}: view {i} has no mask in {mask_dir}")
        P = mats[f"world_mat_{i}"]
        S = mats.get(f"scale_mat_{i}", np.eye(4))
        if P.shape not in ((3, 4), (4, 4)) or S.shape != (4, 4):
            raise DatasetError(f"{path}: world_mat_{i} must be 3x4 or 4x4 and scale_mat_{i} "
                               f"4x4, got {P.shape} and {S.shape}")
        if not (np.all(np.isfinite(P)) and np.all(np.isfinite(S))):
            raise DatasetError(f"{path}: view {i}: non-finite camera matrix")
        img = cv2.imread(str(images[i]), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise DatasetError(f"{images[i]}: cannot decode image")
        h, w = img.shape[:2]
        try:
            cam = camera_from_projection(P[:3, :4] @ S, w, h)
        except (ValueError, cv2.error) as e:
            raise DatasetError(f"{path}: view {i}: {e}") from None
        frames.append(CaptureFrame(images[i], cam, relative_name(images[i], root),
                                   mask=masks.get(i)))
    extra = sorted(set(images) - set(views))
    if extra:
        raise DatasetError(f"{image_dir}: image {images[extra[0]].name} has no camera "
                           f"(world_mat_{extra[0]}) in {path}")
    return frames
