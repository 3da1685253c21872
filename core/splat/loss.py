"""The photometric loss of 3DGS and SplatPose, and image-quality figures."""

from __future__ import annotations

import torch
from kornia.metrics import ssim as _kornia_ssim
from torch import Tensor

SSIM_WINDOW = 11  # kornia's SSIM window uses sigma 1.5, as 3DGS does


def ssim(a: Tensor, b: Tensor) -> Tensor:
    """Mean SSIM of two images ``[3, H, W]`` or batches ``[B, 3, H, W]`` in [0, 1]."""
    a4, b4 = (x if x.dim() == 4 else x[None] for x in (a, b))
    return _kornia_ssim(a4, b4, SSIM_WINDOW).mean()


def photometric_loss(render: Tensor, target: Tensor, ssim_weight: float = 0.2) -> Tensor:
    """(1 - lambda) L1 + lambda (1 - SSIM), lambda = 0.2 (3DGS, and the paper's Eq. 3)."""
    l1 = (render - target).abs().mean()
    return (1 - ssim_weight) * l1 + ssim_weight * (1 - ssim(render, target))


def psnr(a: Tensor, b: Tensor) -> float:
    """Peak signal-to-noise ratio in dB of images in [0, 1] (``a`` clamped first)."""
    mse = (a.clamp(0, 1) - b).pow(2).mean().clamp_min(1e-12)
    return float(-10 * torch.log10(mse))
