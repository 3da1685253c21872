# ruff: noqa: E501  (a measurement script of a closing note)
"""The comparison's resolution and blur against the verdicts: for each variant the model is
calibrated again on its held-out views with that ``DetectConfig.score_size`` and
``blur_sigma`` (in score pixels), then every test image of the class is detected.

    python bench/issue12_score_size.py MODEL CLASS 224:4 128:2.3 ...
"""
import sys

import torch

from core.anomaly import Detector, calibrate
from core.anomaly.detect import DetectConfig
from core.evaluation.evaluate import evaluate_detection
from core.io import ProductModel
from core.io.layouts import load_test_items

torch.set_num_threads(2)
for variant in sys.argv[3:]:
    size, blur = variant.split(":")
    model = ProductModel.load(sys.argv[1])
    model.metadata.pop("calibration", None)
    det = Detector(model, config=DetectConfig(score_size=int(size), blur_sigma=float(blur)))
    cal = calibrate(det, model.holdout_views or model.train_views)
    r = evaluate_detection(det, load_test_items(sys.argv[2], det.working_size))
    per = " ".join(f"{t} {v['image_auroc']:.2f}/{v['recall']:.0%}" for t, v in sorted(r.get("per_type", {}).items()))
    print(f"{variant}: image AUROC {r['image_auroc']:.3f}, pixel AUROC {r['pixel_auroc']:.3f}, AUPRO {r['aupro']:.3f}, "
          f"F1 {r['image_f1_at_threshold']:.3f}, false alarms {r['false_alarm_rate']:.0%}, recall {r['recall']:.0%}, "
          f"uncertain {r['uncertain_rate']:.1%}, threshold {cal['image_threshold']:.3g}; per type {per}", flush=True)
