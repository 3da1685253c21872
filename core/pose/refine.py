"""Fine pose refinement: align a render of the cloud with a query image.

The camera stays at its starting pose ``w2c``; a rigid transform ``T`` is applied to the
whole cloud, which is the same as rendering with the view matrix ``w2c @ T`` (the
rasterizer's ``viewmat``). The refined camera is therefore ``world_to_cam = w2c @ T``.

Methods:

* ``paper``: the paper's and reference code's refinement. ``T = exp([S] theta)`` with the
  screw axis ``S = (omega, v)`` and ``theta`` near zero, Adam on 0.8 L1 + 0.2 (1 - SSIM)
  for k = 175 steps at full resolution, learning rate 0.01 decaying by 0.8 every 100 steps.
* ``lm``: Levenberg-Marquardt on the 6 twist parameters of a left perturbation
  ``T <- exp(delta) T`` (world frame, the object sits at the origin), coarse to fine in
  resolution, stopping when the step or the cost change is small. The residual is the
  per-pixel colour difference of Gaussian-blurred images. The 6-column Jacobian is, per
  level, either the *flow* Jacobian (image gradient of the render times the motion of each
  pixel's surface point, back-projected with the render's depth: no extra render, an
  approximation that ignores occlusion changes) or one-sided *finite differences* of
  renders without gradients (6 renders per iteration, the exact linearisation, so the
  optimum is the residual's own). The default takes flow at 32 and 64 px and finite
  differences at the working size (128 px: first on images blurred by 0.5 px, then
  unblurred): on lego that is more accurate than finite differences throughout (mean
  translation error 0.0094 vs 0.0097) with 90 renders instead of 199.

  Several hypotheses: each runs ``screen_iterations`` at the coarsest level; the
  ``finalists`` lowest then run the second level, and the lowest of them goes on (at
  32 px alone, a pose turned by 60-90 deg can fit a near-symmetric object better than the
  right one). Each level first leaves out the blobs where the render and the query
  disagree (:meth:`core.pose.lm.Level.mask_outliers`): a missing brick or a burr would
  otherwise pull the pose towards hiding it. That is done from ``outlier_from_level`` on
  (the working size) and, with ``coarse_outliers``, at the coarse levels before it too:
  unmasked there, a missing piece a quarter of a thin part's length pulled its pose
  0.3-1.5 rad round; masked there, right poses were lost from starts further off (the
  detector searches again with the masks where it doubts a pose:
  ``DetectConfig.masks_when_uncertain``). The candidates are ranked on their unmasked
  costs all the same (:func:`core.pose.lm.lm_iterations`): a wrong pose masks its own
  disagreement, and ranked on the masked costs 13 of the tuning bar's 40 queries ended
  about half a turn off, 11 of them right before (docs/RESULTS.md, twenty-third session).
  A query of 64 px and below has no masked level
  (:func:`core.pose.lm.masked_levels`). From ``robust_from_level`` on (after the
  screening, so that the hypotheses are ranked on the plain squares), the squares are
  replaced by the Cauchy loss ``c^2 log(1 + (r / c)^2)``, ``c = robust_scale``, minimised
  by iteratively reweighted least squares: a defect the mask misses (a faint stain) pulls
  the pose less. Where the last level stops at its iteration limit, the levels from
  ``outlier_from_level`` on run again (``repeat_unconverged``), each masking its blobs
  afresh at the pose reached where it is masked.

Every render is counted (``PoseResult.renders``).
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..geometry.camera import Camera
from ..splat.cloud import GaussianCloud
from .adam import refine_adam
from .config import RefineConfig
from .lm import refine_lm
from .results import PoseResult


def refine(cloud: GaussianCloud, starts: list[Camera], query: Tensor,
           config: RefineConfig | None = None, background: Tensor | None = None) -> PoseResult:
    """Refine the pose of ``query [3, H, W]`` from the starting cameras ``starts`` (their
    intrinsics must describe the query at its own resolution)."""
    config = config or RefineConfig()
    if not starts:
        raise ValueError("refine needs at least one starting camera")
    background = background if background is not None else torch.ones(3, device=cloud.device)
    query = query.to(cloud.device)
    if config.method == "paper":
        return refine_adam(cloud, starts[0], query, config, background)
    return refine_lm(cloud, starts, query, config, background)
