"""The optional gsplat backend (CUDA, float32)."""

from __future__ import annotations

import torch
from torch import Tensor

from ...geometry.camera import Camera
from ..cloud import GaussianCloud
from .spec import NEAR_PLANE, RenderOutput


def gsplat_usable(device: torch.device, dtype: torch.dtype) -> bool:
    if device.type != "cuda" or dtype != torch.float32:
        return False
    try:
        import gsplat  # noqa: F401
    except ImportError:
        return False
    return True


def render_gsplat(cloud: GaussianCloud, camera: Camera, background: Tensor,
                   viewmat: Tensor) -> RenderOutput:
    from gsplat import rasterization

    K = torch.tensor([[camera.fx, 0.0, camera.cx], [0.0, camera.fy, camera.cy],
                      [0.0, 0.0, 1.0]], dtype=viewmat.dtype, device=viewmat.device)
    colors, alphas, meta = rasterization(
        cloud.means, cloud.quats, cloud.log_scales.exp(), torch.sigmoid(cloud.opacity_logits),
        cloud.rgb, viewmat[None], K[None], camera.width, camera.height,
        near_plane=NEAR_PLANE, eps2d=float(cloud.low_pass), packed=False,
        backgrounds=background[None], render_mode="RGB+D")
    means2d = meta["means2d"][0]  # [N, 2], a view of gsplat's [1, N, 2]
    if means2d.requires_grad:  # hand gsplat's gradient of its [1, N, 2] to the view
        meta["means2d"].register_hook(lambda g: setattr(means2d, "grad", g[0]))
    radii = meta["radii"][0]  # [N] (older gsplat) or [N, 2] (per axis, newer)
    if radii.dim() == 2:
        radii = radii.max(-1).values
    colors = colors[0].permute(2, 0, 1)  # [4, H, W]
    return RenderOutput(colors[:3], alphas[0].permute(2, 0, 1), colors[3:4],
                        means2d, radii.long())

