"""Textured backgrounds behind generated parts: a belt, a tray, a cluttered station.

``backdrop(rng, h, w)`` is an ``[h, w, 3]`` float image in [0.12, 0.85]: smooth coloured
blotches, a weave of fine stripes and a few straight edges, never near white (so that the
part cannot be told from it by colour alone). Training views get a new backdrop each (the
part was photographed in many places) and a mask; the test views share one, the station's
plate (``<class>/background.png``), which detection is given.
"""

from __future__ import annotations

import cv2
import numpy as np


def backdrop(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    base = rng.uniform(0.25, 0.6, 3)
    coarse = rng.uniform(-0.18, 0.18, (max(2, h // 12), max(2, w // 12), 3))
    img = base + cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    angle = rng.uniform(0, np.pi)
    period = rng.uniform(3.0, 7.0)
    stripes = np.sin((xx * np.cos(angle) + yy * np.sin(angle)) * 2 * np.pi / period)
    img += 0.05 * stripes[..., None] * rng.uniform(0.5, 1.0, 3)
    for _ in range(int(rng.integers(1, 4))):  # edges of a tray or a fixture
        a = rng.uniform(0, np.pi)
        side = (xx - w * rng.uniform(0.1, 0.9)) * np.cos(a) + (yy - h * rng.uniform(0.1, 0.9)) * np.sin(a) > 0
        img += np.where(side[..., None], rng.uniform(-0.12, 0.12, 3), 0.0)
    return np.clip(img, 0.12, 0.85)


def composite(rgb: np.ndarray, coverage: np.ndarray, background: np.ndarray) -> np.ndarray:
    """A ray-cast image on white (``rgb [h, w, 3]``, the part's ``coverage [h, w]``) put
    over ``background [h, w, 3]``."""
    return np.clip(rgb + (1.0 - coverage[..., None]) * (background - 1.0), 0.0, 1.0)
