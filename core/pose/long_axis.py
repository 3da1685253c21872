"""A second look for thin parts: the refined pose turned about the part's long axis.

A thin part (a bar, a shaft) looks nearly the same turned a little about its long axis. At
the coarse levels, where nothing is masked, a defect such as a missing piece pulls the pose
0.15-0.4 rad round that axis. The working-size levels then polish the wrong turn, although
with the defect masked the truth costs 3.6-17 times less there (docs/RESULTS.md, seventeenth
session).

:func:`turn_about_long_axis` turns the refined pose by each of
``RefineConfig.turn_angles`` about the long axis. That axis is the largest principal axis of
the Gaussians' opacity-weighted means, through their weighted centroid, in world
coordinates. Each turn is refined briefly, once per ``turn_screens`` entry (flow-Jacobian
steps at the level before the working size, then at the first working-size level; defect
blobs masked, Cauchy residual). Neither screen alone ranks the right turn first on the
report bar (docs/RESULTS.md, eighteenth session):
- where the turned starts are still 0.2-0.3 off in translation, five steps at 128 px rank
  the right turns third to sixth; from 64 px they come first, 0.003 rad from the truth;
- where a turn starts 0.07 rad from the truth, the 64 px steps pull it 0.22 rad away
  (the missing piece); with the 128 px screen as well, that query ends 0.003 rad off.
The ``turn_finalists`` lowest of all the screened turns are each refined through the
working-size levels (a pass that stops at its iteration limit goes on,
``RefineConfig.repeat_unconverged``), and the best of them is kept where its photometric
loss is below the refined pose's.

:func:`other_sides` looks at the part's other sides. A totem can look like itself a quarter
turn round its long axis, and when every coarse start lies on the wrong side the refinement
polishes that side (hard class 00, good/7: 1.53 rad off, docs/RESULTS.md, twenty-first
session). The refined pose turned by each of ``RefineConfig.side_turns`` is refined through
all the levels, each on its own, and the lowest is kept where its photometric loss is below
the pose's. The sides are not screened against each other at a coarse level: there they
look alike, which is why the coarse stage chose the wrong one (on a column with one knob,
a screening at 24 px ranked a side half a turn off first). Nor does a brief refinement of
each do: on good/7 the right side, 0.19 rad off at its start, still fits worse than the
wrong pose after five steps at 128 px, and ends within 0.01 rad of the truth only when
refined from 32 px on.
"""

from __future__ import annotations

from dataclasses import replace

import torch
from torch import Tensor

from ..geometry.camera import Camera
from ..geometry.se3 import so3_exp
from ..splat import photometric_loss, render
from ..splat.cloud import GaussianCloud
from .config import RefineConfig
from .lm import levels_for, refine_lm, working_masked_levels
from .results import PoseResult


def principal_axes(cloud: GaussianCloud) -> tuple[Tensor, Tensor, Tensor]:
    """(centroid ``[3]``, variances ``[3]`` ascending, unit axes ``[3, 3]`` as columns in the
    same order) of the cloud in world coordinates: the opacity-weighted mean of the
    Gaussians' centres and the eigen-decomposition of their weighted covariance (float64)."""
    means = cloud.means.detach().double()
    w = cloud.opacities.detach().double().reshape(-1)
    centre = (means * w[:, None]).sum(0) / w.sum().clamp_min(1e-12)
    d = means - centre
    cov = (d * w[:, None]).T @ d / w.sum().clamp_min(1e-12)
    variances, axes = torch.linalg.eigh(cov)
    return centre, variances, axes


def long_axis(cloud: GaussianCloud) -> tuple[Tensor, Tensor]:
    """(centroid ``[3]``, unit long axis ``[3]``) of the cloud in world coordinates: the
    principal axis of the largest variance (:func:`principal_axes`)."""
    centre, _, axes = principal_axes(cloud)
    return centre, axes[:, -1]


def turned(world_to_cam: Tensor, centre: Tensor, axis: Tensor, angle: float) -> Tensor:
    """``world_to_cam [4, 4]`` of a camera that sees the part turned by ``angle`` rad about
    ``axis`` (unit, through ``centre``): the part's motion applied before the camera."""
    a, c = axis.detach().double().cpu(), centre.detach().double().cpu()
    rot = so3_exp(angle * a)
    motion = torch.eye(4, dtype=torch.float64)
    motion[:3, :3], motion[:3, 3] = rot, c - rot @ c
    return (world_to_cam.detach().double().cpu() @ motion).to(world_to_cam)


def working_levels(config: RefineConfig, side: int) -> list[tuple[int, int, float, str]]:
    """The levels (side, iterations, blur, Jacobian) whose defect blobs are masked for a
    query of longer side ``side`` at the working size
    (:func:`core.pose.lm.working_masked_levels`); empty when none are
    (no mask, or a query smaller than the masked levels, or the paper's Adam refinement)."""
    if config.method != "lm":
        return []
    levels = levels_for(config, side)
    return [levels[i] for i in working_masked_levels(config, side)]


