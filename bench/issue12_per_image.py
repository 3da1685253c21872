# ruff: noqa: E501  (a measurement script of a closing note)
"""One detection pass over a class's test images, one record per image: score, verdict, pose
agreement, the refinement's residual, the pose error against the true camera, and the true
camera's direction from the origin and its elevation; with the calibration's normal and
pseudo-defect scores. What the false alarms are made of, and the input of
``issue12_view_prior.py``.

    python bench/issue12_per_image.py MODEL CLASS OUT.json
"""
import json
import math
import sys

import torch

from core.anomaly import Detector
from core.geometry.se3 import pose_errors
from core.io.layouts import load_test_items

torch.set_num_threads(2)
det = Detector.load(sys.argv[1])
rows = []
for it in load_test_items(sys.argv[2], det.working_size):
    r = det.detect(it.image)
    truth = it.camera.cam_to_world
    eye = truth[:3, 3].double()
    rot, trans = pose_errors(r.pose.cam_to_world.cpu(), truth)
    rows.append(dict(name=it.name, label=it.label, type=it.defect_type, score=r.score,
                     verdict=r.label, agreement=r.pose_agreement, residual=r.pose.loss,
                     rot=rot, trans=trans, direction=(eye / eye.norm()).tolist(),
                     elev=math.degrees(math.asin(float(eye[2] / eye.norm())))))
    print(f"{it.name:22s} score {r.score:8.3f} {r.label:9s} agreement {r.pose_agreement:.3f} "
          f"rot {rot:.4f} trans {trans:.4f} elevation {rows[-1]['elev']:5.1f}", file=sys.stderr, flush=True)
cal = det.model.metadata["calibration"]
keys = ("scores", "views", "pseudo_defects", "image_threshold", "f1_threshold", "robust_threshold",
        "uncertain_below", "pose_agreement_normal")
json.dump({"rows": rows, "cal": {k: cal.get(k) for k in keys}}, open(sys.argv[3], "w"), indent=1)
