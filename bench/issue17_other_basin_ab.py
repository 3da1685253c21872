# ruff: noqa: E501  (a measurement script of a closing note)
"""The refinement's other-basin finalist off (``RefineConfig.other_basin_finalist=None``) and
on (the default), interleaved per query, each query located as detection locates it: per
query the rotation and translation errors, seconds, renders and the looks that ran; then
success, mean and median errors, median seconds.

    python bench/issue17_other_basin_ab.py MODEL mad|nerf DATA [LIMIT]

``mad``: DATA is a class of the MAD layout (every test image unless LIMIT); ``nerf``: a
NeRF-synthetic scene (its first LIMIT test views spread evenly, default 40).
"""
import statistics
import sys
import time
from dataclasses import replace

import torch

from core.anomaly import Detector
from core.anomaly.detect import DetectConfig
from core.evaluation.evaluate import SUCCESS_ROTATION_RAD, SUCCESS_TRANSLATION, subset
from core.geometry.se3 import pose_errors
from core.io import load_nerf_test
from core.io.layouts import load_test_items
from core.io.model_dir import ProductModel

torch.set_num_threads(2)
off = DetectConfig()
off = replace(off, refine=replace(off.refine, other_basin_finalist=None))
dets = {"off": Detector(ProductModel.load(sys.argv[1]), config=off),
        "on": Detector(ProductModel.load(sys.argv[1]), config=DetectConfig())}
size = dets["off"].working_size
limit = int(sys.argv[4]) if len(sys.argv) > 4 else None
if sys.argv[2] == "nerf":
    items = subset(load_nerf_test(sys.argv[3], size), limit or 40)
else:
    items = subset(load_test_items(sys.argv[3], size), limit)
res = {k: [] for k in dets}
for it in items:
    line = [f"{it.name:20s}"]
    for k, det in dets.items():
        t = time.perf_counter()
        pose, c, timings, _ = det.locate_photo(det.working_image(it.image))
        s = time.perf_counter() - t
        rot, tr = pose_errors(pose.cam_to_world.double(), it.camera.cam_to_world.double())
        res[k].append((rot, tr, s, pose.renders))
        line.append(f"{k} {rot:.4f} {tr:.4f} {s:.2f}s r{pose.renders} {'+'.join(x for x in timings if x in ('masked', 'turn', 'sides'))}")
    print(" | ".join(line), flush=True)
for k, r in res.items():
    ok = [x[0] < SUCCESS_ROTATION_RAD and x[1] < SUCCESS_TRANSLATION for x in r]
    print(f"{k}: n {len(r)}, success {sum(ok) / len(r):.3f}, rotation mean {statistics.mean(x[0] for x in r):.5f} "
          f"median {statistics.median(x[0] for x in r):.5f} rad, translation mean {statistics.mean(x[1] for x in r):.5f} "
          f"median {statistics.median(x[1] for x in r):.5f}, median {statistics.median(x[2] for x in r):.2f} s, "
          f"renders median {statistics.median(x[3] for x in r)}")
