# ruff: noqa: E501  (a measurement script of a closing note)
"""The image threshold's F1 choice on smoothed counts (measured in the thirteenth session,
not adopted), on evaluations already run. Today the choice counts the pseudo-defects and
the normals above each cut, so a gap among 33 pseudo-defects decides. The variant counts
the pseudo-defects through a Gaussian kernel on their log scores (Silverman's bandwidth).
The normals are counted either as they are (``sm_emp``) or as their number times the
log-normal tail above the cut (``sm_tail``: ``core.anomaly.calibrate.predicted_false_alarm``).
The threshold stays between the tail bound and the robust cap.

    python bench/issue12_smoothed_f1.py GROUP:MODEL:RESULT [...]

RESULT: a file whose first line is ``bench/issue12_rgb_shift.py``'s JSON for MODEL.
"""
import importlib
import json
import sys

import numpy as np
from relabel import relabelled_rates
from scipy.stats import norm

cm = importlib.import_module("core.anomaly.calibrate")  # the module, not the function


def verdicts(per_image, t):
    r = relabelled_rates(per_image, t)
    return r["image_f1_at_threshold"], r["false_alarm_rate"], r["recall"]


def smoothed_threshold(normals, defects, floor, cap, normal_count):
    ld = np.log(defects)
    h = 1.06 * ld.std(ddof=1) * len(ld) ** -0.2
    grid = np.exp(np.linspace(np.log(floor), np.log(cap), 400)) if cap > floor else [cap]
    best, best_f1 = grid[-1], -1.0
    for t in grid:
        tp = norm.sf((np.log(t) - ld) / h).sum()
        tail = cm.predicted_false_alarm(normals, t) if normal_count == "tail" else None
        fp = len(normals) * tail if tail is not None else float((np.asarray(normals) > t).sum())
        f1 = 2 * tp / (2 * tp + fp + len(ld) - tp)
        if f1 > best_f1 + 1e-12:
            best, best_f1 = t, f1
    return float(best)


rows = {}
for arg in sys.argv[1:]:
    group, model, result = arg.split(":")
    with open(f"{model}/model.json") as f:
        cal = cm.strip_examples(json.load(f)["calibration"])
    with open(result) as f:
        per_image = json.loads(f.readline())["per_image"]
    cur = cm.image_operating_point({**cal, "predicted_false_alarm_target": cm.PREDICTED_FALSE_ALARM})
    normals, lo = cm._normal_scores(cal), cal["uncertain_below"]
    d = np.array([x["score"] for x in cal["pseudo_defects"] if x["agreement"] >= lo])
    cap = cur["robust_threshold"]
    floor = cur["tail_bound"] or min(normals)  # no tail fit: from the lowest normal
    ts = {"today": cur["image_threshold"],
          "sm_emp": smoothed_threshold(normals, d, floor, cap, "emp"),
          "sm_tail": smoothed_threshold(normals, d, floor, cap, "tail")}
    out = {k: verdicts(per_image, t) for k, t in ts.items()}
    print(f"| {group} | {model.rstrip('/').split('/')[-1]} | " + " | ".join(
        f"{ts[k]:.2f}: {v[0]:.3f} / {v[1]:.0%} / {v[2]:.0%}" for k, v in out.items()) + " |")
    for k, v in out.items():
        rows.setdefault((group, k), []).append(v)
for (group, k), v in rows.items():
    m = np.mean(v, axis=0)
    print(f"mean {group} {k}: F1 {m[0]:.3f}, false alarms {m[1]:.1%}, recall {m[2]:.1%} ({len(v)} classes)")