def _masked_run(masked: RefineConfig, levels: list[tuple[int, int, float, str]]) -> RefineConfig:
    """``masked`` (masks and Cauchy residual from its first level) run through ``levels``
    (side, iterations, blur, Jacobian)."""
    return replace(masked, levels=tuple(lv[0] for lv in levels),
                   iterations=tuple(lv[1] for lv in levels),
                   blur_sigma=tuple(lv[2] for lv in levels),
                   jacobians=tuple(lv[3] for lv in levels))


def masked_from_the_start(config: RefineConfig) -> RefineConfig:
    """``config`` with the defect blobs masked and the Cauchy residual from its first level."""
    return replace(config, outlier_from_level=0, robust_from_level=0)


def working_size_run(config: RefineConfig, side: int) -> RefineConfig | None:
    """``config`` run through its working-size levels only (:func:`working_levels`, for a
    query of longer side ``side``), masked from the first step
    (:func:`masked_from_the_start`); None where there are none."""
    levels = working_levels(config, side)
    return _masked_run(masked_from_the_start(config), levels) if levels else None


def other_sides(cloud: GaussianCloud, camera: Camera, pose: PoseResult, query: Tensor,
                config: RefineConfig, background: Tensor | None = None) -> PoseResult:
    """``pose`` (of ``query [3, H, W]``; ``camera``: the query's camera at that pose) or the
    best of the refinements started from its turns by ``config.side_turns`` about the
    cloud's long axis, whichever has the lower photometric loss (:mod:`core.pose.long_axis`).
    The result counts every render of the search; its ``diagnostics`` are ``pose``'s with
    ``turn_rad`` set to the winning start's turn when it is kept. The paper's Adam
    refinement: ``pose``."""
    if config.method != "lm" or not config.side_turns:
        return pose
    background = background if background is not None else torch.ones(3, device=cloud.device)
    query = query.to(cloud.device)
    centre, axis = long_axis(cloud)
    with torch.no_grad():
        base = float(photometric_loss(render(cloud, camera.with_pose(pose.world_to_cam),
                                             background).image, query))
    renders, sides = pose.renders + 1, []
    for angle in config.side_turns:
        start = camera.with_pose(turned(pose.world_to_cam, centre, axis, angle))
        r = refine_lm(cloud, [start], query, config, background)
        renders += r.renders
        sides.append((r.loss, angle, r))
    loss, angle, side = min(sides, key=lambda s: s[0])
    if not loss < base:
        return replace(pose, renders=renders)
    return replace(side, renders=renders, hypothesis=pose.hypothesis,
                   diagnostics=replace(pose.diagnostics, turn_rad=float(angle)))


def turn_about_long_axis(cloud: GaussianCloud, camera: Camera, pose: PoseResult,
                         query: Tensor, config: RefineConfig,
                         background: Tensor | None = None) -> PoseResult:
    """``pose`` (of ``query [3, H, W]``; ``camera``: the query's camera at that pose) or a
    turn of it about the cloud's long axis, refined, whichever has the lower photometric
    loss (:mod:`core.pose.long_axis`). The result counts every render of the search; its
    ``diagnostics`` are ``pose``'s with ``turn_rad`` set when a turn is kept."""
    levels = working_levels(config, max(camera.width, camera.height))
    if not levels or not config.turn_angles:
        return pose
    background = background if background is not None else torch.ones(3, device=cloud.device)
    query = query.to(cloud.device)
    first = config.outlier_from_level
    before = levels_for(config, max(camera.width, camera.height))[max(first - 1, 0)]
    masked = masked_from_the_start(config)
    screens = [_masked_run(masked, [(lv[0], n, lv[2], "flow")
                                    for lv, n in zip((before, levels[0]), steps) if n > 0])
               for steps in config.turn_screens]
    full = _masked_run(masked, levels)
    centre, axis = long_axis(cloud)
    with torch.no_grad():
        base = float(photometric_loss(render(cloud, camera.with_pose(pose.world_to_cam),
                                             background).image, query))
    renders, briefs = 1, []
    for angle in config.turn_angles:
        start = camera.with_pose(turned(pose.world_to_cam, centre, axis, angle))
        for quick in screens:
            r = refine_lm(cloud, [start], query, quick, background)
            renders += r.renders
            briefs.append((r.loss, angle, r))
    finals = []
    for _, angle, brief in sorted(briefs, key=lambda b: b[0])[:config.turn_finalists]:
        r = refine_lm(cloud, [camera.with_pose(brief.world_to_cam)], query, full, background)
        renders += r.renders
        finals.append((r.loss, angle, r))
    _, angle, final = min(finals, key=lambda f: f[0])
    if not final.loss < base:
        return replace(pose, renders=pose.renders + renders)
    return replace(final, renders=pose.renders + renders, hypothesis=pose.hypothesis,
                   diagnostics=replace(pose.diagnostics, turn_rad=float(angle)))
