# ruff: noqa: E501  (a measurement script of a closing note)
"""Calibrate and score again, offline, from ``bench/issue12_term_dump.py``'s terms: the same
poses, with another combination of the map's terms. Each variant re-derives what the
calibration derives from the normals and pseudo-defects (term weights, the normal-error
field left one view out, the scores, the image threshold by ``image_operating_point``) and
labels the test images and line photos at that threshold.

    python bench/issue12_term_replay.py GROUP:DUMP_DIR [...] -- NAME=JSON [...]

JSON (all optional): ``"scale"`` a multiplier per term (RGB, then each feature layer) on
the calibrated weights; ``"blur"`` the map's blur sigma (default the detector's);
``"level"`` a multiplier on the level added to the normal-error field before dividing;
``"view_sigma"`` (degrees) the field from the held-out views weighted by the nearness of
their directions to the query's (:class:`ViewWeightedField`); ``"score_sigma"`` (degrees)
each score divided by the held-out views' scores weighted so (a calibration image's own
view left out). ``base={}`` must reproduce the dump's own scores (the largest difference
is printed).
Prints one row per class and variant, then the means per group.
"""
import collections
import json
import sys

import numpy as np
import torch

from core.anomaly import Detector
from core.anomaly.agreement import uncertain_level
from core.anomaly.calibrate import _normal_error_fields, image_operating_point
from core.anomaly.normal_error import NormalErrorField, field_values, splat_back
from core.anomaly.score import combine_terms, resize_map
from core.evaluation.evaluate import verdict_rates
from core.evaluation.metrics import aupro, image_auroc, pixel_auroc

torch.set_num_threads(2)
split = sys.argv.index("--")
dumps = [a.split(":", 1) for a in sys.argv[1:split]]
variants = {a.split("=", 1)[0]: json.loads(a.split("=", 1)[1]) for a in sys.argv[split + 1:]}


def direction(camera):
    """Unit direction ``[3]`` from the origin to ``camera``'s centre."""
    c = camera.center.double().cpu()
    return c / c.norm()


def view_kernel(dirs, u, sigma_deg, leave=None):
    """Weights ``[V]`` of views of directions ``dirs [V, 3]`` for a query of direction ``u``:
    ``exp(-angle^2 / 2 sigma^2)``, view ``leave`` at 0."""
    k = torch.exp(-0.5 * (torch.arccos((dirs @ u).clamp(-1, 1)) / np.radians(sigma_deg)) ** 2)
    if leave is not None:
        k[leave] = 0
    return k


class ViewWeightedField:
    """The normal-error field of the held-out views weighted by :func:`view_kernel`, scaled to
    sum to the views counted (so the prior weighs as in the unweighted field)."""

    def __init__(self, det, maps, cams, view_of, dirs, sure, sigma_deg):
        h, w = det.working_size[::-1]
        self.det, self.dirs, self.sigma = det, dirs, sigma_deg
        self.num = torch.zeros(len(dirs), len(det.cloud))
        self.den = torch.zeros_like(self.num)
        for m, c, v, ok in zip(maps, cams, view_of, sure):
            if ok:
                a, b = splat_back(det.cloud, c, resize_map(m, (h, w)))
                self.num[v] += a.cpu()
                self.den[v] += b.cpu()
        self.prior = float(np.median([float(m.max()) for m, ok in zip(maps, sure) if ok]))
        self.level = 1.0
        side = maps[0].shape[-1]
        self.level = max(float(np.median([float(self.at(c, v).at(c, side).max())
                                          for c, v, ok in zip(cams, view_of, sure) if ok])), 1e-3 * self.prior, 1e-12)

    def at(self, camera, leave=None):
        k = view_kernel(self.dirs, direction(camera), self.sigma, leave)
        k = (k * (k > 0).sum() / k.sum().clamp_min(1e-12)).float()
        values = field_values((k[:, None] * self.num).sum(0), (k[:, None] * self.den).sum(0), self.prior)
        return NormalErrorField(self.det.cloud, values, self.level)


