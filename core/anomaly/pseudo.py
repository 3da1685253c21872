"""Synthetic 3D defects on a product's own cloud, for calibration before any real defect has
been seen (the three kinds a factory sees):

* ``Missing``: the Gaussians within a ball on the visible surface are deleted;
* ``Burrs``: the Gaussians within a smaller ball are copied and pushed outwards, a lump of
  the part's own colour on its surface;
* ``Stains``: the Gaussians within a ball take a dirt colour.

:func:`pseudo_defect` renders the intact and the defective cloud at a held-out view's
known pose and adds their difference to the real held-out photo, so the defect carries the
photo's real noise and shading around it; its mask is where the two renders differ.
Sizes are drawn as a share of the object's radius (:data:`RADIUS_RANGE`), so that the
calibration sees small and large defects.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ..geometry.camera import Camera
from ..splat.cloud import GaussianCloud, rgb_to_sh
from ..splat.raster import RenderOutput, render

KINDS = ("Burrs", "Missing", "Stains")
RADIUS_RANGE = (0.06, 0.16)  # defect ball radius, as a share of the object's radius
MASK_THRESHOLD = 0.04  # |defective - intact| render difference (max over RGB) in the mask
MIN_MASK_PIXELS = 6
DIRT = ((0.24, 0.15, 0.08), (0.07, 0.07, 0.07), (0.55, 0.26, 0.10), (0.33, 0.45, 0.20),
        (0.85, 0.84, 0.80), (0.45, 0.10, 0.45))


@dataclass
class PseudoDefect:
    """A synthetic defect seen from one held-out view."""

    kind: str
    image: Tensor  # [3, H, W] the real photo with the defect added
    mask: Tensor  # [H, W] bool, where the defect changes the render
    radius: float  # ball radius in world units

    @property
    def area(self) -> float:
        """Share of the image the defect covers."""
        return float(self.mask.float().mean())


def visible_gaussians(cloud: GaussianCloud, camera: Camera,
                      out: RenderOutput | None = None) -> Tensor:
    """Indices of the fairly opaque Gaussians on the surface seen by ``camera`` (their
    centre projects into the image and lies at the render's depth there); ``out`` is the
    cloud's render by ``camera`` when the caller has it already."""
    with torch.no_grad():
        if out is None:
            out = render(cloud, camera)
        depth = (out.depth[0] / out.alpha[0].clamp_min(1e-6))
        homo = torch.cat([cloud.means, torch.ones(len(cloud), 1)], 1) @ camera.world_to_cam.T
        z = homo[:, 2]
        u = (camera.fx * homo[:, 0] / z.clamp_min(1e-6) + camera.cx).floor().long()
        v = (camera.fy * homo[:, 1] / z.clamp_min(1e-6) + camera.cy).floor().long()
        inside = (z > 0) & (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
        ok = inside & (cloud.opacities > 0.2)
        idx = ok.nonzero()[:, 0]
        d = depth[v[idx], u[idx]]
        a = out.alpha[0, v[idx], u[idx]]
        near = ((z[idx] - d).abs() < 0.02 * z[idx]) & (a > 0.9)
        return idx[near]


def defective_cloud(cloud: GaussianCloud, kind: str, centre: Tensor, radius: float,
                    rng: np.random.Generator) -> GaussianCloud:
    """``cloud`` with a ``kind`` defect in the ball of ``radius`` around ``centre [3]``."""
    dist = (cloud.means - centre).norm(dim=1)
    inside = dist < radius
    if kind == "Missing":
        return cloud.subset(~inside)
    if kind == "Stains":
        rgb = torch.tensor(DIRT[int(rng.integers(len(DIRT)))], dtype=cloud.colors.dtype)
        mix = float(rng.uniform(0.5, 0.8))
        colors = cloud.colors.clone()
        colors[inside] = rgb_to_sh((1 - mix) * cloud.rgb[inside] + mix * rgb)
        return GaussianCloud(cloud.means, cloud.log_scales, cloud.quats, cloud.opacity_logits,
                             colors, cloud.low_pass)
    if kind == "Burrs":
        core = dist < 0.6 * radius
        lump = cloud.subset(core)
        outward = centre - cloud.means.mean(0)
        outward = outward / outward.norm().clamp_min(1e-9)
        moved = GaussianCloud(lump.means + outward * (0.8 * radius), lump.log_scales,
                              lump.quats, lump.opacity_logits.clamp_min(2.0), lump.colors,
                              cloud.low_pass)
        return GaussianCloud(*(torch.cat([a, b]) for a, b in
                               zip(cloud.tensors().values(), moved.tensors().values())),
                             low_pass=cloud.low_pass)
    raise ValueError(f"unknown defect kind {kind!r}: one of {KINDS}")


def pseudo_defect(cloud: GaussianCloud, camera: Camera, photo: Tensor, kind: str,
                  rng: np.random.Generator, tries: int = 8) -> PseudoDefect | None:
    """A ``kind`` defect on ``cloud`` seen at the held-out view (``photo [3, H, W]`` taken
    by ``camera``), or ``None`` when no visible one could be drawn in ``tries``."""
    with torch.no_grad():
        intact_out = render(cloud, camera)
    surface = visible_gaussians(cloud, camera, intact_out)
    if surface.numel() == 0:
        return None
    extent = float((cloud.means - cloud.means.mean(0)).norm(dim=1).quantile(0.9))
    intact = intact_out.image
    with torch.no_grad():
        for _ in range(tries):
            centre = cloud.means[surface[int(rng.integers(surface.numel()))]]
            radius = extent * float(rng.uniform(*RADIUS_RANGE))
            broken = render(defective_cloud(cloud, kind, centre, radius, rng), camera).image
            diff = broken - intact
            mask = diff.abs().amax(0) > MASK_THRESHOLD
            if int(mask.sum()) >= MIN_MASK_PIXELS:
                return PseudoDefect(kind, (photo + diff).clamp(0, 1), mask, radius)
    return None
