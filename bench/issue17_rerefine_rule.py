# ruff: noqa: E501  (a measurement script of a closing note)
"""Where the rule for a second pose refinement after an exposure drift (a drift above
``DetectConfig.rerefine_drift`` and a correction that fits the render better) skips one the
drift alone would have asked for. Per model and condition: how many queries drifted above
the threshold, and which of them are not refined again now.

    python bench/issue17_rerefine_rule.py mad|nerf CONDITIONS MODEL=DATA ...

``mad``: a class's test images (all of them); ``nerf``: a NeRF-synthetic scene's test views
(all 200). Conditions as in ``issue17_rerefine_drift.py`` (``plain,bright1.2,...``). A query
isolated by a station rule (a grey border, a plate) is always refined again and not counted.
"""
import sys

import torch

import core.anomaly.detect as detect
from core.anomaly.detect import Detector
from core.io import load_nerf_test
from core.io.layouts import load_test_items

CONDITIONS = {"plain": lambda x: x, "bright0.8": lambda x: (x * 0.8).clamp(0, 1),
              "bright1.2": lambda x: (x * 1.2).clamp(0, 1),
              "gamma0.8": lambda x: x.clamp(0, 1) ** 0.8,
              "gamma1.2": lambda x: x.clamp(0, 1) ** 1.2}

torch.set_num_threads(2)
asked: list[bool] = []
rule = detect.correction_fits_better


def logged(query, corrected, rendered):
    """The rule as detection asks it (only for a drift above the threshold), logged."""
    asked.append(rule(query, corrected, rendered))
    return asked[-1]


detect.correction_fits_better = logged
kind, conditions = sys.argv[1], sys.argv[2].split(",")
for pair in sys.argv[3:]:
    model, data = pair.split("=")
    det = Detector.load(model)
    items = (load_nerf_test(data, det.working_size, split="test") if kind == "nerf"
             else load_test_items(data, det.working_size))
    for name in conditions:
        above, skipped = 0, []
        for it in items:
            asked.clear()
            det.locate_photo(det.working_image(CONDITIONS[name](it.image)))
            above += len(asked)
            skipped += [it.name for fits in asked if not fits]
        print(f"{model} {name}: {above} of {len(items)} drifted above {det.config.rerefine_drift}; not refined again now: {skipped}", flush=True)
