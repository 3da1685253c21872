# ruff: noqa: E501, E702  (a measurement script of a closing note)
"""Scoring variants of one class, each calibrated again on the held-out views and evaluated; the
poses are cached across variants (the scoring never moves a pose). A variant is a JSON object
of the comparison's size `z` (default 224), the map blur `b` and RGB shift `s` and the
normal-error field blur `f` (all three in pixels of that grid), and the RGB error's sub-pixel
steps `k` (default DetectConfig's):

    python bench/issue12_scoring_variants.py MODEL CLASS ['{"b": 8, "s": 2, "f": 7}' ...]
    python bench/issue12_scoring_variants.py MODEL CLASS '{"z": 448, "b": 8, "s": 2, "f": 14}'
    python bench/issue12_scoring_variants.py MODEL CLASS '{"k": 1, "b": 4, "s": 1, "f": 7}' '{"k": 3, "b": 4, "s": 1, "f": 7}'
"""
import hashlib
import json
import sys

from core.anomaly import Detector, calibrate
from core.anomaly import detect as D
from core.anomaly import normal_error as NE
from core.anomaly.detect import DetectConfig
from core.evaluation import evaluate_detection
from core.io.layouts import load_test_items
from core.io.model_dir import ProductModel

model_dir, data = sys.argv[1], sys.argv[2]
variants = [dict(b=4, s=1, f=7), dict(b=8, s=1, f=7), dict(b=8, s=2, f=7),
            dict(b=8, s=2, f=14), dict(b=6, s=1, f=7), dict(b=4, s=2, f=7), dict(b=8, s=1, f=14)]
if len(sys.argv) > 3:
    variants = [json.loads(v) for v in sys.argv[3:]]
cache = {}
orig_locate = D.Detector.locate


def locate(self, query, query_alpha=None, raw=None):
    key = hashlib.sha1(query.detach().cpu().numpy().tobytes()).hexdigest()
    if key in cache:
        pose = cache[key]
        return pose, self.compare(query, pose, query_alpha, raw), {"score": 0.0}
    pose, c, t = orig_locate(self, query, query_alpha, raw)
    cache[key] = pose
    return pose, c, t


D.Detector.locate = locate
for v in variants:
    NE.BLUR_SIGMA = float(v["f"])
    model = ProductModel.load(model_dir)
    model.metadata.pop("calibration", None)
    det = Detector(model, config=DetectConfig(score_size=int(v.get("z", 224)),
                                             blur_sigma=float(v["b"]), rgb_shift=int(v["s"]),
                                             rgb_subpixel=int(v.get("k", DetectConfig.rgb_subpixel))))
    views = det.model.holdout_views or det.model.train_views
    cal = calibrate(det, views)
    items = load_test_items(data, det.working_size)
    r = evaluate_detection(det, items)
    pt = " ".join(f"{t[:2]} {x['image_auroc']:.3f}/{x['image_f1_at_threshold']:.3f}/{x['recall']:.2f}"
                  for t, x in r["per_type"].items())
    print(f"{data.split('/')[-1][:6]} {v} thr {cal['image_threshold']:.3f} AUROC {r['image_auroc']:.3f} "
          f"F1 {r['image_f1_at_threshold']:.3f} FA {r['false_alarm_rate']:.2f} rec {r['recall']:.3f} "
          f"unc {r['uncertain_rate']:.3f} pix {r['pixel_auroc']:.4f} aupro {r['aupro']:.3f} | {pt}", flush=True)
