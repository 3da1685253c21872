"""Fitting a product's Gaussian cloud to posed defect-free views (3DGS, SH degree 0), and
the training-time pipeline that turns views into a calibrated :class:`ProductModel`."""

from .config import TrainConfig
from .densify import DensifyConfig, DensifyStrategy
from .init import foreground_mask, initial_cloud, visual_hull_points
from .pipeline import build_model
from .train import (
                    TrainingCancelled,
                    TrainProgress,
                    TrainResult,
                    render_quality,
                    scene_extent,
                    split_holdout,
                    train_cloud,
)

__all__ = ["TrainConfig", "DensifyConfig", "DensifyStrategy", "foreground_mask",
           "initial_cloud", "visual_hull_points", "build_model", "TrainingCancelled",
           "TrainProgress", "TrainResult", "render_quality", "scene_extent", "split_holdout",
           "train_cloud"]
