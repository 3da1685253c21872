"""The starting cloud, coloured by the median of the pixels its points project to.

* ``object`` models (the part on white): points sampled on the visual hull carved from the
  views' silhouettes; a given point cloud (COLMAP's ``points3D``, a ``.ply``) replaces them
  when at least ``MIN_SEED_POINTS`` of its points fall inside the silhouettes (3DGS's own
  initialisation, the background's points left out);
* ``scene`` models (everything in view is the product, no silhouettes): the given point
  cloud, or points drawn uniformly in the ball the cameras surround (3DGS's random start).

Seeded Gaussians start with the median distance to their 3 nearest neighbours as their size.
"""

from __future__ import annotations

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


MIN_SEED_POINTS = 500


def silhouette_votes(points: Tensor, views: list[View]) -> tuple[Tensor, Tensor]:
    """For ``points [N, 3]``: (in how many views each falls on the dilated foreground, in
    how many it is seen at all), both ``[N]`` float."""
    inside = torch.zeros(points.shape[0])
    seen = torch.zeros(points.shape[0])
    homo = torch.cat([points, torch.ones(points.shape[0], 1)], 1)
    for v in views:
        cam = v.camera
        m = foreground_mask(v.image).float()[None, None]
        mask = F.max_pool2d(m, 5, 1, 2)[0, 0] > 0
        pc = homo @ cam.world_to_cam.T
        z = pc[:, 2]
        u = (cam.fx * pc[:, 0] / z.clamp_min(1e-6) + cam.cx).floor().long()
        vv = (cam.fy * pc[:, 1] / z.clamp_min(1e-6) + cam.cy).floor().long()
        ok = (z > 0) & (u >= 0) & (u < cam.width) & (vv >= 0) & (vv < cam.height)
        seen += ok.float()
        hit = torch.zeros_like(ok)
        hit[ok] = mask[vv[ok], u[ok]]
        inside += hit.float()
    return inside, seen


@torch.no_grad()
def visual_hull_points(views: list[View], n_points: int, grid: int = 64,
                       vote: float = 0.9, generator: torch.Generator | None = None
                       ) -> tuple[Tensor, Tensor, float]:
    """Points sampled on the surface of the visual hull of the views' silhouettes.

    Returns ``(points [n, 3], rgb [n, 3], voxel_size)``. A voxel is inside when it falls
    on the (dilated) foreground in at least ``vote`` of the views that see it, which
    tolerates a few bad silhouettes (white parts of the object)."""
    cams = [v.camera for v in views]
    # the half-width of the cube: what the widest view direction (x or y) covers at the
    # camera's distance from the origin
    half = max(float(c.center.norm()) * max(0.5 * c.width / c.fx, 0.5 * c.height / c.fy)
               for c in cams)
    axis = (torch.arange(grid) + 0.5) / grid * 2 * half - half
    voxel = 2 * half / grid
    pts = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    inside, seen = silhouette_votes(pts, views)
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


def _knn_scale(points: Tensor, k: int = 3) -> float:
    """Median distance of a point to its ``k`` nearest neighbours (on a subset)."""
    sub = points[torch.linspace(0, len(points) - 1, min(len(points), 4000)).long()]
    d = torch.cdist(sub, sub)
    d.fill_diagonal_(float("inf"))
    return float(d.topk(k, largest=False).values.mean(1).median().clamp_min(1e-6))


def _subset(points: Tensor, n: int, generator: torch.Generator) -> Tensor:
    if len(points) <= n:
        return points
    return points[torch.randperm(len(points), generator=generator)[:n]]


def initial_cloud(views: list[View], config: TrainConfig, generator: torch.Generator,
                  points: Tensor | None = None) -> GaussianCloud:
    """The starting cloud for ``config.mode``; ``points [N, 3]`` a seed point cloud in the
    views' world (optional)."""
    n = min(config.init_points, config.densify.max_gaussians)
    if config.mode == "scene":
        if points is not None and len(points) >= MIN_SEED_POINTS:
            pts = _subset(points.float(), n, generator)
        else:
            radius = float(torch.stack([v.camera.center for v in views]).norm(dim=1).median())
            d = torch.randn(n, 3, generator=generator)
            r = radius * torch.rand(n, 1, generator=generator) ** (1 / 3)
            pts = d / d.norm(dim=1, keepdim=True) * r
        scale = _knn_scale(pts)
    else:
        pts = None
        if points is not None:
            inside, seen = silhouette_votes(points.float(), views)
            kept = points.float()[(inside >= 0.9 * seen) & (seen > 0)]
            if len(kept) >= MIN_SEED_POINTS:
                pts = _subset(kept, n, generator)
                scale = _knn_scale(pts)
        if pts is None:
            pts, _, voxel = visual_hull_points(views, n, config.hull_grid, generator=generator)
            scale = 0.5 * voxel
    rgb = _median_colour(pts, views)
    cloud = GaussianCloud.from_points(pts, rgb.clamp(0.02, 0.98), scale, opacity=0.1)
    return replace(cloud, low_pass=config.low_pass)
