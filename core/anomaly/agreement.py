"""How far a render at the refined pose agrees with the query, and the calibrated levels of
that agreement below which the detector looks again or does not trust the pose.

:func:`pose_agreement` is the share of the part's pixels where render and query agree.
From the calibration normals' agreements (:mod:`core.anomaly.calibrate`) come two levels,
both ``median - max(UNCERTAIN_Z robust sigmas, floor)`` (:func:`uncertain_level`):

* ``uncertain_below`` (floor :data:`UNCERTAIN_FLOOR`): below it the answer is "uncertain";
* the *second-look* level (floor :data:`SECOND_LOOK_FLOOR`): below it the detector also
  tries the refined pose's other sides (:func:`core.pose.long_axis.other_sides`). On the
  tuning parts no right pose of 149 agreed less than 0.957, while a totem's pose a quarter
  turn off agreed 0.902, above its uncertain level of 0.896 (docs/RESULTS.md, twenty-first
  and twenty-second sessions).

A third, the *restart* level (:func:`restart_level`), is ``median - RESTART_Z robust
sigmas``, never below the second-look level: below it the detector refines the coarse
starts again at the working size (:mod:`core.pose.restarts`) and keeps the result that
:func:`most_agreeing` picks.
"""

from __future__ import annotations

import numpy as np
import torch
from kornia.morphology import opening
from torch import Tensor

from ..pose.silhouette import foreground

AGREE_TOLERANCE = 0.15  # |render - query| (max over RGB) below this: the pixel agrees
MAX_DEFECT_SHARE = 0.5  # compact disagreement over more of the part than this: a lost pose
UNCERTAIN_Z = 4.0  # levels at median - max(z robust sigmas, floor) of the normals' agreement
UNCERTAIN_FLOOR = 0.1
SECOND_LOOK_FLOOR = 0.05
UNCERTAIN_RANGE = (0.3, 0.95)
RESTART_Z = 1.0
# a restarted pose may have up to this many times the lowest photometric loss of the poses
# compared: a right pose with its missing piece showing costs more than a wrong one that
# hides it (the seed-97 bar's Missing/9: 0.0046 against 0.0034; its highest, Missing/6,
# 1.55), an end-to-end flip 3.6-15 times more; 2.0 changed no pose on that bar
# (docs/RESULTS.md, twenty-eighth and twenty-ninth sessions)
RESTART_LOSS_RATIO = 1.6
# agreements this close are one: the lower loss chooses among them. The seed-97 bar's
# Missing/0 found its right pose (agreement 0.9965, loss 0.00724) beside an end-to-end flip
# (0.9973, 0.00896); Missing/9's right pose agrees 0.014 more than the foreshortened one
# (docs/RESULTS.md, thirty-sixth session)
RESTART_AGREEMENT_TIE = 0.005


def pose_agreement(query: Tensor, rendered: Tensor) -> float:
    """Share of the part's pixels (foreground in the query or the render, ``[3, h, w]``
    both) where the render at the refined pose agrees with the query, compact blobs of
    disagreement (a defect: at least 3 px across) counting as agreeing unless they cover
    more than half of the part. Near 1 for a right pose, with or without a defect; far
    lower for a pose that lost the part (thin misaligned edges everywhere, or a part that
    disagrees as a whole)."""
    fg = foreground(query) | foreground(rendered)
    if not fg.any():
        return 1.0
    bad = (query - rendered).abs().amax(0) >= AGREE_TOLERANCE
    blobs = opening(bad.float()[None, None], torch.ones(3, 3, device=bad.device))[0, 0] > 0
    share = float(blobs[fg].float().mean())
    agree = ~bad | blobs if share <= MAX_DEFECT_SHARE else ~bad
    return float(agree[fg].float().mean())


def uncertain_level(agreements, floor: float = UNCERTAIN_FLOOR, z: float = UNCERTAIN_Z
                    ) -> float:
    """The pose agreement below which an answer is "uncertain" (or, with
    ``floor=SECOND_LOOK_FLOOR``, gets the second look), from the calibration normals'
    ``agreements``: median - max(``z`` robust sigmas, ``floor``), clipped to
    :data:`UNCERTAIN_RANGE`."""
    a = np.asarray(agreements, dtype=np.float64)
    med = float(np.median(a))
    sigma = 1.4826 * float(np.median(np.abs(a - med)))
    return float(np.clip(med - max(z * sigma, floor), *UNCERTAIN_RANGE))


def second_look_level(agreements, uncertain_below: float | None) -> float | None:
    """The pose agreement below which the detector tries the pose's other sides: the
    normals' ``agreements`` with :data:`SECOND_LOOK_FLOOR` (:func:`uncertain_level`), never
    below ``uncertain_below``; ``uncertain_below`` itself without agreements."""
    if not agreements:
        return uncertain_below
    return max(uncertain_level(agreements, SECOND_LOOK_FLOOR), uncertain_below or 0.0)


def restart_level(agreements, second_look_below: float | None) -> float | None:
    """The pose agreement below which the detector restarts the coarse starts at the
    working size: the normals' ``agreements`` at :data:`RESTART_Z` robust sigmas below
    their median (no floor; :func:`uncertain_level`), never below ``second_look_below``;
    ``second_look_below`` itself without agreements."""
    if not agreements:
        return second_look_below
    return max(uncertain_level(agreements, 0.0, RESTART_Z), second_look_below or 0.0)


def most_agreeing(losses: list[float], agreements: list[float],
                  ratio: float = RESTART_LOSS_RATIO, tie: float = RESTART_AGREEMENT_TIE) -> int:
    """Index of the pose with the highest agreement among those whose photometric loss is at
    most ``ratio`` times the lowest, of poses given as parallel lists of ``losses`` and
    ``agreements``; of those that agree within ``tie`` of the highest, the one of the lowest
    loss (the first such on a tie)."""
    if not losses or len(losses) != len(agreements):
        raise ValueError("most_agreeing needs one agreement per loss, and at least one pose")
    low = min(losses)
    eligible = [k for k, loss in enumerate(losses) if loss <= ratio * low]
    best = max(agreements[k] for k in eligible)
    return min((k for k in eligible if agreements[k] >= best - tie),
               key=lambda k: (losses[k], k))
