"""The paper's refinement: Adam on the screw parameters of a transform of the cloud,
0.8 L1 + 0.2 (1 - SSIM) between render and query (:class:`RefineConfig` ``method="paper"``)."""

from __future__ import annotations

import torch

from ..geometry.camera import Camera
from ..geometry.se3 import screw_to_matrix
from ..splat.loss import photometric_loss
from ..splat.raster import render
from .config import RefineConfig
from .results import PoseResult


def refine_adam(cloud, start: Camera, query, config: RefineConfig, background) -> PoseResult:
    cam = start.to(cloud.device)
    w2c = cam.world_to_cam
    g = torch.Generator().manual_seed(0)
    omega = (torch.randn(3, generator=g) * 1e-6).to(cloud.device).requires_grad_()
    v = (torch.randn(3, generator=g) * 1e-6).to(cloud.device).requires_grad_()
    theta = (torch.randn((), generator=g) * 1e-6).to(cloud.device).requires_grad_()
    opt = torch.optim.Adam([omega, v, theta], lr=config.lr, betas=(0.9, 0.999))
    sched = torch.optim.lr_scheduler.StepLR(opt, config.lr_decay_every, config.lr_decay)
    for _ in range(config.steps):
        T = screw_to_matrix(omega, v, theta)
        out = render(cloud, cam, background, viewmat=w2c @ T)
        loss = photometric_loss(out.image, query)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        final = w2c @ screw_to_matrix(omega, v, theta)
        loss = photometric_loss(render(cloud, cam, background, viewmat=final).image, query)
    return PoseResult(final.detach(), float(loss), config.steps + 1, converged=True)
