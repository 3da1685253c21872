# ruff: noqa: E501, E701, E702, UP031  (a measurement script of a closing note)
"""The image threshold with each held-out view weighted by the share of view directions it
stands for (uniform on the sphere within the training views' reach, nearest to it), in the
log-normal tail's fit and the F1 choice's false-alarm budget, against the adopted rule, on
stored evaluations (``bench/issue12_rgb_shift.py``'s OUT model and JSON line). Held-out views:
every 10th training frame (``--holdout-every`` 10). Not adopted (docs/RESULTS.md).

    python bench/issue12_view_weights.py GROUP:MODEL:RESULT:CLASS_DIR ...
"""
import json
import sys

import numpy as np
from relabel import relabelled_rates
from scipy.stats import t as st

from core.anomaly.calibrate import false_alarm_budget, image_operating_point, robust_threshold, strip_examples


def dirs_of(frames):
    c = np.array([np.array(f["transform_matrix"])[:3, 3] for f in frames]); return c / np.linalg.norm(c, axis=1, keepdims=True)

def view_weights(data):
    tr = json.load(open(f"{data}/transforms.json"))["frames"]
    D = dirs_of(tr); hold = np.arange(len(tr)) % 10 == 0
    H = D[hold]
    nn = np.sort(np.arccos(np.clip(D @ D.T, -1, 1)), 1)[:, 1]
    reach = nn.max()
    rng = np.random.default_rng(0); u = rng.normal(size=(200000, 3)); u /= np.linalg.norm(u, axis=1, keepdims=True)
    cover = np.arccos(np.clip(u @ D.T, -1, 1)).min(1) <= reach
    owner = np.argmax(u[cover] @ H.T, 1)
    w = np.bincount(owner, minlength=len(H)).astype(float)
    return w / w.mean()

def weighted_threshold(cal, w_view, alpha=0.05):
    V = cal["views"]; sc = np.array(cal["scores"]); per = len(sc) // V
    view_of = np.array(list(range(V)) + [(i - V) // (per - 1) for i in range(V, len(sc))])
    lo = cal["uncertain_below"]; ok = np.array(cal["pose_agreement_normal"]) >= lo
    sc, view_of = sc[ok], view_of[ok]
    w = w_view[view_of] / np.bincount(view_of, minlength=V)[view_of]
    x = np.log(sc); m = np.average(x, weights=w); s = np.sqrt(np.average((x - m) ** 2, weights=w) * len(x) / (len(x) - 1))
    wv = np.bincount(view_of, weights=w, minlength=V); n = wv.sum() ** 2 / (wv ** 2).sum()
    floor = float(np.exp(m + st.ppf(1 - alpha, n - 1) * s * np.sqrt(1 + 1 / n)))
    lo_ = cal["uncertain_below"]
    d = np.array([p["score"] for p in cal["pseudo_defects"] if p["agreement"] >= lo_])
    values = np.unique(np.concatenate([sc, d]))
    cuts = [floor] + [t for t in (values[:-1] + values[1:]) / 2 if t > floor] + [values[-1] * (1 + 1e-9)]
    best, bf = cuts[-1], -1
    budget = false_alarm_budget(len(sc))
    for t in cuts:
        fpw = w[sc > t].sum() / w.sum()
        if fpw > budget: continue
        tp = (d > t).sum(); fp = (sc > t).sum(); f1 = 2 * tp / (2 * tp + fp + len(d) - tp)
        if f1 > bf: best, bf = t, f1
    cap = robust_threshold(list(sc), float(cal.get("z", 6.0)))
    return min(best, cap), floor, n

groups = {}
for arg in sys.argv[1:]:
    group, name, result, data = arg.split(":")
    cal = strip_examples(json.load(open(f"{name}/model.json"))["calibration"])
    per_image = json.loads(open(result).readline())["per_image"]
    w = view_weights(data)
    base = image_operating_point({**cal, "tail_count": "views"})["image_threshold"]
    tw, floor, n = weighted_threshold(cal, w)
    out = []
    for t in (base, tw):
        r = relabelled_rates(per_image, t); out.append((r["image_f1_at_threshold"], r["false_alarm_rate"], r["recall"]))
    groups.setdefault(group, []).append(out)
    print(name.rstrip("/").split("/")[-1], "weights", np.round(w, 2), f"thr {base:.3f} -> {tw:.3f} (floor {floor:.3f}, n {n:.1f})", " | ".join(f"F1 {a:.3f} FA {b:.0%} rec {c:.1%}" for a, b, c in out))
for g, rows in groups.items():
    a = np.array(rows).mean(0)
    print(g, "per view:", "F1 %.3f FA %.1f%% rec %.1f%%" % (a[0, 0], 100 * a[0, 1], 100 * a[0, 2]), " weighted:", "F1 %.3f FA %.1f%% rec %.1f%%" % (a[1, 0], 100 * a[1, 1], 100 * a[1, 2]))
