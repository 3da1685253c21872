# ruff: noqa: E501  (a measurement script of a closing note)
"""The masked search's finalists off (``DetectConfig.masked_finalists=None``) and on (the
default), interleaved per query, on one class: per query the rotation error, seconds,
renders and the looks that ran; then success, mean and median rotation, median seconds.

    python bench/issue17_masked_finalists_ab.py MODEL CLASS [TYPE,...]
"""
import statistics
import sys
import time

import torch

from core.anomaly import Detector
from core.anomaly.detect import DetectConfig
from core.geometry.se3 import pose_errors
from core.io.layouts import load_test_items
from core.io.model_dir import ProductModel

model = ProductModel.load(sys.argv[1])
dets = {"before": Detector(model, config=DetectConfig(masked_finalists=None)),
        "after": Detector(ProductModel.load(sys.argv[1]), config=DetectConfig())}
types = sys.argv[3].split(",") if len(sys.argv) > 3 else None
res = {k: [] for k in dets}
for it in load_test_items(sys.argv[2], dets["before"].working_size):
    if types and it.defect_type not in types and not (it.label == 0 and "good" in types):
        continue
    line = [f"{it.name:20s}"]
    for k, det in dets.items():
        t = time.perf_counter()
        pose, c, timings, _ = det.locate_photo(det.working_image(it.image))
        s = time.perf_counter() - t
        rot, tr = pose_errors(torch.linalg.inv(pose.world_to_cam.double()), it.camera.cam_to_world.double())
        res[k].append((rot, tr, s, pose.renders))
        line.append(f"{k} {rot:.4f} {s:.2f}s r{pose.renders} {'+'.join(x for x in timings if x in ('masked','turn','sides'))}")
    print(" | ".join(line), flush=True)
for k, r in res.items():
    ok = [x[0] < 0.05 and x[1] < 0.05 for x in r]  # SUCCESS_ROTATION_RAD, SUCCESS_TRANSLATION
    print(k, "n", len(r), "success", sum(ok)/len(r), "rot mean", statistics.mean(x[0] for x in r),
          "median", statistics.median(x[0] for x in r), "median s", statistics.median(x[2] for x in r),
          "renders median", statistics.median(x[3] for x in r))
