"""The Gaussian cloud, its differentiable rasterizer and the photometric loss."""

from .cloud import DEFAULT_LOW_PASS, GaussianCloud, rgb_to_sh, sh_to_rgb
from .loss import photometric_loss, psnr, ssim
from .raster import RenderOutput, render

__all__ = ["GaussianCloud", "DEFAULT_LOW_PASS", "rgb_to_sh", "sh_to_rgb", "render",
           "RenderOutput", "photometric_loss", "psnr", "ssim"]
