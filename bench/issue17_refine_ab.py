# ruff: noqa: E501  (a measurement script of a closing note)
"""The default pose search against one with some DetectConfig or RefineConfig fields changed, interleaved query by
query in one process (the machine's noise hits both alike), each pose located as detection
locates it (``Detector.locate_photo``). Per query, for each: the rotation error, the
translation error, seconds and the looks again that ran (GAINED / LOST where one succeeds
and the other not); then per variant
the success rate (SUCCESS_ROTATION_RAD and SUCCESS_TRANSLATION), mean and median rotation
error, mean translation error and the median and 90th percentile of the seconds per query
(the pose search, scoring left out, as ``eval-pose`` times it).

    python bench/issue17_refine_ab.py MODEL DATA FIELD=VALUE [FIELD=VALUE ...]

DATA: a class directory (MAD layout) or a NeRF scene (its test split); FIELD: a
DetectConfig or RefineConfig field of a number or a flag (``supersample=4``,
``restarts_when_doubtful=0``). ``LIMIT`` in
the environment: the first images only. OMP_NUM_THREADS sets the torch threads (2 when unset).
"""
import os
import statistics
import sys
import time
from dataclasses import fields, replace
from pathlib import Path

import torch

from core.anomaly import Detector
from core.evaluation.evaluate import SUCCESS_ROTATION_RAD, SUCCESS_TRANSLATION, subset
from core.geometry.se3 import pose_errors
from core.io.layouts import load_nerf_test, load_test_items

torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", 2)))
model, data = sys.argv[1], sys.argv[2]
config = Detector.load(model).config
detect_types = {f.name: type(f.default) for f in fields(config)}
refine_types = {f.name: type(f.default) for f in fields(config.refine)}
detect_changes, refine_changes = {}, {}
for arg in sys.argv[3:]:
    key, _, value = arg.partition("=")
    for types, changes in ((detect_types, detect_changes), (refine_types, refine_changes)):
        if types.get(key) in (int, float):
            changes[key] = types[key](value)
            break
        if types.get(key) is bool:
            changes[key] = bool(int(value))
            break
    else:
        sys.exit(f"{key}: not a DetectConfig or RefineConfig field of a number or a flag")
changes = detect_changes | refine_changes
dets = {"default": Detector.load(model), "changed": Detector.load(model)}
dets["changed"].config = replace(config, **detect_changes,
                                 refine=replace(config.refine, **refine_changes))
size = dets["default"].working_size
items = (load_nerf_test(data, size) if (Path(data) / "transforms_test.json").exists()
         else load_test_items(data, size))
items = subset(items, int(os.environ.get("LIMIT", 0)))
res = {k: [] for k in dets}
for it in items:
    row = {}
    for k, det in dets.items():
        t = time.perf_counter()
        pose, _, stages, _ = det.locate_photo(det.working_image(it.image))
        looks = "+".join(x for x in ("masked", "turn", "sides", "restart") if x in stages)
        s = time.perf_counter() - t - stages["score"]
        rot, tr = pose_errors(pose.cam_to_world, it.camera.cam_to_world)
        res[k].append((rot, tr, s))
        row[k] = (rot, tr, s, looks)
    a, b = row["default"], row["changed"]
    ok = [x[0] < SUCCESS_ROTATION_RAD and x[1] < SUCCESS_TRANSLATION for x in (a, b)]
    flag = "" if ok[0] == ok[1] else ("  GAINED" if ok[1] else "  LOST")
    print(f"{it.name:24s} default {a[0]:.4f} rad {a[1]:.4f} {a[2]:.2f} s {a[3]} | changed {b[0]:.4f} rad {b[1]:.4f} {b[2]:.2f} s {b[3]}{flag}", flush=True)
print("changes:", changes)
for k, r in res.items():
    ok = [x[0] < SUCCESS_ROTATION_RAD and x[1] < SUCCESS_TRANSLATION for x in r]
    print(f"{k}: n {len(r)}, success {sum(ok) / len(r):.3f}, rot mean {statistics.mean(x[0] for x in r):.4f} "
          f"median {statistics.median(x[0] for x in r):.4f}, trans mean {statistics.mean(x[1] for x in r):.4f}, "
          f"median s {statistics.median(x[2] for x in r):.2f}, 90th percentile s "
          f"{sorted(x[2] for x in r)[int(0.9 * (len(r) - 1))]:.2f}")
