"""Lens distortion, removed once when an image is loaded.

Every later stage (training, rendering, the pose search, scoring) assumes a pinhole camera,
so a photo from a lens with distortion is resampled onto the pinhole camera with the same
intrinsics (``K`` unchanged, :func:`undistort`). The models are COLMAP's / nerfstudio's:

* ``PINHOLE`` (and ``SIMPLE_PINHOLE``): none;
* ``SIMPLE_RADIAL`` ``(k1,)``, ``RADIAL`` ``(k1, k2)``, ``OPENCV`` ``(k1, k2, p1, p2)``,
  ``FULL_OPENCV`` ``(k1, k2, p1, p2, k3, k4, k5, k6)``: OpenCV's rational/polynomial model;
* ``OPENCV_FISHEYE`` ``(k1, k2, k3, k4)``: OpenCV's equidistant fisheye model.

Pixel convention: :class:`core.geometry.Camera` puts pixel ``(u, v)``'s centre at
``(u + 0.5, v + 0.5)`` (as COLMAP does); OpenCV puts it at ``(u, v)``, so the principal point
moves by half a pixel on the way to OpenCV (:func:`opencv_K`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .camera import Camera

# model name -> number of coefficients
MODELS = {"PINHOLE": 0, "SIMPLE_PINHOLE": 0, "SIMPLE_RADIAL": 1, "RADIAL": 2, "OPENCV": 4,
          "FULL_OPENCV": 8, "OPENCV_FISHEYE": 4}


@dataclass(frozen=True)
class Distortion:
    """A lens model and its coefficients (in the order of :data:`MODELS`' comment)."""

    model: str = "PINHOLE"
    coeffs: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"unknown camera model {self.model!r}: one of {sorted(MODELS)}")
        if len(self.coeffs) != MODELS[self.model]:
            raise ValueError(f"camera model {self.model} takes {MODELS[self.model]} distortion "
                             f"coefficients, got {len(self.coeffs)}")
        if not all(np.isfinite(self.coeffs)):
            raise ValueError(f"distortion coefficients must be finite, got {self.coeffs}")

    @property
    def is_none(self) -> bool:
        return not any(self.coeffs)

    @property
    def fisheye(self) -> bool:
        return self.model == "OPENCV_FISHEYE"

    def opencv_coeffs(self) -> np.ndarray:
        """Coefficients in OpenCV's order: ``(k1, k2, p1, p2, k3[, k4, k5, k6])`` for the
        pinhole models, ``(k1, k2, k3, k4)`` for the fisheye."""
        c = [float(x) for x in self.coeffs]
        if self.fisheye or len(c) == 8:  # FULL_OPENCV is already k1 k2 p1 p2 k3 k4 k5 k6
            return np.asarray(c, np.float64)
        return np.asarray((c + [0.0] * 5)[:5], np.float64)

    def to_dict(self) -> dict:
        return {"model": self.model, "coeffs": list(self.coeffs)}


def opencv_K(camera: Camera) -> np.ndarray:
    """``[3, 3]`` float64 intrinsics in OpenCV's pixel convention (centres at integers)."""
    return np.array([[camera.fx, 0.0, camera.cx - 0.5], [0.0, camera.fy, camera.cy - 0.5],
                     [0.0, 0.0, 1.0]])


def undistort(image: np.ndarray, camera: Camera, distortion: Distortion,
              nearest: bool = False) -> np.ndarray:
    """``image [H, W, ...]`` (the camera's size) resampled onto the pinhole camera with
    the same intrinsics; ``nearest`` for masks. Pixels that fall outside the photo repeat
    its border. Returns the image itself when there is no distortion."""
    if distortion.is_none:
        return image
    h, w = image.shape[:2]
    if (w, h) != (camera.width, camera.height):
        raise ValueError(f"image is {w}x{h} but its camera is {camera.width}x{camera.height}")
    K = opencv_K(camera)
    D = distortion.opencv_coeffs()
    if distortion.fisheye:
        mx, my = cv2.fisheye.initUndistortRectifyMap(K, D, np.eye(3), K, (w, h), cv2.CV_32FC1)
    else:
        mx, my = cv2.initUndistortRectifyMap(K, D, None, K, (w, h), cv2.CV_32FC1)
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    out = cv2.remap(image, mx, my, interp, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(image.shape)


def distort_pixels(pixels: np.ndarray, camera: Camera, distortion: Distortion) -> np.ndarray:
    """Where ideal pinhole pixels ``[N, 2]`` (this module's convention) land in the
    distorted photo: what the lens does, for checks and tests."""
    K = opencv_K(camera)
    pts = np.asarray(pixels, np.float64).reshape(-1, 2) - 0.5
    norm = np.stack([(pts[:, 0] - K[0, 2]) / K[0, 0], (pts[:, 1] - K[1, 2]) / K[1, 1],
                     np.ones(len(pts))], 1)[:, None, :]
    D = distortion.opencv_coeffs()
    if distortion.fisheye:
        out, _ = cv2.fisheye.projectPoints(norm, np.zeros(3), np.zeros(3), K, D)
    else:
        out, _ = cv2.projectPoints(norm, np.zeros(3), np.zeros(3), K, D)
    return out.reshape(-1, 2) + 0.5