def replay(det, data, variant):
    n = data["normals"]
    cam = lambda e: det.pose_camera_of(e["world_to_cam"])  # noqa: E731
    agree = [e["agreement"] for e in n]
    lo = uncertain_level(agree)
    sure = [a >= lo for a in agree]
    sure = sure if any(sure) else [True] * len(sure)
    w = (1.0 / torch.stack([e["terms"] for e, ok in zip(n, sure) if ok]).mean(dim=(0, 2, 3)).clamp_min(1e-12))
    w = w * torch.tensor(variant.get("scale", [1.0] * len(w)), dtype=w.dtype)
    blur = variant.get("blur", det.config.blur_sigma)

    def combine(e):
        return combine_terms(e["terms"][None], float(w[0]), w[1:].tolist(), blur)[0]

    views = max(e["view"] for e in n) + 1
    n_maps, n_cams, n_view = [combine(e) for e in n], [cam(e) for e in n], [e["view"] for e in n]
    dirs = torch.stack([direction(c) for c in n_cams[:views]])
    if "view_sigma" in variant:  # the field from the views near the query's direction
        fields = ViewWeightedField(det, n_maps, n_cams, n_view, dirs, sure, variant["view_sigma"])
        field_at = fields.at
    else:
        others, _, level, _ = _normal_error_fields(det, n_maps, n_cams, n_view, views, sure)
        for v in [None, *range(views)]:
            others(v).level = level * variant.get("level", 1.0)
        field_at = lambda c, leave=None: others(leave)  # noqa: E731
    maps = {}

    def score(e, leave=None):
        """The image score of a dumped image (its own view ``leave`` out of the field)."""
        c = cam(e)
        m = field_at(c, leave).normalise(combine(e), c)
        m = m if e.get("region") is None else m * e["region"]
        if "mask" in e:
            maps[e["name"]] = resize_map(m, e["mask"].shape).numpy()
        return float(m.max())

    n_scores = [score(e, e["view"]) for e in n]
    p_scores = [score(e, e["view"]) for e in data["pseudo"]]
    plain = score
    if "score_sigma" in variant:  # each score over the held-out views' near its direction
        own = torch.tensor(n_scores[:views], dtype=torch.float64)

        def expected(e, leave=None):
            k = view_kernel(dirs, direction(cam(e)), variant["score_sigma"], leave) + 1e-3
            if leave is not None:
                k[leave] = 0
            return float((k * own).sum() / k.sum())

        n_scores = [sc / expected(e, e["view"]) for sc, e in zip(n_scores, n)]
        p_scores = [sc / expected(e, e["view"]) for sc, e in zip(p_scores, data["pseudo"])]

        def score(e):
            return plain(e) / expected(e)
    cal = image_operating_point({
        "scores": n_scores, "pose_agreement_normal": agree, "uncertain_below": lo,
        "views": views, "tail_count": "views", "z": 6.0, "predicted_false_alarm_target": 0.05,
        "operating_point": "pseudo",
        "pseudo_defects": [{"kind": e["kind"], "area": e["area"], "agreement": e["agreement"], "score": sc}
                           for e, sc in zip(data["pseudo"], p_scores)]})
    thr = cal["image_threshold"]
    verdict = lambda e, s: "uncertain" if e["agreement"] < lo else "anomalous" if s > thr else "normal"  # noqa: E731
    test = [(e, score(e)) for e in data["test"]]
    line = [(e, score(e)) for e in data["line"]]
    labels = [e["label"] for e, _ in test]
    r = verdict_rates([verdict(e, s) for e, s in test], labels)
    goods = [verdict(e, s) for e, s in test + line if not e.get("label")]
    stains = [(s, e["label"]) for e, s in test if e["type"] in ("good", "Stains")]
    conf = [d for d in cal["pseudo_defects"] if d["agreement"] >= lo] or cal["pseudo_defects"]
    return {"threshold": thr, "cal_recall": np.mean([d["score"] > thr for d in conf]),
            "cal_fa": cal["predicted_false_alarm_rate"], "f1": r["image_f1_at_threshold"], "fa": r["false_alarm_rate"],
            "recall": r["recall"], "fa40": np.mean([v == "anomalous" for v in goods if v != "uncertain"]),
            "auroc": image_auroc([s for _, s in test], labels),
            "stains": image_auroc(*zip(*stains)),
            "pixel": pixel_auroc([maps[e["name"]] for e, _ in test], [e["mask"].numpy() for e, _ in test]),
            "aupro": aupro([maps[e["name"]] for e, _ in test], [e["mask"].numpy() for e, _ in test]),
            "diff": max(abs(s - e["score"]) for e, s in test + line),
            "per_type": {t: np.mean([s > thr for e, s in test if e["type"] == t]) for t in ("Burrs", "Missing", "Stains")}}


rows = collections.defaultdict(lambda: collections.defaultdict(list))
keys = ("f1", "fa", "recall", "fa40", "auroc", "stains", "pixel", "aupro")
print("| group | class | variant | threshold | F1 | false alarms | recall | false alarms, 40 | AUROC | Stains AUROC | pixel AUROC | AUPRO | recall B/M/S | calibration: pseudo recall, predicted false alarms | max diff to dump |")
print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
for group, d in dumps:
    det = Detector.load(f"{d}/model")
    det.pose_camera_of = lambda w2c, det=det: det.model.train_views[0].camera.with_pose(w2c.to(det.device))
    data = torch.load(f"{d}/terms.pt", weights_only=False)
    for name, v in variants.items():
        r = replay(det, data, v)
        rows[group][name].append(r)
        pt = "/".join(f"{100 * r['per_type'][t]:.0f}" for t in ("Burrs", "Missing", "Stains"))
        print(f"| {group} | {d.rstrip('/').split('/')[-1]} | {name} | {r['threshold']:.3f} | {r['f1']:.3f} | {r['fa']:.0%} | "
              f"{r['recall']:.1%} | {r['fa40']:.1%} | {r['auroc']:.3f} | {r['stains']:.3f} | {r['pixel']:.4f} | {r['aupro']:.3f} | {pt} | {r['cal_recall']:.0%}, {r['cal_fa']:.1%} | {r['diff']:.2g} |", flush=True)
for group, by in rows.items():
    for name, rs in by.items():
        m = {k: float(np.mean([r[k] for r in rs])) for k in keys}
        print(f"| **{group}, mean of {len(rs)}** | | {name} | | {m['f1']:.3f} | {m['fa']:.1%} | {m['recall']:.1%} | "
              f"{m['fa40']:.1%} | {m['auroc']:.3f} | {m['stains']:.3f} | {m['pixel']:.4f} | {m['aupro']:.3f} | | | |")
