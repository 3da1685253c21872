# ruff: noqa: E501, E701, E702, E741  (a measurement script of a closing note)
"""The normal-error field on the cloud, offline on dumped terms (bench/issue12_dump_terms.py).

Each held-out normal's anomaly map is splatted back onto the Gaussians that draw it (the
rasterizer's own weights, via the gradient of a render with unit colours); the field of a
Gaussian is the weighted mean of the normal maps over the pixels it covers. At a query's
pose the field is rendered and the query's map is divided by it (``ratio``) or has it taken
away (``minus``). Calibration images get the field of the other views only (leave one
view out). Printed per variant: image AUROC on the test images, then the adopted threshold
rule (highest F1 against the pseudo-defects with <= 5 % false alarms on the normals, capped by
median + 6 robust sigmas) applied to the test images: F1, false alarms, recall; and where
the normals peak, the field of the other views against the view's own (whether the peaks
are a property of the part's regions, which the field could carry, or of the view).

    [EDGE_K=1] python bench/issue12_noise_field.py MODEL DUMP.pt [MODEL DUMP.pt ...]
"""
import os
import sys

import kornia
import numpy as np
import torch

from core.anomaly import Detector
from core.anomaly.calibrate import f1_threshold, false_alarm_budget, robust_threshold
from core.anomaly.normal_error import NormalErrorField, field_values, splat_back
from core.anomaly.score import combine_terms, resize_map
from core.evaluation.metrics import image_auroc

torch.set_num_threads(2)
BLUR = 4.0
# EDGE_K > 0: every map is first divided by 1 + EDGE_K x (the render's Sobel magnitude, max
# over RGB, blurred as the map is) / EDGE_REF: an error that a sub-pixel misregistration of an
# edge makes counts less there
EDGE_K = float(os.environ.get("EDGE_K", "0"))
EDGE_REF = 0.25


def nearest(w2c, cams):
    c = torch.linalg.inv(w2c.double())[:3, 3]
    return int(torch.stack([(torch.linalg.inv(k.double())[:3, 3] - c).norm() for k in cams]).argmin())


def analyse(model_dir, dump):
    det = Detector.load(model_dir)
    cloud = det.cloud.to("cpu")
    cam0 = det.model.train_views[0].camera.scaled(*det.working_size)
    size = det.working_size[::-1]
    rec = torch.load(dump, weights_only=False)
    NS, P, T = rec["normals"], rec["pseudo"], rec["test"]
    w = (1.0 / torch.cat([n["terms"].float() for n in NS]).mean(dim=(0, 2, 3))).tolist()
    views = [v.camera.world_to_cam for v in det.model.holdout_views]

    def amap(it):  # the detection's map [S, S] (with EDGE_K: over the render's edges)
        m = combine_terms(it["terms"].float(), w[0], w[1:], BLUR)[0]
        if not EDGE_K:
            return m
        e = kornia.filters.sobel(it["render"].float()[None]).amax(1, keepdim=True)
        e = torch.nn.functional.interpolate(e, size=m.shape[-2:], mode="bilinear", align_corners=False)
        e = kornia.filters.gaussian_blur2d(e, (25, 25), (BLUR, BLUR))[0, 0]
        return m / (1 + EDGE_K * e / EDGE_REF)

    S = amap(NS[0]).shape[-1]
    for it in NS + P + T:
        it["map"] = amap(it)
        it["cam"] = cam0.with_pose(it["w2c"])
    for k, n in enumerate(NS):
        n["view"] = k // 2
    for p in P:
        p["view"] = nearest(p["w2c"], views)
    nv = len(views)
    num = torch.zeros(nv, len(cloud)); den = torch.zeros(nv, len(cloud))
    for n in NS:
        a, b = splat_back(cloud, n["cam"], resize_map(n["map"], size))
        num[n["view"]] += a; den[n["view"]] += b
    tot_n, tot_d = num.sum(0), den.sum(0)
    prior = float(np.median([float(n["map"].max()) for n in NS]))  # where no view saw a Gaussian

    def field(it, loo):
        a, b = tot_n.clone(), tot_d.clone()
        if loo: a -= num[it["view"]]; b -= den[it["view"]]
        return NormalErrorField(cloud, field_values(a, b, prior), 1.0).at(it["cam"], S)

    at_max = []  # where each normal peaks: the field of the other views, and of its own
    for n in NS[::2]:
        i = int(n["map"].argmax())
        own = NormalErrorField(cloud, num[n["view"]] / (den[n["view"]] + 1e-3), 1.0).at(n["cam"], S).flatten()[i]
        at_max.append((float(n["map"].max()), float(field(n, True).flatten()[i]), float(own)))
    a = np.median(np.array(at_max), axis=0)
    print(f"  normals' peaks (median): map {a[0]:.1f}, field of the other views there {a[1]:.1f}, of its own view {a[2]:.1f}")
    for it in NS + P: it["field"] = field(it, True)
    for it in T: it["field"] = field(it, False)
    med_field = float(np.median([float(n["field"].max()) for n in NS]))
    variants = [("max (today)", lambda it: float(it["map"].max()))]
    for c in (0.25, 0.5, 1.0, 2.0):
        variants.append((f"ratio c={c}", lambda it, c=c: float((it["map"] / (it["field"] + c * med_field)).max())))
    for b in (0.5, 1.0, 1.5):
        variants.append((f"minus b={b}", lambda it, b=b: float((it["map"] - b * it["field"]).max())))
    rows = {}
    for name, score in variants:
        ns = [score(n) for n in NS]; ps = [score(p) for p in P]
        thr = min(f1_threshold(ns, ps, false_alarm_budget(len(ns))), robust_threshold(ns, 6.0))
        good = [score(t) for t in T if t["label"] == 0]
        types = sorted({t["type"] for t in T if t["label"] == 1})
        bad = {ty: [score(t) for t in T if t["type"] == ty] for ty in types}
        allbad = sum(bad.values(), [])
        fa = np.mean(np.array(good) > thr); rec_ = np.mean(np.array(allbad) > thr)
        tp = rec_ * len(allbad); fp = fa * len(good)
        f1 = 2 * tp / (2 * tp + fp + (len(allbad) - tp))
        au = image_auroc(np.array(good + allbad), np.array([0] * len(good) + [1] * len(allbad)))
        per = {ty: image_auroc(np.array(good + s), np.array([0] * len(good) + [1] * len(s))) for ty, s in bad.items()}
        rows[name] = (au, per, f1, fa, rec_)
        print(f"  {name:14s} AUROC {au:.3f} ({' '.join(f'{k} {v:.3f}' for k, v in per.items())})  F1 {f1:.3f} FA {fa:.0%} recall {rec_:.0%}", flush=True)
    return rows


if __name__ == "__main__":
    args = sys.argv[1:]
    allrows = []
    for model_dir, dump in zip(args[::2], args[1::2]):
        print(model_dir, dump, flush=True)
        allrows.append(analyse(model_dir, dump))
    if len(allrows) > 1:
        print("mean")
        for name in allrows[0]:
            r = np.array([[row[name][0], row[name][2], row[name][3], row[name][4]] for row in allrows])
            m = r.mean(0)
            print(f"  {name:14s} AUROC {m[0]:.3f} F1 {m[1]:.3f} FA {m[2]:.0%} recall {m[3]:.0%}")
