"""Cameras of a generated class: training poses on a sphere (elevation rings x azimuths,
like MAD-Sim's 14 x 15), test poses drawn at random on the same sphere and elevation band,
all looking at the origin with the world's +z up."""

from __future__ import annotations

import math

import numpy as np

from ..geometry.camera import Camera
from .config import SynthConfig


def rings_for(n_views: int) -> tuple[int, int]:
    """(elevation rings, azimuths per ring) for about ``n_views`` views (15 azimuths as in
    MAD-Sim when there are 30 views or more); :func:`training_cameras` spreads exactly
    ``n_views`` over the rings."""
    if n_views < 1:
        raise ValueError("need at least one training view")
    az = 15 if n_views >= 30 else max(1, round(math.sqrt(2 * n_views)))
    return max(1, round(n_views / az)), az


def camera_at(elevation: float, azimuth: float, config: SynthConfig) -> Camera:
    """A camera on the sphere (angles in radians) looking at the origin, world +z up."""
    ce = math.cos(elevation)
    eye = config.radius * np.array([ce * math.cos(azimuth), ce * math.sin(azimuth),
                                    math.sin(elevation)])
    return Camera.look_at(eye.tolist(), [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], config.fov_x,
                          config.size, config.size)


def training_cameras(config: SynthConfig) -> list[Camera]:
    """Exactly ``config.train_views`` cameras on :func:`rings_for`'s elevation rings, the
    views spread as evenly as possible over the rings (the first rings get one more)."""
    n = config.train_views
    rings, _ = rings_for(n)
    e0, e1 = (math.radians(e) for e in config.elevation_deg)
    elevations = np.linspace(e0, e1, rings) if rings > 1 else [0.5 * (e0 + e1)]
    cams = []
    for r, e in enumerate(elevations):
        az = n // rings + (1 if r < n % rings else 0)
        cams += [camera_at(float(e), 2 * math.pi * k / az, config) for k in range(az)]
    return cams


def random_camera(rng: np.random.Generator, config: SynthConfig) -> Camera:
    """A camera at a random direction (uniform on the sphere's elevation band)."""
    e0, e1 = (math.radians(e) for e in config.elevation_deg)
    elevation = math.asin(rng.uniform(math.sin(e0), math.sin(e1)))
    return camera_at(elevation, rng.uniform(0.0, 2 * math.pi), config)
