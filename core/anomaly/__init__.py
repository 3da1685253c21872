"""Anomaly scoring: pretrained features, the anomaly map of a query against its render,
calibration of thresholds on defect-free views, and the :class:`Detector` that runs it all."""

from .calibrate import calibrate, robust_threshold
from .detect import DetectConfig, DetectionResult, Detector, normalize_score
from .features import FeatureExtractor
from .score import anomaly_map, combine_terms, error_terms, image_score, resize_map

__all__ = ["calibrate", "robust_threshold", "DetectConfig", "DetectionResult", "Detector",
           "normalize_score", "FeatureExtractor", "anomaly_map", "combine_terms",
           "error_terms", "image_score", "resize_map"]
