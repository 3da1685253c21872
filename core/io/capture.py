"""Real captures: posed photos from a rig or from structure-from-motion, in any of the
formats people have (nerfstudio / instant-ngp ``transforms.json``, COLMAP sparse models,
the NeuS / IDR DTU layout; the readers are :mod:`.transforms`, :mod:`.colmap`, :mod:`.neus`).

Every reader gives :class:`CaptureFrame` s; :func:`load_capture_view` turns one into a
:class:`View` the rest of ``core`` takes: the photo undistorted once (OpenCV, intrinsics
kept), the part isolated on white by its mask (an alpha channel, the frame's mask file, or
a ``masks/`` folder) when it has one, resized to the working size with the camera scaled to
match. Non-square and portrait images keep their aspect.

A capture has no test split of its own: :func:`split_views` holds out every 8th view
(index 0, 8, 16, ...; the LLFF / mip-NeRF convention) as good test views with their
cameras, the rest train.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

from ..geometry.camera import Camera
from ..geometry.distortion import Distortion, undistort
from .images import (
    DatasetError,
    Size,
    read_bytes,
    read_soft_mask,
    resize_array,
    target_size,
    to_tensor,
)
from .views import GOOD, TestItem, View

HOLDOUT_EVERY = 8


@dataclass(frozen=True)
class CaptureFrame:
    """One photo of a capture: its file, its camera at the file's own size (pinhole
    intrinsics; the lens's ``distortion`` is removed at load), and its mask file if any
    (non-zero = the part)."""

    image: Path
    camera: Camera
    name: str  # relative to the capture's folder, e.g. "images/000012.png"
    distortion: Distortion = field(default_factory=Distortion)
    mask: Path | None = None


def decode_with_alpha(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """``[H, W, 3]`` float32 RGB in [0, 1] and the alpha ``[H, W]`` (None without one)."""
    data = read_bytes(path)
    arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if arr is None:
        raise DatasetError(f"{path}: cannot decode image data")
    scale = float(np.iinfo(arr.dtype).max) if np.issubdtype(arr.dtype, np.integer) else 1.0
    img = np.clip(arr.astype(np.float32) / scale, 0.0, 1.0)
    if img.ndim == 2:
        img = img[:, :, None]
    c = img.shape[2]
    if c not in (1, 2, 3, 4):
        raise DatasetError(f"{path}: unsupported number of channels {c}")
    rgb = np.repeat(img[:, :, :1], 3, 2) if c <= 2 else img[:, :, 2::-1]
    alpha = img[:, :, -1] if c in (2, 4) else None
    return np.ascontiguousarray(rgb), alpha


MASK_DIRS = ("masks", "mask")


def folder_mask(root: Path, image: Path) -> Path | None:
    """``root/masks/<image name>`` or ``root/masks/<stem>.png`` (or ``mask/``), if any."""
    for d in MASK_DIRS:
        for cand in (root / d / image.name, root / d / (image.stem + ".png"),
                     root / d / (image.name + ".png")):
            if cand.is_file():
                return cand
    return None


def load_capture_view(frame: CaptureFrame, size: Size = None, masks: bool = True) -> View:
    """The frame's photo as a :class:`View`: undistorted, the part on white where a mask
    (alpha or mask file) says what the part is (``masks=False``: the whole photo, for a
    whole-scene model), resized to ``size``."""
    rgb, alpha = decode_with_alpha(frame.image)
    return finish_view(frame, rgb, alpha, size, masks)


def finish_view(frame: CaptureFrame, rgb: np.ndarray, alpha: np.ndarray | None,
                size: Size = None, masks: bool = True) -> View:
    """:func:`load_capture_view` after decoding: ``rgb [H, W, 3]``, ``alpha [H, W]``."""
    if not masks:
        frame, alpha = replace(frame, mask=None), None
    h0, w0 = rgb.shape[:2]
    cam = frame.camera
    if (w0, h0) != (cam.width, cam.height):
        raise DatasetError(f"{frame.image}: image is {w0}x{h0} but its camera says "
                           f"{cam.width}x{cam.height}")
    mask = read_soft_mask(frame.mask, (h0, w0)) if frame.mask is not None else alpha
    rgb = undistort(rgb, cam, frame.distortion)
    if mask is not None:
        m = undistort(mask, cam, frame.distortion)[:, :, None]
        rgb = rgb * m + (1.0 - m)  # the part on white
    w, h = target_size(w0, h0, size)
    return View(to_tensor(resize_array(rgb, w, h)), cam.scaled(w, h), frame.name)


def split_views(views: list[View], every: int = HOLDOUT_EVERY
                ) -> tuple[list[View], list[TestItem]]:
    """(training views, held-out good test items with their cameras): every ``every``-th
    view in the capture's order (0, 8, 16, ...) is held out."""
    if len(views) < 2:
        raise DatasetError(f"a capture needs at least 2 views, got {len(views)}")
    train = [v for i, v in enumerate(views) if i % every]
    test = [TestItem(v.image, 0, GOOD, torch.zeros(1, *v.image.shape[1:], dtype=torch.bool),
                     v.name, v.camera) for i, v in enumerate(views) if i % every == 0]
    return train, test


