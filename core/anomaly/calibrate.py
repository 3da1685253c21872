"""Thresholds from defect-free images only: a service must decide before it has seen a
defect.

The whole detection (coarse and fine pose, then scoring) runs on the held-out defect-free
views of the model, whose poses it does not get. Then

* term weights: each term of the anomaly map (RGB, each feature layer) is divided by its
  mean over those views, so that every term counts about equally (the raw feature errors
  of the deeper layers are orders of magnitude larger and would drown the rest; measured on
  a generated class: image AUROC 0.793 -> 0.807, pixel AUROC 0.975 -> 0.982, AUPRO 0.902 ->
  0.926 against the paper's unweighted sum);
* image threshold = median + ``z`` robust standard deviations (1.4826 x the median
  absolute deviation) of the held-out image scores, z = 6. Not the maximum: one held-out
  view whose pose search failed scores like a defect and would lift a max-based threshold
  above most real defects (seen on generated classes: 626 against a median of 31);
* pixel threshold = (1 + margin) x the ``pixel_quantile`` quantile of the map values of
  the held-out views that score below the image threshold.

All are stored in the model's metadata (``calibration``), with the scores they came from.
"""

from __future__ import annotations

import torch

from ..io.views import View


def robust_threshold(scores: list[float], z: float = 6.0) -> float:
    """``median + z * 1.4826 * MAD`` of ``scores`` (at least just above their median)."""
    t = torch.tensor(scores, dtype=torch.float64)
    med = t.median()
    sigma = 1.4826 * (t - med).abs().median()
    return float(med + z * sigma.clamp_min(1e-6 * med.abs().clamp_min(1.0)))


def calibrate(detector, views: list[View], *, margin: float = 0.1,
              pixel_quantile: float = 0.999, z: float = 6.0) -> dict:
    """Run ``detector`` (a :class:`core.anomaly.Detector`) on ``views`` and derive its term
    weights and thresholds; returns the ``calibration`` metadata (also applied)."""
    if not views:
        raise ValueError("calibration needs at least one defect-free view")
    detector.apply_calibration({})  # start uncalibrated: the config's feature distance
    terms = []
    for v in views:
        query = detector.working_image(v.image)
        pose, _ = detector.estimate_pose(query)
        terms.append(detector.error_terms(query, pose)[0])
    means = torch.cat(terms).mean(dim=(0, 2, 3)).clamp_min(1e-12)
    weights = (1.0 / means).tolist()
    maps = [detector.combine(t, weights) for t in terms]
    scores = [float(m.max()) for m in maps]
    image_threshold = robust_threshold(scores, z)
    inliers = [m for m, sc in zip(maps, scores) if sc <= image_threshold]
    pixels = torch.cat([m.flatten() for m in inliers])
    if pixels.numel() > 4_000_000:  # torch.quantile's input limit is 16M; subsample
        pick = torch.randperm(pixels.numel(), generator=torch.Generator().manual_seed(0))
        pixels = pixels[pick[:4_000_000]]
    cal = {
        "image_threshold": image_threshold,
        "pixel_threshold": (1 + margin) * float(torch.quantile(pixels, pixel_quantile)),
        "sensitivity": 0.5,
        "term_weights": weights,
        "feature_distance": detector.feature_distance,
        "statistic": f"image: median + {z} x 1.4826 x MAD of held-out scores; pixel: "
                     f"(1+{margin}) x {pixel_quantile} quantile of the map values of held-out "
                     f"views below the image threshold; terms weighted by 1 / held-out mean; "
                     f"{detector.feature_distance} feature distance",
        "outliers": len(maps) - len(inliers),
        "margin": margin,
        "views": len(views),
        "scores": scores,
        "score_min": min(scores),
        "score_max": max(scores),
    }
    detector.apply_calibration(cal)
    return cal
