"""A start brought to the query's outline: silhouette alignment by ICP.

A thin part has a narrow photometric basin at the working size: turned 0.2 rad off, a bar a
few pixels wide no longer overlaps itself, and the residual has no slope towards the truth.
Its outline still does: every outline pixel of the render has a nearest outline pixel of the
query, however far. :func:`align_silhouette` moves a start so that the two outlines meet
(Levenberg-Marquardt on 2D point distances, both ways, each outline pixel moved by its rendered
surface point's flow, :func:`core.pose.lm.surface_motion`; a Cauchy weight of scale
``scale_px`` so that the outline of a missing piece, far from anything in the query, pulls
little). The outline alone does not pin the pose (a bar's foreshortening against its
distance): the start only has to land in the basin of the photometric refinement that
follows (:func:`core.pose.restarts.restart_at_working_size`).

Part and background are told apart by :func:`foreground` (the query isolated on white), as
the pose agreement does (:func:`core.anomaly.agreement.pose_agreement`).
"""

from __future__ import annotations

import numpy as np
import torch
from kornia.morphology import erosion
from scipy.ndimage import distance_transform_edt
from torch import Tensor

from ..geometry.camera import Camera
from ..geometry.se3 import se3_exp
from ..splat.cloud import GaussianCloud
from ..splat.raster import render
from .lm import surface_motion

FOREGROUND = 0.04  # a pixel that differs from the white background by more than this is the part
MIN_OUTLINE_PX = 8  # fewer outline pixels than this: nothing to align


def outline(part: Tensor) -> Tensor:
    """The part's outline ``[H, W]`` (bool): its pixels with a 3x3 neighbour off the part."""
    inner = erosion(part.float()[None, None], torch.ones(3, 3, device=part.device))[0, 0] > 0.5
    return part & ~inner


def foreground(image: Tensor) -> Tensor:
    """``[H, W]`` bool: the pixels of ``image [3, H, W]`` (on white) that show the part."""
    return (1 - image.clamp(0, 1)).amax(0) > FOREGROUND


class _Outlines:
    """The query's outline and, per render, both ways' point residuals and their cost."""

    def __init__(self, query: Tensor, scale_px: float):
        self.scale = scale_px
        self.query = outline(foreground(query)).cpu().numpy()
        self.qy, self.qx = np.nonzero(self.query)
        # for every pixel, the nearest pixel of the query's outline
        self.nearest_query = distance_transform_edt(~self.query, return_indices=True)[1]

    def terms(self, cloud: GaussianCloud, camera: Camera, viewmat: Tensor, background: Tensor):
        """(depth ``[H, W]``, render outline pixels, their residual ``[N1, 2]``, the render
        outline pixels nearest each query outline pixel, that residual ``[N2, 2]``, cost)
        at ``viewmat``, or None where the render shows too little of the part."""
        with torch.no_grad():
            out = render(cloud, camera, background, viewmat=viewmat)
        part = outline(foreground(out.image)).cpu().numpy()
        ry, rx = np.nonzero(part)
        if len(ry) < MIN_OUTLINE_PX:
            return None
        a = out.alpha[0].double().cpu()
        z = torch.where(a > 0.01, out.depth[0].double().cpu() / a.clamp_min(1e-6),
                        torch.ones_like(a))
        ny, nx = self.nearest_query[0][ry, rx], self.nearest_query[1][ry, rx]
        r1 = torch.from_numpy(np.stack([rx - nx, ry - ny], 1)).double()
        nearest_render = distance_transform_edt(~part, return_indices=True)[1]
        py, px = nearest_render[0][self.qy, self.qx], nearest_render[1][self.qy, self.qx]
        r2 = torch.from_numpy(np.stack([px - self.qx, py - self.qy], 1)).double()
        cost = sum(float(self._rho(r).mean()) for r in (r1, r2))
        return z, (ry, rx), r1, (py, px), r2, cost

    def _rho(self, r: Tensor) -> Tensor:
        return self.scale ** 2 * torch.log1p((r ** 2).sum(1) / self.scale ** 2)


def align_silhouette(cloud: GaussianCloud, camera: Camera, query: Tensor, background: Tensor,
                     iterations: int = 20, scale_px: float = 3.0, damping: float = 1e-3,
                     max_trials: int = 5, prior: float = 0.0) -> tuple[Tensor, int]:
    """``camera``'s pose (world-to-camera ``[4, 4]``) moved so that the render's outline
    meets the outline of ``query [3, H, W]`` (the part on white, ``camera``'s size), and the
    renders it took. Levenberg-Marquardt on the mean Cauchy distance of each outline pixel
    to the other outline's nearest, both ways, at most ``iterations`` steps; the pose as it
    was where the query or the render shows no outline."""
    start = camera.world_to_cam
    outlines = _Outlines(query, scale_px)
    if len(outlines.qy) < MIN_OUTLINE_PX:
        return start, 0
    base = start.double()
    T = torch.eye(4, dtype=torch.float64, device=start.device)
    current, renders = outlines.terms(cloud, camera, start, background), 1
    if current is None:
        return start, renders
    lam = damping
    moved = torch.zeros(6, dtype=torch.float64)  # the steps taken so far (their sum)
    for _ in range(iterations):
        z, (ry, rx), r1, (py, px), r2, cost = current
        du, dv = surface_motion(camera, z, base.cpu())
        JtJ = torch.zeros(6, 6, dtype=torch.float64)
        Jtr = torch.zeros(6, dtype=torch.float64)
        for (yy, xx), r in (((ry, rx), r1), ((py, px), r2)):
            yy, xx = torch.from_numpy(np.asarray(yy)), torch.from_numpy(np.asarray(xx))
            J = torch.stack([du[:, yy, xx].T, dv[:, yy, xx].T], 1)  # [N, 2, 6]
            w = 1.0 / (1.0 + (r ** 2).sum(1) / scale_px ** 2) / len(r)  # IRLS, per way's mean
            Jw = (J * w[:, None, None]).reshape(-1, 6)
            JtJ += Jw.T @ J.reshape(-1, 6)
            Jtr += Jw.T @ r.reshape(-1)
        improved = False
        JtJ += prior * torch.eye(6, dtype=torch.float64)
        Jtr += prior * moved
        for _ in range(max_trials):
            A = JtJ + lam * torch.diag(JtJ.diagonal().clamp_min(1e-12))
            delta = -torch.linalg.solve(A, Jtr)
            T_new = se3_exp(delta).to(T) @ T
            renders += 1
            new = outlines.terms(cloud, camera, (base @ T_new).to(start.dtype), background)
            if new is not None and new[-1] < cost:
                T, current, improved = T_new, new, True
                moved = moved + delta
                lam = max(lam / 3, 1e-7)
                break
            lam *= 4
        if not improved or float(delta.norm()) < 1e-5:
            break
    return (base @ T).to(start.dtype), renders
