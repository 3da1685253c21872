"""Settings of the fine pose refinement (:func:`core.pose.refine`)."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class RefineConfig:
    method: str = "lm"  # "lm" | "paper"
    # paper (Adam)
    steps: int = 175
    lr: float = 0.01
    lr_decay: float = 0.8
    lr_decay_every: int = 100
    # lm
    # longer image side per level, coarse to fine (the last two: the working size, the
    # second without blur); sides above the query's own are clamped to it
    levels: tuple[int, ...] = (32, 64, 128, 128)
    # most LM iterations per level; a level stops sooner once a step gains less than
    # min_decrease. The last level's 12 (4 before) let a start left 0.14 rad off by the coarse
    # levels converge (a thin part's); lego's poses and renders do not change
    # (docs/RESULTS.md, eighteenth session)
    iterations: tuple[int, ...] = (12, 8, 10, 12)
    # with several starting poses: iterations of each at the first level (instead of
    # iterations[0]), and how many of the lowest then run the second level
    screen_iterations: int = 3
    finalists: int = 2
    # from this level on (where it is finer than the level before it, once clamped to the
    # query's size: core.pose.lm.working_masked_levels), blobs where render and query
    # differ by more than outlier_threshold and that are at least outlier_width (odd) px
    # across are left out of the residual (:meth:`core.pose.lm.Level.mask_outliers`); None: never
    outlier_from_level: int | None = 2
    outlier_threshold: float = 0.2
    outlier_width: int = 3
    # where the working-size levels are masked, mask the coarse levels before them too,
    # each at its own size; the candidates are still ranked on their unmasked costs (a
    # wrong pose masks its own disagreement). Unmasked, a missing piece a quarter of a thin
    # part's length pulled its pose 0.3-1.5 rad round at 32 and 64 px, even from a start
    # 0.01 rad off; masked, right poses were lost from starts further off. So the detector
    # searches again with it only where it doubts the pose (DetectConfig.
    # masks_when_uncertain; docs/RESULTS.md, twenty-third session)
    coarse_outliers: bool = False
    # every finalist runs every level and the lowest photometric loss at the working size
    # wins (instead of the best after the second level going on alone)
    finalists_to_end: bool = False
    # from level robust_from_level on (after the screening), the residual is weighed by the
    # Cauchy loss of this scale (intensity of the blurred images; None: plain squares), so
    # that a defect the blob mask misses (a missing part at the coarse levels, a faint
    # stain) pulls the pose less (docs/RESULTS.md, tenth session)
    robust_scale: float | None = 0.1
    robust_from_level: int = 1
    fd_step: float = 1e-3  # finite-difference step (radians / scene units)
    damping: float = 1e-3
    tolerance: float = 1e-5  # stop a level when the step is below this
    max_trials: int = 4  # damping increases per LM iteration before giving up
    # each level renders at this many times its side (at most the query's own) and shrinks
    # the render as the query is shrunk (core.pose.lm.Level). A trained bar's 32 px render,
    # opacities scaled by cloud_at_scale, differed from its 128 px render shrunk by 0.0034
    # (mean square; the shrunk render and query differ by 0.000005 at the truth): good views
    # refined from their true poses walked 0.04 rad away at 32 px, and a missing piece's
    # pull added to that bias. At 2x the bias falls 8x (docs/RESULTS.md, twenty-fourth session)
    supersample: int = 2
    max_renders: int = 320  # budget per query: bounds the latency of hard queries
    # per level: "flow" (image gradient x depth from the same render, no extra render) or
    # "fd" (finite differences, 6 more renders per iteration, the exact linearisation)
    jacobians: tuple[str, ...] = ("flow", "flow", "fd", "fd")
    min_decrease: float = 1e-4  # stop a level when the cost falls by less than this share
    blur_sigma: tuple[float, ...] = (1.0, 0.8, 0.5, 0.0)  # pixels, per level
    # turns of a refined pose about the part's long axis, tried where the detector does not
    # trust the pose (core.pose.long_axis); the brief refinements of each (per screen, flow
    # LM steps at the level before the working size and at the first working-size level,
    # both masked; 0: that level is skipped), and how many of the lowest after them are
    # refined through the working-size levels
    turn_angles: tuple[float, ...] = (-0.4, -0.3, -0.2, -0.1, 0.1, 0.2, 0.3, 0.4)
    turn_screens: tuple[tuple[int, int], ...] = ((0, 5), (8, 3))
    turn_finalists: int = 2
    # the refined pose's other sides, tried where the detector doubts the pose
    # (core.pose.long_axis.other_sides): turns about the part's long axis (rad), each the
    # start of its own refinement through all the levels; (): none
    side_turns: tuple[float, ...] = (math.pi / 2, math.pi, -math.pi / 2)
    # a refinement whose last level stopped at its iteration limit (not converged) runs the
    # levels from outlier_from_level on again, at most this many times, each with its blobs
    # masked afresh at the pose reached (where working_masked_levels masks them; at 64 px
    # and below they run unmasked): on the report bar two such queries went 0.0185 -> 0.0094 and
    # 0.0201 -> 0.0181 rad; lego's poses and renders do not change (docs/RESULTS.md,
    # nineteenth session)
    repeat_unconverged: int = 2
    # a restart's starts (core.pose.restarts) also brought to the query's outline first
    # (core.pose.silhouette.align_silhouette): at most this many steps each (0: not), the
    # Cauchy scale of the outline distances (working-size pixels), and the weight of the
    # motion from the start (px^2 per rad^2 or per squared scene unit), which holds what the
    # outline does not tell (a square bar's turn about its long axis)
    restart_outline_steps: int = 20
    outline_scale_px: float = 3.0
    outline_prior: float = 100.0

    def __post_init__(self) -> None:
        if self.method not in ("lm", "paper"):
            raise ValueError(f"unknown refinement method {self.method!r}: 'lm' or 'paper'")
        if self.finalists < 1:
            raise ValueError(f"finalists must be at least 1, got {self.finalists}")
        if self.outlier_width < 1 or self.outlier_width % 2 == 0 or not self.outlier_threshold > 0:
            raise ValueError("outlier_width must be odd and positive and outlier_threshold "
                             f"positive, got {self.outlier_width} and {self.outlier_threshold}")
        if self.robust_scale is not None and not self.robust_scale > 0:
            raise ValueError(f"robust_scale must be positive or None, got {self.robust_scale}")
        if not (len(self.levels) == len(self.iterations) == len(self.blur_sigma)
                == len(self.jacobians)):
            raise ValueError("levels, iterations, blur_sigma and jacobians need one entry per "
                             "level")
        if self.supersample < 1:
            raise ValueError(f"supersample must be at least 1, got {self.supersample}")
        if (self.restart_outline_steps < 0 or not self.outline_scale_px > 0
                or not self.outline_prior >= 0):
            raise ValueError("restart_outline_steps and outline_prior must be at least 0 and "
                             f"outline_scale_px positive, got {self.restart_outline_steps}, "
                             f"{self.outline_prior} and {self.outline_scale_px}")
        if self.repeat_unconverged < 0:
            raise ValueError(f"repeat_unconverged must be at least 0, got {self.repeat_unconverged}")
        if (any(len(sc) != 2 or min(sc) < 0 or max(sc) < 1 for sc in self.turn_screens)
                or self.turn_finalists < 1):
            raise ValueError("each of turn_screens needs two step counts (at least 0, not "
                             "both 0) and turn_finalists must be at least 1, got "
                             f"{self.turn_screens} and {self.turn_finalists}")
        bad = set(self.jacobians) - {"flow", "fd"}
        if bad:
            raise ValueError(f"unknown Jacobian {sorted(bad)}: 'flow' or 'fd'")
