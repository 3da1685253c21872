"""What pose estimation returns: the refined pose and typed diagnostics of how it was found."""

from __future__ import annotations

from dataclasses import dataclass, field

from torch import Tensor

from ..geometry.se3 import invert_rigid, rotation_to_quaternion


@dataclass
class PoseDiagnostics:
    """How a pose was found (for evaluation and logs; detection does not depend on it)."""

    coarse_view: int | None = None  # training view of the winning coarse hypothesis
    coarse_world_to_cam: Tensor | None = None  # [4, 4] that hypothesis before refinement
    candidates_world_to_cam: list[Tensor] = field(default_factory=list)  # every coarse start
    screen_costs: list[float] = field(default_factory=list)  # per hypothesis, coarsest level
    masked_share: float = 0.0  # largest share of pixels left out as defect-like blobs
    # margin to the second-best basin: the lowest screening cost of a start that ended the
    # screening in another basin (:data:`core.pose.lm.BASIN_ROTATION_RAD` away or more),
    # over the winner's own, less 1; below 0 another basin screened better; None: every
    # start screened into the winner's basin (or there was one start)
    basin_margin: float | None = None
    # the turn about the part's long axis (rad) that replaced the refined pose, or the
    # other side it was refined from (core.pose.long_axis); None: none was tried or none
    # was better
    turn_rad: float | None = None


@dataclass
class PoseResult:
    """The refined pose of the query camera."""

    world_to_cam: Tensor  # [4, 4] OpenCV axes
    loss: float  # final 0.8 L1 + 0.2 (1 - SSIM) at the query's working resolution
    renders: int
    converged: bool
    hypothesis: int = 0  # index of the starting pose that won
    diagnostics: PoseDiagnostics = field(default_factory=PoseDiagnostics)

    @property
    def cam_to_world(self) -> Tensor:
        return invert_rigid(self.world_to_cam.double()).float()

    @property
    def quaternion_wxyz(self) -> Tensor:
        """Rotation of camera-to-world (OpenCV axes) as a unit quaternion, w >= 0."""
        q = rotation_to_quaternion(self.cam_to_world[:3, :3].double()).float()
        return -q if q[0] < 0 else q

    @property
    def translation(self) -> Tensor:
        """Camera centre in world coordinates (camera-to-world translation)."""
        return self.cam_to_world[:3, 3]
