# ruff: noqa: E501  (a measurement script of a closing note)
"""The robust cap on the image threshold (median + z robust sigmas of the normals) at other
``z``, on evaluations already run: each model's stored calibration gives the threshold at
each ``z`` (``image_operating_point`` with the calibration's ``z`` replaced), and each
evaluation's per-image scores are labelled again. Nothing is detected again.

    python bench/issue12_cap_z.py Z,Z,... GROUP:MODEL:RESULT [...]

RESULT: a file whose first line is ``bench/issue12_rgb_shift.py``'s JSON for MODEL.
Prints F1 / false alarms / recall (and which bound set the threshold) per class and z, then
the means per GROUP.
"""
import json
import sys
from collections import defaultdict

import numpy as np
from relabel import relabelled_rates

from core.anomaly.calibrate import image_operating_point

zs = [float(z) for z in sys.argv[1].split(",")]
means = defaultdict(list)
for spec in sys.argv[2:]:
    group, model, result = spec.split(":")
    cal = json.load(open(f"{model}/model.json"))["calibration"]
    per_image = json.loads(open(result).readline())["per_image"]
    row = []
    for z in zs:
        c = image_operating_point({**cal, "z": z})
        t = c["image_threshold"]
        r = relabelled_rates(per_image, t)
        bound = "cap" if t == c["robust_threshold"] and t < c["f1_threshold"] else "f1"
        row.append(f"z={z:g}: {t:.3f} ({bound}) {r['image_f1_at_threshold']:.3f} / "
                   f"{100 * r['false_alarm_rate']:.0f} % / {100 * r['recall']:.1f} %")
        means[(group, z)].append((r["image_f1_at_threshold"], r["false_alarm_rate"], r["recall"]))
    print(group, model.rstrip("/").split("/")[-1], " | ".join(row))
for (group, z), v in means.items():
    f1, fa, rec = np.mean(v, axis=0)
    print(f"mean {group} z={z:g} ({len(v)}): F1 {f1:.3f}, false alarms {100 * fa:.1f} %, recall {100 * rec:.1f} %")
