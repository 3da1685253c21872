"""Seed point clouds for training: a COLMAP model's ``points3D`` or a ``.ply`` (positions
``x, y, z``; colours ``red, green, blue`` when present), in the capture's world."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .colmap import is_colmap, read_colmap_points
from .images import DatasetError

MAX_POINTS = 5_000_000


def read_points(path: str | Path) -> np.ndarray:
    """``[N, 3]`` float32 positions of a ``.ply`` file or a COLMAP model folder."""
    p = Path(path)
    if p.is_dir():
        if not is_colmap(p):
            raise DatasetError(f"{p}: not a COLMAP model folder (points3D) nor a .ply file")
        xyz, _ = read_colmap_points(p)
    else:
        from plyfile import PlyData, PlyParseError

        try:
            ply = PlyData.read(str(p))
            v = ply["vertex"]
            xyz = np.stack([np.asarray(v[k], np.float64) for k in ("x", "y", "z")], 1)
        except (OSError, KeyError, ValueError, IndexError, PlyParseError) as e:
            raise DatasetError(f"{p}: not a point cloud .ply with x, y, z vertices ({e})"
                               ) from None
    if len(xyz) == 0:
        raise DatasetError(f"{p}: no points")
    if len(xyz) > MAX_POINTS:
        raise DatasetError(f"{p}: {len(xyz)} points; at most {MAX_POINTS}")
    if not np.all(np.isfinite(xyz)):
        raise DatasetError(f"{p}: non-finite point coordinates")
    return xyz.astype(np.float32)
