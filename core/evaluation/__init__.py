"""Measurement: detection and segmentation metrics, evaluation of a detector on a test set,
overlays for people, and the benchmarks (rasterizer speed, the MAD-style table)."""

from .evaluate import evaluate_detection, evaluate_pose, subset
from .metrics import aupro, f1_at_threshold, image_auroc, pixel_auroc, pro_curve
from .overlays import heatmap_overlay, save_overlay

__all__ = ["evaluate_detection", "evaluate_pose", "subset", "aupro", "f1_at_threshold",
           "image_auroc", "pixel_auroc", "pro_curve", "heatmap_overlay", "save_overlay"]
