# ruff: noqa: E501  (a measurement script of a closing note)
"""Held-out views far above the others set apart from the image threshold (measured in the
thirteenth session, not adopted), on evaluations already run: each model's stored
calibration gives today's threshold (``image_operating_point``) and the variant's, and each
evaluation's per-image scores are labelled again at both. Nothing is detected again.

The variant: a held-out view with a normal (itself or its shifted copy) above the robust
cap (median + 6 robust sigmas of the normals) is left out of the F1 choice and of the tail
fit; the threshold is still at most the cap. Its predicted false-alarm rate counts those
views as flagged: ``b + (1 - b) p`` (``b`` their share of the views, ``p`` the others'
log-normal tail above the threshold).

    python bench/issue12_outlier_views.py GROUP:MODEL:RESULT [...]

RESULT: a file whose first line is ``bench/issue12_rgb_shift.py``'s JSON for MODEL.
Prints a row per class, then the means per GROUP.
"""
import importlib
import json
import sys

import numpy as np
from relabel import relabelled_rates

cm = importlib.import_module("core.anomaly.calibrate")  # the module, not the function


def verdicts(per_image, t):
    r = relabelled_rates(per_image, t)
    return r["image_f1_at_threshold"], r["false_alarm_rate"], r["recall"]


def set_apart(cal):
    """(threshold, predicted false-alarm rate, views set apart) of the variant."""
    lo, nv, scores = cal["uncertain_below"], cal["views"], cal["scores"]
    pairs = [(k % nv, s) for k, (s, a) in enumerate(zip(scores, cal["pose_agreement_normal"]))
             if a >= lo] or [(k % nv, s) for k, s in enumerate(scores)]
    pairs += [(None, s) for s in cal.get("line_scores") or []]
    cap = cm.robust_threshold([s for _, s in pairs], float(cal.get("z", 6.0)))
    apart = sorted({v for v, s in pairs if v is not None and s > cap})
    inliers = [s for v, s in pairs if v not in apart]
    if len(inliers) < cm.MIN_TAIL_NORMALS:
        apart, inliers = [], [s for _, s in pairs]
    defects = [d["score"] for d in cal["pseudo_defects"] if d["agreement"] >= lo]
    floor = cm.normal_tail_bound(inliers, cm.PREDICTED_FALSE_ALARM)
    t = min(cm.f1_threshold(inliers, defects, cm.false_alarm_budget(len(inliers)), floor), cap)
    b, p = len(apart) / nv, cm.predicted_false_alarm(inliers, t)
    return t, (float("nan") if p is None else b + (1 - b) * p), apart


rows = {}
print("| group | class | today: threshold | F1 / false alarms / recall | predicted | set apart: threshold | F1 / false alarms / recall | predicted | views set apart |")
print("|---|---|---|---|---|---|---|---|---|")
for arg in sys.argv[1:]:
    group, model, result = arg.split(":")
    with open(f"{model}/model.json") as f:
        cal = cm.strip_examples(json.load(f)["calibration"])
    with open(result) as f:
        per_image = json.loads(f.readline())["per_image"]
    today = cm.image_operating_point({**cal, "predicted_false_alarm_target": cm.PREDICTED_FALSE_ALARM})
    t0 = today["image_threshold"]
    p0 = today["predicted_false_alarm_rate"] if today["predicted_false_alarm_rate"] is not None else float("nan")
    t1, p1, apart = set_apart(cal)
    v0, v1 = verdicts(per_image, t0), verdicts(per_image, t1)
    rows.setdefault(group, []).append((v0, v1))
    fmt = lambda v: f"{v[0]:.3f} / {v[1]:.0%} / {v[2]:.0%}"  # noqa: E731
    print(f"| {group} | {model.rstrip('/').split('/')[-1]} | {t0:.2f} | {fmt(v0)} | {p0:.1%} | "
          f"{t1:.2f} | {fmt(v1)} | {p1:.1%} | {apart} |")
for group, r in rows.items():
    m0, m1 = np.mean([a for a, _ in r], axis=0), np.mean([b for _, b in r], axis=0)
    print(f"| **{group}, mean of {len(r)}** | | | {m0[0]:.3f} / {m0[1]:.1%} / {m0[2]:.1%} | | | "
          f"{m1[0]:.3f} / {m1[1]:.1%} / {m1[2]:.1%} | | |")
