# ruff: noqa: B023, E501, E701, E702, E741  (a one-off measurement script of a closing note)
"""Image-score variants and threshold statistics, offline on dumped terms."""
import sys

import kornia
import numpy as np
import torch
import torch.nn.functional as F

from core.anomaly.agreement import uncertain_level
from core.anomaly.calibrate import f1_threshold, robust_threshold
from core.anomaly.score import combine_terms, gaussian_blur
from core.evaluation.metrics import image_auroc


def edge(render):  # [3,h,w] -> [224,224] gradient magnitude of grey render, blurred
    g = render.float().mean(0)[None, None]
    g = F.interpolate(g, size=(224, 224), mode="bilinear", align_corners=False)
    m = kornia.filters.sobel(g)
    return gaussian_blur(m, 2.0)[0, 0]

def maps_of(items, w, sigma):
    return [combine_terms(it["terms"].float(), w[0], w[1:], sigma)[0] for it in items]

def fit_edge_norm(maps, edges, nb=12, q=0.99):
    e = torch.cat([x.flatten() for x in edges]); m = torch.cat([x.flatten() for x in maps])
    cuts = torch.quantile(e[torch.randperm(e.numel())[:500000]], torch.linspace(0, 1, nb + 1))
    lv = []
    for i in range(nb):
        sel = (e >= cuts[i]) & (e <= cuts[i + 1])
        sub = m[sel]
        if sub.numel() > 500000: sub = sub[torch.randperm(sub.numel())[:500000]]
        lv.append(float(torch.quantile(sub, q)) if sub.numel() else 1.0)
    lv = torch.tensor(lv).cummax(0).values.clamp_min(1e-6)  # monotone in edge strength
    centres = (cuts[:-1] + cuts[1:]) / 2
    def norm(amap, ed):
        idx = torch.bucketize(ed.clamp(cuts[0], cuts[-1]), centres).clamp(1, nb - 1)
        a, b = centres[idx - 1], centres[idx]
        t = ((ed - a) / (b - a).clamp_min(1e-9)).clamp(0, 1)
        g = lv[idx - 1] * (1 - t) + lv[idx] * t
        return amap / g
    return norm

def topk(m, k=200):
    return float(m.flatten().topk(k).values.mean())

def analyse(path):
    rec = torch.load(path, weights_only=False)
    N = [n for n in rec["normals"] if not n["shift"]]
    NS = rec["normals"]
    P, T = rec["pseudo"], rec["test"]
    w = (1.0 / torch.cat([n["terms"].float() for n in N]).mean(dim=(0, 2, 3))).tolist()
    ub = uncertain_level([n["agreement"] for n in N])
    out = {}
    for name, sigma, fn in [("max s4", 4, "max")] or [("max s8", 8, "max"), ("top200 s4", 4, "topk"),
                            ("edge-norm s4", 4, "edge"), ("edge-norm s8", 8, "edge"),
                            ("mass q999 s4", 4, "mass999"), ("mass q99 s4", 4, "mass99"),
                            ("mass q999 s2", 2, "mass999"), ("maxmass s4", 4, "maxmass")]:
        mN, mNS, mP, mT = (maps_of(x, w, sigma) for x in (N, NS, P, T))
        if fn in ("edge", "topkedge"):
            norm = fit_edge_norm(mN, [edge(n["render"]) for n in N])
            f = (lambda m, it: float(norm(m, edge(it["render"])).max())) if fn == "edge" else \
                (lambda m, it: topk(norm(m, edge(it["render"]))))
        elif fn.startswith("mass") or fn == "maxmass":
            pix = torch.cat([m.flatten() for m in mN])
            pix = pix[torch.randperm(pix.numel())[:1000000]]
            tau = float(torch.quantile(pix, 0.99 if fn == "mass99" else 0.999))
            if fn == "maxmass":
                mx = np.median([float(m.max()) for m in mN])
                ms = np.median([float((m - tau).clamp_min(0).sum()) for m in mN]) + 1e-6
                f = lambda m, it: max(float(m.max()) / mx, float((m - tau).clamp_min(0).sum()) / ms)
            else:
                f = lambda m, it: float((m - tau).clamp_min(0).sum())
        elif fn == "max":
            f = lambda m, it: float(m.max())
        else:
            f = lambda m, it: topk(m)
        sN = [f(m, it) for m, it in zip(mN, N)]
        sNS = [f(m, it) for m, it in zip(mNS, NS)]
        sP = [f(m, it) for m, it in zip(mP, P) if it["agreement"] >= ub]
        sT = [f(m, it) for m, it in zip(mT, T)]
        lab = [it["label"] for it in T]; typ = [it["type"] for it in T]
        unc = [it["agreement"] < ub for it in T]
        res = {"auroc": image_auroc(sT, lab)}
        for t in ("Burrs", "Missing", "Stains"):
            idx = [i for i in range(len(T)) if lab[i] == 0 or typ[i] == t]
            res[t] = image_auroc([sT[i] for i in idx], [lab[i] for i in idx])
        thr = {"robust": robust_threshold(sN), "pseudo": f1_threshold(sNS, sP, 0.05),
               "pseudo-normals-only": f1_threshold(sN, sP, 0.05),
               "pseudo0": f1_threshold(sNS, sP, 0.0),
               "min(rob,pse)": min(robust_threshold(sN), f1_threshold(sNS, sP, 0.05)),
               "maxnormal*1.05": 1.05 * max(sNS), "rob z4": robust_threshold(sN, 4.0), "adopted": min(robust_threshold(sNS), f1_threshold(sNS, sP, max(0.05, 1/len(sNS))))}
        for tn, t in thr.items():
            tp = sum(s > t and l == 1 and not u for s, l, u in zip(sT, lab, unc))
            fp = sum(s > t and l == 0 and not u for s, l, u in zip(sT, lab, unc))
            npos = sum(lab); nneg = len(lab) - npos
            res[tn] = (2 * tp / (2 * tp + fp + (npos - tp)), fp / nneg, tp / npos)
        res["uncertain"] = float(np.mean(unc))
        out[name] = res
    return out

if __name__ == "__main__":
    allres = {p: analyse(p) for p in sys.argv[1:]}
    names = list(next(iter(allres.values())).keys())
    for n in names:
        rows = [allres[p][n] for p in allres]
        def mean(k, j=None):
            return np.mean([r[k] if j is None else r[k][j] for r in rows])
        print(f"{n:16s} AUROC {mean('auroc'):.3f} B {mean('Burrs'):.3f} M {mean('Missing'):.3f} "
              f"S {mean('Stains'):.3f} | " + " | ".join(
                  f"{tn} F1 {mean(tn,0):.3f} FA {mean(tn,1):.3f} R {mean(tn,2):.3f}"
                  for tn in ("robust", "pseudo", "pseudo-normals-only", "pseudo0", "min(rob,pse)", "maxnormal*1.05", "rob z4", "adopted")) + f" | unc {mean('uncertain'):.3f}")
        for p in allres:
            r = allres[p][n]
            print(f"    {p.split('/')[-1]:20s} AUROC {r['auroc']:.3f} S {r['Stains']:.3f} "
                  f"robust F1 {r['robust'][0]:.3f} pseudo F1 {r['pseudo'][0]:.3f}")