TARGET_DISTANCE = 3.0  # cameras of a normalised capture are this far from its centre (median)


@dataclass(frozen=True)
class Similarity:
    """``x_model = scale * (x_capture - centre)``: how a capture's world (COLMAP's or
    nerfstudio's, any origin and unit) becomes the model's, centred on the point the
    cameras look at, the cameras at a median distance of ``TARGET_DISTANCE``."""

    scale: float
    centre: tuple[float, float, float]

    def camera(self, cam: Camera) -> Camera:
        w2c = cam.world_to_cam.double()
        R, t = w2c[:3, :3], w2c[:3, 3]
        c = torch.tensor(self.centre, dtype=torch.float64)
        out = torch.eye(4, dtype=torch.float64)
        out[:3, :3] = R
        out[:3, 3] = self.scale * (R @ c + t)
        return cam.with_pose(out.to(cam.world_to_cam.dtype))

    def points(self, xyz: np.ndarray) -> np.ndarray:
        return (self.scale * (np.asarray(xyz, np.float64) - np.asarray(self.centre))
                ).astype(np.float32)

    def to_dict(self) -> dict:
        return {"scale": self.scale, "centre": list(self.centre),
                "meaning": "x_model = scale * (x_capture - centre); poses are in the model's "
                           "frame"}


def look_at_similarity(world_to_cams: list[Tensor | np.ndarray]) -> Similarity:
    """The :class:`Similarity` of a capture from its cameras alone: the centre is the point
    nearest to every optical axis (least squares; the cameras' mean plus their mean viewing
    direction when the axes are nearly parallel), the scale puts the median camera at
    ``TARGET_DISTANCE``."""
    origins, dirs = [], []
    for m in world_to_cams:
        m = np.asarray(m, np.float64)
        R, t = m[:3, :3], m[:3, 3]
        origins.append(-R.T @ t)
        dirs.append(R.T @ np.array([0.0, 0.0, 1.0]))
    o, d = np.array(origins), np.array(dirs)
    proj = np.eye(3)[None] - d[:, :, None] * d[:, None, :]  # [N, 3, 3]
    A, b = proj.sum(0), np.einsum("nij,nj->i", proj, o)
    if len(o) >= 2 and np.linalg.cond(A) < 1e4:
        centre = np.linalg.solve(A, b)
    else:  # a forward-facing capture: in front of the cameras
        spread = max(float(np.linalg.norm(o - o.mean(0), axis=1).max()), 1e-3)
        centre = o.mean(0) + d.mean(0) * 4 * spread
    dist = float(np.median(np.linalg.norm(o - centre, axis=1)))
    if not np.isfinite(dist) or dist <= 1e-9:
        raise DatasetError("the capture's cameras all sit at one point")
    return Similarity(TARGET_DISTANCE / dist, tuple(float(x) for x in centre))
