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
"""

from __future__ import annotations

import numpy as np
import torch
from kornia.morphology import opening
from torch import Tensor

AGREE_TOLERANCE = 0.15  # |render - query| (max over RGB) below this: the pixel agrees
FOREGROUND = 0.04  # a pixel differs from the white background by more than this
MAX_DEFECT_SHARE = 0.5  # compact disagreement over more of the part than this: a lost pose
UNCERTAIN_Z = 4.0  # levels at median - max(z robust sigmas, floor) of the normals' agreement
UNCERTAIN_FLOOR = 0.1
SECOND_LOOK_FLOOR = 0.05
UNCERTAIN_RANGE = (0.3, 0.95)


def pose_agreement(query: Tensor, rendered: Tensor) -> float:
    """Share of the part's pixels (foreground in the query or the render, ``[3, h, w]``
    both) where the render at the refined pose agrees with the query, compact blobs of
    disagreement (a defect: at least 3 px across) counting as agreeing unless they cover
    more than half of the part. Near 1 for a right pose, with or without a defect; far
    lower for a pose that lost the part (thin misaligned edges everywhere, or a part that
    disagrees as a whole)."""
    fg = ((1 - query).amax(0) > FOREGROUND) | ((1 - rendered).amax(0) > FOREGROUND)
    if not fg.any():
        return 1.0
    bad = (query - rendered).abs().amax(0) >= AGREE_TOLERANCE
    blobs = opening(bad.float()[None, None], torch.ones(3, 3, device=bad.device))[0, 0] > 0
    share = float(blobs[fg].float().mean())
    agree = ~bad | blobs if share <= MAX_DEFECT_SHARE else ~bad
    return float(agree[fg].float().mean())


def uncertain_level(agreements, floor: float = UNCERTAIN_FLOOR) -> float:
    """The pose agreement below which an answer is "uncertain" (or, with
    ``floor=SECOND_LOOK_FLOOR``, gets the second look), from the calibration normals'
    ``agreements``: median - max(:data:`UNCERTAIN_Z` robust sigmas, ``floor``), clipped to
    :data:`UNCERTAIN_RANGE`."""
    a = np.asarray(agreements, dtype=np.float64)
    med = float(np.median(a))
    sigma = 1.4826 * float(np.median(np.abs(a - med)))
    return float(np.clip(med - max(UNCERTAIN_Z * sigma, floor), *UNCERTAIN_RANGE))


def second_look_level(agreements, uncertain_below: float | None) -> float | None:
    """The pose agreement below which the detector tries the pose's other sides: the
    normals' ``agreements`` with :data:`SECOND_LOOK_FLOOR` (:func:`uncertain_level`), never
    below ``uncertain_below``; ``uncertain_below`` itself without agreements."""
    if not agreements:
        return uncertain_below
    return max(uncertain_level(agreements, SECOND_LOOK_FLOOR), uncertain_below or 0.0)
