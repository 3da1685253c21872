"""Thresholds from defect-free images only: a service must decide before it has seen a
defect.

The whole detection (coarse and fine pose, then scoring) runs on the held-out defect-free
views of the model, whose poses it does not get. Then

* image threshold = (1 + margin) x the largest held-out image score;
* pixel threshold = (1 + margin) x the ``pixel_quantile`` quantile of all held-out map
  values.

Both are stored in the model's metadata (``calibration``), with the scores they came from.
"""

from __future__ import annotations

import torch

from .datasets import View


def calibrate(detector, views: list[View], *, margin: float = 0.1,
              pixel_quantile: float = 0.999) -> dict:
    """Run ``detector`` (a :class:`core.detect.Detector`) on ``views`` and derive its
    thresholds; returns the ``calibration`` metadata (also applied to the detector)."""
    if not views:
        raise ValueError("calibration needs at least one defect-free view")
    scores, maps = [], []
    for v in views:
        query = detector._working_image(v.image)
        pose, _ = detector.estimate_pose(query)
        amap, _ = detector.score(query, pose)
        scores.append(float(amap.max()))
        maps.append(amap.flatten())
    pixels = torch.cat(maps)
    if pixels.numel() > 4_000_000:  # torch.quantile's input limit is 16M; subsample
        pixels = pixels[torch.randperm(pixels.numel(), generator=torch.Generator().manual_seed(0))[:4_000_000]]
    cal = {
        "image_threshold": (1 + margin) * max(scores),
        "pixel_threshold": (1 + margin) * float(torch.quantile(pixels, pixel_quantile)),
        "sensitivity": 0.5,
        "statistic": f"image: (1+{margin}) x max held-out score; pixel: (1+{margin}) x "
                     f"{pixel_quantile} quantile of held-out map values",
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
