# ruff: noqa: B023, E501, E701, E702, E741  (a one-off measurement script of a closing note)
"""Evaluate a model on its class once; verdicts at the model's (pseudo) threshold and at the
robust threshold from the same calibration normals (the previous default)."""
import json
import sys

import torch

from core.anomaly import Detector
from core.anomaly.calibrate import robust_threshold
from core.evaluation.evaluate import evaluate_detection, verdict_rates
from core.io.layouts import load_test_items

torch.set_num_threads(2)
det = Detector.load(sys.argv[1])
items = load_test_items(sys.argv[2], det.working_size)
kept = []
res = evaluate_detection(det, items, keep=lambda it, r: kept.append(
    (r.score, it.label, it.defect_type, r.label)))
cal = det.model.metadata["calibration"]
rob = robust_threshold(cal["scores"][:cal["views"]])
def robust_label(score, label):
    return label if label == "uncertain" else ("anomalous" if score > rob else "normal")
out = {"after": res, "robust_threshold": rob, "pseudo_threshold": cal["image_threshold"],
       "training": {k: det.model.metadata["training"].get(k) for k in ("seconds", "holdout_psnr", "gaussians")},
       "expected_recall": cal.get("expected_recall")}
rv = [robust_label(s, l) for s, _, _, l in kept]
labs = [y for _, y, _, _ in kept]
out["before"] = verdict_rates(rv, labs)
out["before_per_type"] = {}
for t in sorted({t for _, y, t, _ in kept if y == 1}):
    idx = [i for i, k in enumerate(kept) if k[1] == 0 or k[2] == t]
    out["before_per_type"][t] = verdict_rates([rv[i] for i in idx], [labs[i] for i in idx])
print(json.dumps(out, indent=1))
