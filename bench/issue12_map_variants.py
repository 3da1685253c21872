# ruff: noqa: E501  (a measurement script of a closing note)
"""Anomaly-map variants scored offline on stored terms (``issue12_dump_terms.py``): the blur,
a grey opening of the map before the blur (drops lines thinner than the square, keeps
blobs), a shift-tolerant distance (each query pixel matched to the best render pixel within
``tol`` px at 224, recomputed from the stored query and render), and term subsets.

For each dump: image AUROC (all, Stains), false alarms and recall at the adopted threshold
(pseudo F1 capped by the robust bound), and the recall an oracle threshold just above the
highest good test image would give.

    python bench/issue12_map_variants.py A.pt [B.pt ...]
"""
import itertools
import sys

import numpy as np
import torch
import torch.nn.functional as F
from kornia.morphology import opening

from core.anomaly.calibrate import f1_threshold, false_alarm_budget, robust_threshold
from core.anomaly.features import FeatureExtractor
from core.anomaly.score import _resize, gaussian_blur, shift_tolerant_error
from core.evaluation.metrics import image_auroc

torch.set_num_threads(2)
fx = FeatureExtractor()


def tolerant_terms(q, r, tol):
    hw = (224, 224)
    q = _resize(q.float()[None], hw)
    r = _resize(r.float()[None].clamp(0, 1), hw)
    ks = [tol] + [round(tol / s) for s in fx.strides]
    t = [shift_tolerant_error(q, r, ks[0])]
    for f, k in zip(fx.pyramid(torch.cat([q, r])), ks[1:]):
        a, b = F.normalize(f, dim=1, eps=1e-6).chunk(2)
        t.append(F.interpolate(shift_tolerant_error(a, b, k), size=hw, mode="bilinear", align_corners=False))
    return torch.cat(t, 1)


def score(terms, w, sigma=4.0, open_px=0):
    m = (terms.float() * torch.tensor(w).view(1, -1, 1, 1)).sum(1, keepdim=True)
    if open_px > 1:
        m = opening(m, torch.ones(open_px, open_px))
    return float(gaussian_blur(m, sigma).max())


def figures(rec, terms_of, sigma=4.0, open_px=0, mask=None):
    n_t = [terms_of(n) for n in rec["normals"]]
    w = 1.0 / torch.cat([t.float() for t in n_t]).mean(dim=(0, 2, 3))
    if mask is not None:
        w = w * torch.tensor(mask, dtype=torch.float32)
    w = w.tolist()
    ns = [score(t, w, sigma, open_px) for t in n_t]
    ps = [score(terms_of(p), w, sigma, open_px) for p in rec["pseudo"]]
    ts = [score(terms_of(t), w, sigma, open_px) for t in rec["test"]]
    lab = [t["label"] for t in rec["test"]]
    typ = [t["type"] for t in rec["test"]]
    thr = min(f1_threshold(ns, ps, false_alarm_budget(len(ns))), robust_threshold(ns))
    good = [s for s, y in zip(ts, lab) if y == 0]
    bad = [s for s, y in zip(ts, lab) if y == 1]
    st = [i for i, (y, t) in enumerate(zip(lab, typ)) if y == 0 or t == "Stains"]
    return (image_auroc(ts, lab), image_auroc([ts[i] for i in st], [lab[i] for i in st]),
            float(np.mean([s > thr for s in good])), float(np.mean([s > thr for s in bad])),
            float(np.mean([s > max(good) for s in bad])))


recs = [torch.load(p, weights_only=False) for p in sys.argv[1:]]
stored = lambda it: it["terms"]  # noqa: E731
variants = [(f"blur sigma {s}", dict(sigma=s)) for s in (1, 2, 3, 4, 6)]
variants += [(f"opening {k} px", dict(open_px=k)) for k in (3, 5, 7, 9)]
variants += [(f"terms {m}", dict(mask=m)) for m in itertools.product((0, 1), repeat=5)
             if sum(m) >= 3]
variants += [(f"shift tolerance {k} px", dict(tol=k)) for k in (1, 2, 4)]
print("variant: per dump AUROC / Stains AUROC / false alarms / recall / recall at FA 0 (oracle)")
for name, kw in variants:
    tol = kw.pop("tol", None)
    terms_of = stored if tol is None else (lambda it, k=tol: tolerant_terms(it["query"], it["render"], k))
    out = [figures(rec, terms_of, **kw) for rec in recs]
    mean = np.mean(out, 0)
    print(f"{name:24s} mean {mean[0]:.3f} / {mean[1]:.3f} / {mean[2]:.2f} / {mean[3]:.2f} / {mean[4]:.2f}  ("
          + " | ".join(" / ".join(f"{x:.2f}" for x in o) for o in out) + ")", flush=True)
