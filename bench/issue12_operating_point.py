# ruff: noqa: E501  (a measurement script of a closing note)
"""The image threshold's false-alarm bound, compared on evaluations already run: each
model's stored calibration is derived again (``core.anomaly.calibrate.image_operating_point``)
with ``predicted_false_alarm_target`` off (the empirical budget alone, as before) and at
several levels, and each evaluation's per-image scores are labelled again at that
threshold. The scores do not depend on the threshold, so nothing is detected again.

    python bench/issue12_operating_point.py MODEL RESULT [MODEL RESULT ...]

RESULT: a file whose first line is ``bench/issue12_rgb_shift.py``'s JSON for MODEL (its
``per_image`` scores and labels). Prints one row per class and target, then the means.
"""
import json
import sys

import numpy as np
from relabel import relabelled_rates

from core.anomaly.calibrate import image_operating_point, strip_examples

TARGETS = (None, 0.05, 0.025, 0.01)


def verdicts(per_image, t):
    """The evaluation's figures with every image whose pose was found labelled again at
    threshold ``t`` (bench/relabel.py)."""
    r = relabelled_rates(per_image, t)
    return {"f1": r["image_f1_at_threshold"], "false_alarm": r["false_alarm_rate"],
            "recall": r["recall"]}


pairs = list(zip(sys.argv[1::2], sys.argv[2::2]))
rows = {a: [] for a in TARGETS}
print("| class | bound | threshold | tail bound | F1 | false alarms | recall | predicted false alarms |")
print("|---|---|---|---|---|---|---|---|")
for model, result in pairs:
    with open(f"{model}/model.json") as f:
        cal = strip_examples(json.load(f)["calibration"])
    with open(result) as f:
        per_image = json.loads(f.readline())["per_image"]
    for a in TARGETS:
        c = image_operating_point({**cal, "predicted_false_alarm_target": a})
        v = verdicts(per_image, c["image_threshold"])
        rows[a].append(v)
        bound = c.get("tail_bound")
        print(f"| {model.rstrip('/').split('/')[-1]} | {a or 'off'} | {c['image_threshold']:.3f} | "
              f"{'' if bound is None else f'{bound:.3f}'} | {v['f1']:.3f} | {v['false_alarm']:.0%} | "
              f"{v['recall']:.1%} | {c['predicted_false_alarm_rate']:.1%} |")
for a in TARGETS:
    m = {k: float(np.mean([r[k] for r in rows[a]])) for k in ("f1", "false_alarm", "recall")}
    print(f"| **mean of {len(pairs)}** | {a or 'off'} | | | {m['f1']:.3f} | {m['false_alarm']:.1%} | {m['recall']:.1%} | |")
