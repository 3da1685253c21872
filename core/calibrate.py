"""Thresholds from defect-free images only: a service must decide before it has seen a
defect.

The whole detection (coarse and fine pose, then scoring) runs on the held-out defect-free
views of the model, whose poses it does not get. Then

* term weights: each term of the anomaly map (RGB, each feature layer) is divided by its
  mean over those views, so that every term counts about equally (the raw feature errors
  of the deeper layers are orders of magnitude larger and would drown the rest; measured on
  a generated class: image AUROC 0.793 -> 0.807, pixel AUROC 0.975 -> 0.982, AUPRO 0.902 ->
  0.926 against the paper's unweighted sum);
* image threshold = (1 + margin) x the largest held-out image score;
* pixel threshold = (1 + margin) x the ``pixel_quantile`` quantile of all held-out map
  values.

All are stored in the model's metadata (``calibration``), with the scores they came from.
"""

from __future__ import annotations

import torch

from .datasets import View


def calibrate(detector, views: list[View], *, margin: float = 0.1,
              pixel_quantile: float = 0.999) -> dict:
    """Run ``detector`` (a :class:`core.detect.Detector`) on ``views`` and derive its term
    weights and thresholds; returns the ``calibration`` metadata (also applied)."""
    if not views:
        raise ValueError("calibration needs at least one defect-free view")
    terms = []
    for v in views:
        query = detector._working_image(v.image)
        pose, _ = detector.estimate_pose(query)
        terms.append(detector.error_terms(query, pose)[0])
    means = torch.cat(terms).mean(dim=(0, 2, 3)).clamp_min(1e-12)
    detector.term_weights = (1.0 / means).tolist()
    maps = [detector.combine(t) for t in terms]
    scores = [float(m.max()) for m in maps]
    pixels = torch.cat([m.flatten() for m in maps])
    if pixels.numel() > 4_000_000:  # torch.quantile's input limit is 16M; subsample
        pixels = pixels[torch.randperm(pixels.numel(), generator=torch.Generator().manual_seed(0))[:4_000_000]]
    cal = {
        "image_threshold": (1 + margin) * max(scores),
        "pixel_threshold": (1 + margin) * float(torch.quantile(pixels, pixel_quantile)),
        "sensitivity": 0.5,
        "term_weights": detector.term_weights,
        "statistic": f"image: (1+{margin}) x max held-out score; pixel: (1+{margin}) x "
                     f"{pixel_quantile} quantile of held-out map values; terms weighted by "
                     f"1 / their held-out mean",
        "margin": margin,
        "views": len(views),
        "scores": scores,
        "score_min": min(scores),
        "score_max": max(scores),
    }
    detector.model.metadata["calibration"] = cal
    detector.image_threshold = cal["image_threshold"]
    detector.pixel_threshold = cal["pixel_threshold"]
    detector.sensitivity = 0.5
    detector._score_range = (cal["score_min"], cal["score_max"])
    return cal
