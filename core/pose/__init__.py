"""Pose estimation of a query image against a product's cloud: coarse search over the
training views, then refinement (Levenberg-Marquardt, or the paper's Adam)."""

from .coarse import CoarseConfig, CoarseSearch, Hypothesis
from .config import RefineConfig
from .refine import refine
from .results import PoseDiagnostics, PoseResult

__all__ = ["CoarseConfig", "CoarseSearch", "Hypothesis", "RefineConfig", "refine",
           "PoseDiagnostics", "PoseResult"]
