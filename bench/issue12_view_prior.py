# ruff: noqa: E501, E702, E731  (a measurement script of a closing note)
"""Image scores divided by the score the held-out normals have near the query's view
direction, offline on per-image records (``issue12_per_image.py``). The expected normal score
at a direction is a kernel regression over the held-out views (a Gaussian in the angle
between view directions, ``dir``, or between elevations alone, ``elev``; bandwidth ``bw``
rad), shrunk to the views' median with weight ``lam``; a calibration image leaves its own
view out. The threshold is the adopted rule on the divided scores (highest F1 against the
pseudo-defects with <= 5 % false alarms on the normals, capped by median + 6 robust sigmas).
Printed per variant: F1 / false alarms / recall per class, their means, and image AUROC.

    python bench/issue12_view_prior.py RECORDS.json=MODEL [RECORDS.json=MODEL ...]
"""
import json
import math
import sys

import numpy as np

from core.anomaly.calibrate import f1_threshold, false_alarm_budget, robust_threshold
from core.evaluation.metrics import image_auroc


def direction_of(world_to_cam):
    w = np.array(world_to_cam)
    c = -w[:3, :3].T @ w[:3, 3]
    return c / np.linalg.norm(c)


def evaluate(records, model, mode, bw=0.5, lam=1.0):
    d = json.load(open(records))
    cal = d["cal"]
    views = [v for v in json.load(open(f"{model}/views.json")) if v["split"] == "holdout"]
    n_views = cal["views"]
    assert len(views) == n_views, "the records are not of this model"
    dirs = np.array([direction_of(v["camera"]["world_to_cam"]) for v in views])
    normals = np.array(cal["scores"])
    view_of = np.arange(len(normals)) % n_views  # the views, then their shifted copies
    per_view = np.array([normals[view_of == v].mean() for v in range(n_views)])
    med = float(np.median(per_view))
    pseudo = cal["pseudo_defects"]
    if len(pseudo) != 3 * n_views:
        return None  # a view without some kind of pseudo-defect: cannot tell their views

    def expected(direc, leave=None):
        if mode == "none":
            return 1.0
        if mode == "dir":
            ang = np.arccos(np.clip(dirs @ direc, -1, 1))
        else:
            ang = np.abs(np.arcsin(np.clip(dirs[:, 2], -1, 1)) - math.asin(direc[2]))
        w = np.exp(-0.5 * (ang / bw) ** 2)
        if leave is not None:
            w[leave] = 0
        return (w @ per_view + lam * med) / (w.sum() + lam)

    n2 = [s / expected(dirs[v], v) for s, v in zip(normals, view_of)]
    p2 = [p["score"] / expected(dirs[i // 3], i // 3) for i, p in enumerate(pseudo)]
    thr = min(f1_threshold(n2, p2, false_alarm_budget(len(n2))), robust_threshold(n2, 6.0))
    tp = fp = fn = tn = 0
    scores, labels = [], []
    for r in d["rows"]:
        s = r["score"] / expected(np.array(r["direction"]))
        scores.append(s), labels.append(r["label"])
        if r["verdict"] == "uncertain":
            continue
        hit = s > thr
        tp += r["label"] and hit; fn += r["label"] and not hit
        fp += (not r["label"]) and hit; tn += (not r["label"]) and not hit
    return (2 * tp / (2 * tp + fp + fn) if tp else 0.0, fp / max(fp + tn, 1), tp / max(tp + fn, 1),
            image_auroc(scores, labels))


if __name__ == "__main__":
    pairs = [a.split("=") for a in sys.argv[1:]]
    variants = [("none", {})] + [(m, dict(bw=bw, lam=lam)) for bw in (0.3, 0.5, 0.8)
                                 for lam in (0.3, 1.0, 3.0) for m in ("dir", "elev")]
    for mode, kw in variants:
        res = [r for r in (evaluate(rec, model, mode, **kw) for rec, model in pairs) if r]
        m = np.mean(res, axis=0)
        print(f"{mode:5s} {str(kw):28s} " + "  ".join(f"{f:.2f}/{fa:.0%}/{rc:.0%}" for f, fa, rc, _ in res)
              + f"   mean F1 {m[0]:.3f} FA {m[1]:.1%} recall {m[2]:.1%} AUROC {m[3]:.3f}", flush=True)
