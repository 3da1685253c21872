# ruff: noqa: E501  (a measurement script of a closing note)
"""One switch of the pose search, on and off, interleaved query by query in one process so
that the machine's noise hits both alike. ``SWITCH``: ``sides`` (the second look at a
doubtful pose, DetectConfig.sides_when_doubtful; the default) or ``masks`` (the search
again with the defect blobs masked at the coarse levels too, where the pose is doubted:
DetectConfig.masks_when_uncertain). Per test image of a class: the pose errors of each;
then per variant the success rate, the mean rotation error, the median and 90th percentile
of the pose search's seconds (as ``eval-pose`` times it), the median renders and how often
the switched look ran, and the queries whose pose the switch changed. ``LIMIT``: the first
images (0: all).

    python bench/issue17_on_off.py MODEL CLASS [LIMIT] [SWITCH]
"""
import statistics
import sys
import time
from dataclasses import replace

import numpy as np
import torch

from core.anomaly import Detector
from core.anomaly.detect import DetectConfig
from core.evaluation.evaluate import SUCCESS_ROTATION_RAD, SUCCESS_TRANSLATION, subset
from core.geometry.se3 import pose_errors
from core.io.layouts import load_test_items

torch.set_num_threads(2)
model, data = sys.argv[1], sys.argv[2]
limit = int(sys.argv[3]) if len(sys.argv) > 3 else 0
switch = sys.argv[4] if len(sys.argv) > 4 else "sides"
base = DetectConfig()
switched_off = {"sides": lambda c: replace(c, sides_when_doubtful=False),
                "masks": lambda c: replace(c, masks_when_uncertain=False)}
if switch not in switched_off:
    sys.exit(f"unknown switch {switch!r}: one of {', '.join(switched_off)}")
stage = {"sides": "sides", "masks": "masked"}[switch]  # the timings key of its look
dets = {"off": Detector.load(model, config=switched_off[switch](base)),
        "on": Detector.load(model, config=base)}
print(f"switch {switch}")
print(f"second-look level {dets['on'].second_look_below:.3f}, uncertain level {dets['on'].uncertain_below:.3f}")
items = load_test_items(data, dets["on"].working_size)
items = subset(items, limit) if limit else items
rows = {n: [] for n in dets}
for k, it in enumerate(items):
    order = list(dets) if k % 2 == 0 else list(reversed(dets))
    for name in order:
        det = dets[name]
        t0 = time.perf_counter()
        pose, _, stages, _ = det.locate_photo(det.working_image(it.image))
        secs = time.perf_counter() - t0 - stages["score"]
        rot, trans = pose_errors(pose.cam_to_world, it.camera.cam_to_world)
        rows[name].append((it.name, rot, trans, secs, pose.renders, stage in stages))
    (_, r0, t0_, s0, n0, _), (_, r1, t1, s1, n1, looked) = rows["off"][-1], rows["on"][-1]
    print(f"{k + 1}/{len(items)} {it.name}: off rot {r0:.4f} trans {t0_:.4f} {n0} renders {s0:.2f} s | "
          f"on rot {r1:.4f} trans {t1:.4f} {n1} renders {s1:.2f} s{f' ({stage})' if looked else ''}", flush=True)
for name, rs in rows.items():
    ok = [r < SUCCESS_ROTATION_RAD and t < SUCCESS_TRANSLATION for _, r, t, _, _, _ in rs]
    secs = [s for *_, s, _, _ in rs]
    print(f"{name}: success {100 * np.mean(ok):.1f} %, rotation mean {np.mean([r for _, r, *_ in rs]):.4f} rad "
          f"(median {statistics.median(r for _, r, *_ in rs):.4f}), translation mean {np.mean([t for _, _, t, *_ in rs]):.4f}, "
          f"seconds median {statistics.median(secs):.2f} / p90 {np.percentile(secs, 90):.2f}, "
          f"renders median {statistics.median(n for *_, n, _ in rs):.0f}, {stage} {sum(x[-1] for x in rs)}")
changed = [(a[0], a[1], b[1]) for a, b in zip(rows["off"], rows["on"]) if abs(a[1] - b[1]) > 1e-6]
print("changed:", ", ".join(f"{n} {a:.4f} -> {b:.4f} rad" for n, a, b in changed) or "none")
