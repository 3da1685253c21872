"""What the rasterizer's stages share: its constants and its output type."""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

NEAR_PLANE = 0.01  # camera-space z below which a Gaussian is culled
ALPHA_MIN = 1.0 / 255.0  # pairs with a smaller alpha are skipped
ALPHA_MAX = 0.99  # alpha is clamped to this
T_MIN = 1e-4  # a pixel stops once its transmittance would fall below this
FOV_CLAMP = 1.3  # x/z, y/z clamped to this times the half field of view in the Jacobian


@dataclass
class RenderOutput:
    """What :func:`render` returns (``H x W`` is the camera's image size)."""

    image: Tensor  # [3, H, W] composited colour over the background
    alpha: Tensor  # [1, H, W] accumulated opacity, 1 - T_final
    depth: Tensor  # [1, H, W] alpha-weighted camera-space z, sum_i z_i alpha_i T_i
    means2d: Tensor  # [N, 2] projected centres in pixels (.grad after backward when grads on)
    radii: Tensor  # [N] int, 3-sigma screen radius in pixels, 0 for culled Gaussians
