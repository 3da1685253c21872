"""The normal-error field: how large the anomaly map of a defect-free photo is, per Gaussian.

A model reconstructs some regions of its part worse than others (a thin edge, a concave
corner, a region few training views saw). Calibration splats each held-out normal's anomaly
map back onto the Gaussians that drew it, with the rasterizer's own blending weights
(:func:`splat_back`: the gradient of a render with unit colours); a Gaussian's field value is
the weighted mean of the normal maps over the pixels it covers. Detection renders the field
at the refined pose (:meth:`NormalErrorField.at`) and divides the query's map by
``field + level``: ``level`` (the median peak of the field over the normals) keeps the
division from blowing up where the part reconstructs well, and off the part, where the
field is 0, the map is divided by ``level`` alone.

Chosen on three tuning classes (generator v1 seed 0, classes 00 and 01; v2 seed 5, class 00;
``bench/issue12_noise_field.py``): mean image AUROC 0.976 -> 0.980, false alarms at the
calibrated threshold 7 % -> 3 % at about the same F1 and recall; ``level`` at 1x the median
peak (0.25x, 0.5x and 2x were measured). On five classes never tuned on: F1 0.921 -> 0.936,
false alarms 10 -> 8 %, recall 89 -> 91 % (docs/RESULTS.md).
"""

from __future__ import annotations

from dataclasses import replace

import torch
from torch import Tensor

from ..geometry.camera import Camera
from ..splat.cloud import SH_C0, GaussianCloud, rgb_to_sh
from ..splat.raster import render
from .score import gaussian_blur

BLUR_SIGMA = 7.0  # map pixels (of the 224 px map): the field's footprint is widened like the map's
MIN_COVER = 0.02  # blurred alpha below this: off the part, field 0
PRIOR_WEIGHT = 0.5  # a Gaussian no normal saw gets about the normals' median peak


def splat_back(cloud: GaussianCloud, camera: Camera, amap: Tensor) -> tuple[Tensor, Tensor]:
    """``(sum_p w_i(p) amap(p), sum_p w_i(p))`` per Gaussian ``[N]`` for a map ``amap [h, w]``
    at ``camera``'s resolution, ``w_i(p)`` the blending weight of Gaussian ``i`` in pixel ``p``
    (the gradient of one render with unit colours over a black background)."""
    colours = rgb_to_sh(torch.ones_like(cloud.colors)).requires_grad_(True)
    with torch.enable_grad():
        out = render(replace(cloud.detach(), colors=colours), camera,
                     torch.zeros(3, device=cloud.means.device))
        loss = (out.image[0] * amap.to(out.image)).sum() + out.image[1].sum()
        (grad,) = torch.autograd.grad(loss, colours)
    return grad[:, 0] / SH_C0, grad[:, 1] / SH_C0


def field_values(num: Tensor, den: Tensor, prior: float) -> Tensor:
    """Field values ``[N]`` from :func:`splat_back`'s sums over the normals (``prior``: the
    value of a Gaussian no normal saw)."""
    return (num + PRIOR_WEIGHT * prior) / (den + PRIOR_WEIGHT)


class NormalErrorField:
    """A field value per Gaussian ``[N]`` (map units) and the ``level`` added before dividing."""

    def __init__(self, cloud: GaussianCloud, value: Tensor, level: float):
        if value.shape != (len(cloud),):
            raise ValueError(f"the normal-error field has {tuple(value.shape)} values for "
                             f"{len(cloud)} Gaussians; calibrate the model again")
        if not level > 0:
            raise ValueError(f"the normal-error level must be positive, got {level}")
        value = value.to(cloud.means).clamp_min(0.0)
        self.value, self.level = value, float(level)
        self._cloud = replace(cloud.detach(), colors=rgb_to_sh(value[:, None].expand(-1, 3)))

    @torch.no_grad()
    def at(self, camera: Camera, size: int) -> Tensor:
        """The field seen by ``camera`` as a ``[size, size]`` map (the anomaly map's grid),
        blurred and normalised by the blurred coverage; 0 off the part."""
        out = render(self._cloud, camera, torch.zeros(3, device=self.value.device))
        both = torch.stack([out.image[0], out.alpha[0]])[None]
        both = torch.nn.functional.interpolate(both, size=(size, size), mode="bilinear",
                                               align_corners=False)
        num, cover = gaussian_blur(both, BLUR_SIGMA)[0]
        return num / cover.clamp_min(0.05) * (cover > MIN_COVER)

    def normalise(self, amap: Tensor, camera: Camera) -> Tensor:
        """``amap [S, S] / (field at camera + level)``."""
        return amap / (self.at(camera, amap.shape[-1]).to(amap) + self.level)
