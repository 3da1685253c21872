"""The starting cloud: points sampled on the visual hull carved from the views' silhouettes
(the white background gives them), coloured by the median of the pixels they project to."""

from __future__ import annotations

import math
from dataclasses import replace

import torch
import torch.nn.functional as F
from torch import Tensor

from ..io.views import View
from ..splat.cloud import GaussianCloud
from .config import TrainConfig


def foreground_mask(image: Tensor, threshold: float = 0.04) -> Tensor:
    """``[H, W]`` bool: pixels that differ from the white background."""
    return (1.0 - image).amax(0) > threshold


@torch.no_grad()
def visual_hull_points(views: list[View], n_points: int, grid: int = 64,
                       vote: float = 0.9, generator: torch.Generator | None = None
                       ) -> tuple[Tensor, Tensor, float]:
    """Points sampled on the surface of the visual hull of the views' silhouettes.

    Returns ``(points [n, 3], rgb [n, 3], voxel_size)``. A voxel is inside when it falls
    on the (dilated) foreground in at least ``vote`` of the views that see it, which
    tolerates a few bad silhouettes (white parts of the object)."""
    cams = [v.camera for v in views]
    half = max(float(c.center.norm()) * math.tan(0.5 * c.fov_x) for c in cams)
    axis = (torch.arange(grid) + 0.5) / grid * 2 * half - half
    voxel = 2 * half / grid
    pts = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    inside = torch.zeros(pts.shape[0])
    seen = torch.zeros(pts.shape[0])
    masks = []
    for v in views:
        m = foreground_mask(v.image).float()[None, None]
        masks.append(F.max_pool2d(m, 5, 1, 2)[0, 0] > 0)
    homo = torch.cat([pts, torch.ones(pts.shape[0], 1)], 1)
    for cam, mask in zip(cams, masks):
        pc = homo @ cam.world_to_cam.T
        z = pc[:, 2]
        u = (cam.fx * pc[:, 0] / z.clamp_min(1e-6) + cam.cx).floor().long()
        vv = (cam.fy * pc[:, 1] / z.clamp_min(1e-6) + cam.cy).floor().long()
        ok = (z > 0) & (u >= 0) & (u < cam.width) & (vv >= 0) & (vv < cam.height)
        seen += ok.float()
        hit = torch.zeros_like(ok)
        hit[ok] = mask[vv[ok], u[ok]]
        inside += hit.float()
    hull = (inside >= vote * seen) & (seen > 0)
    cube = hull.reshape(grid, grid, grid).float()[None, None]
    eroded = -F.max_pool3d(-F.pad(cube, (1,) * 6, value=0.0), 3, 1, 0)
    surface = (cube > 0) & (eroded < 1)
    idx = surface.reshape(-1).nonzero()[:, 0]
    if idx.numel() == 0:
        raise ValueError("the silhouettes carve an empty hull: are the backgrounds white?")
    pick = idx[torch.randint(idx.numel(), (n_points,), generator=generator)]
    points = pts[pick] + (torch.rand(n_points, 3, generator=generator) - 0.5) * voxel
    return points, _median_colour(points, views), voxel


def _median_colour(points: Tensor, views: list[View], max_views: int = 24) -> Tensor:
    """Median over a few views of the pixel each point projects to (occlusion ignored)."""
    step = max(1, len(views) // max_views)
    samples = []
    homo = torch.cat([points, torch.ones(points.shape[0], 1)], 1)
    for v in views[::step]:
        cam = v.camera
        pc = homo @ cam.world_to_cam.T
        z = pc[:, 2].clamp_min(1e-6)
        u = (cam.fx * pc[:, 0] / z + cam.cx).long().clamp(0, cam.width - 1)
        vv = (cam.fy * pc[:, 1] / z + cam.cy).long().clamp(0, cam.height - 1)
        samples.append(v.image[:, vv, u].T)
    return torch.stack(samples).median(0).values


def initial_cloud(views: list[View], config: TrainConfig, generator: torch.Generator) -> GaussianCloud:
    n = min(config.init_points, config.densify.max_gaussians)
    points, rgb, voxel = visual_hull_points(views, n, config.hull_grid, generator=generator)
    cloud = GaussianCloud.from_points(points, rgb.clamp(0.02, 0.98), 0.5 * voxel, opacity=0.1)
    return replace(cloud, low_pass=config.low_pass)
