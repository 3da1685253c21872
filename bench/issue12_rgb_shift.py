# ruff: noqa: E501  (a measurement script of a closing note)
"""Calibrate a copy of a model with a shift-tolerant RGB error (``DetectConfig.rgb_shift``
score-grid pixels) and evaluate it on its class: one JSON line with the verdict figures,
overall and per type.

    python bench/issue12_rgb_shift.py MODEL CLASS_DIR SHIFT OUT_DIR
    python bench/issue12_rgb_shift.py MODEL CLASS_DIR keep   (the model as calibrated)

OMP_NUM_THREADS sets the torch threads (2 when unset).
"""
import json
import shutil
import sys

import torch

from core.anomaly import Detector, calibrate
from core.anomaly.detect import NORMAL_ERROR, DetectConfig
from core.evaluation.evaluate import evaluate_detection
from core.io import ProductModel
from core.io.layouts import load_test_items

torch.set_num_threads(int(__import__("os").environ.get("OMP_NUM_THREADS", 2)))
model_dir, data, shift = sys.argv[1], sys.argv[2], sys.argv[3]
out = model_dir
if shift != "keep":
    out, shift = sys.argv[4], int(shift)
    shutil.rmtree(out, ignore_errors=True)
    shutil.copytree(model_dir, out)
    model = ProductModel.load(out)
    model.metadata.pop("calibration", None)
    det = Detector(model, config=DetectConfig(rgb_shift=shift))
    calibrate(det, det.model.holdout_views or det.model.train_views)
    det.model.save_extra(out, NORMAL_ERROR)
    det.model.save_metadata(out)
det = Detector.load(out)
shift = det.rgb_shift
items = load_test_items(data, det.working_size)
kept = []
res = evaluate_detection(det, items, keep=lambda it, r: kept.append(
    (it.name, round(r.score, 4), r.label)))
print(json.dumps({"model": model_dir, "shift": shift, "threshold": det.image_threshold, **res,
                  "per_image": kept}))
