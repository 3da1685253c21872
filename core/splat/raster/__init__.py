"""The differentiable Gaussian rasterizer (``render``), split along its stages:
``projection`` -> ``tiles`` -> ``composite``, and an optional ``gsplat_backend``.
The contract (conventions, culling, compositing) is in :mod:`core.splat.raster.api`."""

from .api import render
from .spec import ALPHA_MAX, ALPHA_MIN, NEAR_PLANE, T_MIN, RenderOutput

__all__ = ["render", "RenderOutput", "NEAR_PLANE", "ALPHA_MIN", "ALPHA_MAX", "T_MIN"]
