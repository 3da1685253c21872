"""``splatpose calibrate MODEL_DIR``: derive the thresholds again from the model's held-out
defect-free views with the current detector (e.g. after a change of detection settings)."""

from __future__ import annotations

import argparse
import json

from core.anomaly import Detector, calibrate

from ..main import existing_path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", type=existing_path, help="model directory")
    p.add_argument("--margin", type=float, default=0.1,
                   help="relative margin above the normal scores")


def run(args: argparse.Namespace) -> int:
    det = Detector.load(args.model)
    views = det.model.holdout_views or det.model.train_views
    cal = calibrate(det, views, margin=args.margin)
    det.model.save_metadata(args.model)
    print(json.dumps({k: cal[k] for k in ("image_threshold", "pixel_threshold", "views")}))
    return 0
