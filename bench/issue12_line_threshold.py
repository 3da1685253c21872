# ruff: noqa: E501, E702  (a measurement script of a closing note)
"""The image threshold from the held-out normals alone (today) or with line photos
(``issue12_line_normals.py``) added, at several false-alarm budgets on the normals, offline
on per-image records (``issue12_per_image.py``): the weights and the field do not change, so
the test images keep their scores and only the threshold moves. Printed per class and as the
mean: F1 / false alarms / recall on the test images.

    python bench/issue12_line_threshold.py RECORDS.json=LINE.json [...]
"""
import json
import sys

import numpy as np

from core.anomaly.calibrate import f1_threshold, robust_threshold, with_good_scores


def threshold(normals, defects, budget):
    return min(f1_threshold(normals, defects, budget), robust_threshold(normals, 6.0))


def verdicts(rows, thr):
    tp = fp = fn = tn = 0
    for r in rows:
        if r["verdict"] == "uncertain":
            continue
        hit = r["score"] > thr
        tp += r["label"] and hit; fn += r["label"] and not hit
        fp += (not r["label"]) and hit; tn += (not r["label"]) and not hit
    return 2 * tp / (2 * tp + fp + fn) if tp else 0.0, fp / max(fp + tn, 1), tp / max(tp + fn, 1)


VARIANTS = [("held-out only, 5 % (today)", False, 0.05), ("held-out only, none", False, 0.0), ("with line photos, 5 %", True, 0.05),
            ("with line photos, 2 %", True, 0.02), ("with line photos, 1 %", True, 0.01),
            ("with line photos, none", True, 0.0)]

if __name__ == "__main__":
    table = {name: [] for name, _, _ in VARIANTS}
    for arg in sys.argv[1:]:
        rec, line = arg.split("=")
        d = json.load(open(rec)); cal = d["cal"]; lo = cal["uncertain_below"]
        normals = [s for s, a in zip(cal["scores"], cal["pose_agreement_normal"]) if a >= lo]
        defects = [p["score"] for p in cal["pseudo_defects"] if p["agreement"] >= lo]
        extra = [r["score"] for r in json.load(open(line)) if r["verdict"] != "uncertain"]
        # the library's own rule (what `calibrate --add-good` and the service's good-photos
        # route do) gives the 5 % variant's threshold
        lib = with_good_scores(cal, extra)["image_threshold"]
        out = []
        for name, use, b in VARIANTS:
            n = normals + extra if use else normals
            thr = threshold(n, defects, max(b, 1.0 / len(n)) if b else 0.0)
            if use and b == 0.05:
                assert abs(thr - lib) <= 1e-9 * abs(lib), (thr, lib)
            res = verdicts(d["rows"], thr)
            table[name].append(res)
            out.append(f"{res[0]:.2f}/{res[1]:.0%}/{res[2]:.0%} (t {thr:.2f})")
        print(f"{rec}: {len(normals)} held-out normals, {len(extra)} line photos: " + "  ".join(out), flush=True)
    print("mean F1 / false alarms / recall")
    for name, rows in table.items():
        m = np.mean(rows, axis=0)
        print(f"  {name:28s} {m[0]:.3f} / {m[1]:.1%} / {m[2]:.1%}")
