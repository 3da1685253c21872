"""A look again from the coarse starts, at the working size only.

A thin part with a missing end looks, at 32 and 64 px, like the whole part turned a little
towards the camera: the coarse levels pull even a start near the truth to that
foreshortened pose (on the seed-97 bar's Missing/2, refined from the true camera, to
0.21 rad off; 32 px costs 0.00086 at the truth, 0.00014 there). At the working size, with
the missing piece masked, the truth fits better, and a start refined there alone keeps it.
Refined at the working size alone, the coarse starts also undo an end-to-end flip that the
first search settled on (docs/RESULTS.md, twenty-eighth session).

:func:`restart_at_working_size` refines each coarse start through the working-size levels,
the defect blobs masked from the first step. A start 0.15-0.3 rad off (the nearest training
view of a thin part) may lie outside that photometric basin: each is refined a second
time, first brought to the query's outline (:func:`core.pose.silhouette.align_silhouette`,
``RefineConfig.restart_outline_steps``). Neither start alone does: on a bar missing its end
the outline pulls some starts to the foreshortened pose, and on the seed-97 bar the
aligned starts alone won one query and lost another (docs/RESULTS.md, thirty-sixth
session). Which result to keep is the detector's choice
(:func:`core.anomaly.agreement.most_agreeing`): the photometric loss alone prefers the pose
that hides a missing piece.
"""

from __future__ import annotations

from dataclasses import replace

from torch import Tensor

from ..geometry.camera import Camera
from ..splat.cloud import GaussianCloud
from .config import RefineConfig
from .lm import refine_lm
from .long_axis import working_size_run
from .results import PoseResult
from .silhouette import align_silhouette


def restart_at_working_size(cloud: GaussianCloud, camera: Camera, pose: PoseResult,
                            query: Tensor, config: RefineConfig,
                            background: Tensor) -> list[PoseResult]:
    """Each of ``pose``'s coarse starts (``pose.diagnostics.candidates_world_to_cam``, with
    ``camera``'s intrinsics) refined on ``query [3, H, W]`` through the working-size levels
    only, defect blobs masked and the Cauchy residual from the first step
    (:func:`core.pose.long_axis.working_size_run`), and where
    ``config.restart_outline_steps``, each also aligned to the query's outline first (two
    results per start, the aligned one second). Each result counts its own renders.
    Empty where there are no such levels (a query no larger than the coarse levels, the
    paper's Adam) or no starts."""
    masked = working_size_run(config, max(camera.width, camera.height))
    starts = pose.diagnostics.candidates_world_to_cam
    if masked is None or not starts:
        return []
    query = query.to(cloud.device)
    found = []
    for w2c in starts:
        start = camera.with_pose(w2c.to(camera.world_to_cam))
        found.append(refine_lm(cloud, [start], query, masked, background))
        if config.restart_outline_steps:  # and the same start on the query's outline
            aligned, renders = align_silhouette(cloud, start, query, background,
                                                config.restart_outline_steps,
                                                config.outline_scale_px,
                                                prior=config.outline_prior)
            refined = refine_lm(cloud, [camera.with_pose(aligned)], query, masked, background)
            found.append(replace(refined, renders=refined.renders + renders))
    return found
