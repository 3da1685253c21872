# ruff: noqa: E501  (a measurement script of a closing note)
"""The uncertain level's floor, offline: detect every test image of a calibrated model once,
then give the verdicts at the stored uncertain level and at the level the calibration's
normals give with other floors (core.anomaly.calibrate.uncertain_level). An image below a level is "uncertain"; others keep their
label. (A higher level would also try the turn about the long axis on more images; that is
not simulated, so the uncertain rates are upper bounds.)

    python bench/issue17_uncertain_floor.py MODEL CLASS 0.1 0.05
"""
import json
import sys

import torch

from core.anomaly import Detector
from core.anomaly.agreement import uncertain_level
from core.evaluation.evaluate import verdict_rates
from core.io.layouts import load_test_items

torch.set_num_threads(2)
det = Detector.load(sys.argv[1])
cal = det.model.metadata["calibration"]
rows = []
for it in load_test_items(sys.argv[2], det.working_size):
    r = det.detect(it.image)
    base = "anomalous" if r.score > det.effective_thresholds()[0] else "normal"
    rows.append((it.name, it.label, r.pose_agreement, base, r.label))
print(f"stored level {det.uncertain_below:.4f}")
for floor in map(float, sys.argv[3:]):
    level = uncertain_level(cal["pose_agreement_normal"], floor)
    verdicts = ["uncertain" if a < level else b for _, _, a, b, _ in rows]
    rates = verdict_rates(verdicts, [y for _, y, _, _, _ in rows])
    flagged = [n for (n, _, a, _, _) in rows if a < level]
    print(f"floor {floor}: level {level:.4f} " + json.dumps({k: round(v, 4) for k, v in rates.items()}) + f" uncertain: {flagged}", flush=True)
print("lowest agreements:", sorted((round(a, 3), n) for n, _, a, _, _ in rows)[:5])
