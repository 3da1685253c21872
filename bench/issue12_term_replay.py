# ruff: noqa: E501  (a measurement script of a closing note)
"""Calibrate and score again, offline, from ``bench/issue12_term_dump.py``'s terms: the same
poses, with another combination of the map's terms. Each variant re-derives what the
calibration derives from the normals and pseudo-defects (term weights, the normal-error
field left one view out, the scores, the image threshold by ``image_operating_point``) and
labels the test images and line photos at that threshold.

    python bench/issue12_term_replay.py GROUP:DUMP_DIR [...] -- NAME=JSON [...]

JSON (all optional):
- ``"scale"``: a multiplier per term (RGB, then each feature layer) on the calibrated weights;
- ``"blur"``: the map's blur sigma (default the detector's);
- ``"level"``: a multiplier on the level added to the normal-error field before dividing;
- ``"view_sigma"`` (degrees): the field from the held-out views weighted by the nearness of
  their directions to the query's (:class:`ViewWeightedField`);
- ``"score_sigma"`` (degrees): each score divided by the held-out views' scores weighted so
  (a calibration image's own view left out);
- ``"grazing": [C0, P]``: the normalised map times ``min(1, c / C0) ** P`` per pixel, ``c``
  the rendered ``|cos|`` between each Gaussian's shortest axis and the line of sight
  (:func:`facing_map`; 1 off the part);
- ``"edge": B``: the normalised map divided, per pixel, by the normals' excess at its signed
  distance from the render's silhouette (:func:`edge_profile`, bins to B map pixels either
  side);
- ``"train_sigma"`` (degrees): each score divided by ``exp`` of the training views' log
  scores (each at its own camera, :func:`training_view_scores`, cached as
  ``train_scores.npy`` in the dump) weighted by nearness to its direction, to the power
  ``"train_power"`` (default 1); with ``"train_floor": true`` that divisor is relative to its
  median over the held-out views and at least 1 (no view becomes more sensitive); with
  ``"raw_spread": true`` the tail bound's spread is at least the raw scores' (the
  normalisation is not trusted to explain the normals' spread);
- ``"train_normals"`` (degrees): the training views' scores, times the held-out views'
  median ratio to them near their directions, join the image threshold's normals as line
  photos would;
- ``"mix"`` (degrees): the tail bound's floor from a log-normal per direction instead (the
  training views' log score near it plus the held-out views' mean residual to that, their
  spread), averaged over directions uniform on the sphere within the training views' reach
  (:func:`mixture_bound`).

- ``"line": K``: the first K line photos (whose pose was found) join the image threshold's
  normals as ``POST /models/{id}/good-photos`` adds them; the false alarms on 40 good
  images are then counted on the 10 good test images and the line photos from
  ``max(K, 20)`` on (``bench/issue12_line_split.py``'s split; ``"count_from": 20`` with K = 0
  counts today's on the same 20);
- ``"conformal": true``: with at least 19 line photos among the normals, the image
  threshold is at least the k-th largest of their scores, ``k = floor(0.05 (K + 1))``, over
  the cap (a new good photo exchangeable with them exceeds it with probability at most 5 %);
  ``"conformal": "cap"`` / ``"defects"``: the k-th largest of those at most the cap / the
  pseudo-defects' median score;
- ``"weighted": true``: each held-out view weighted by the share of directions (uniform on
  the sphere within the views' reach) nearest to it, in the tail's fit and the F1 choice's
  budget (``bench/issue12_view_weights.py``'s rule, :func:`weighted_threshold`).

``base={}`` must reproduce the dump's own scores (the largest difference is printed).
Prints one row per class and variant, then the means per group.
"""
import collections
import json
import sys
from dataclasses import replace

import cv2
import numpy as np
import torch
from scipy.optimize import brentq
from scipy.stats import t as st

from core.anomaly import Detector
from core.anomaly.agreement import uncertain_level
from core.anomaly.calibrate import (
    _normal_error_fields,
    f1_threshold,
    false_alarm_budget,
    image_operating_point,
    robust_threshold,
)
from core.anomaly.normal_error import NormalErrorField, field_values, splat_back
from core.anomaly.score import combine_terms, resize_map
from core.evaluation.evaluate import verdict_rates
from core.evaluation.metrics import aupro, image_auroc, pixel_auroc
from core.geometry.se3 import quaternion_to_rotation
from core.pose.results import PoseResult
from core.splat.cloud import rgb_to_sh
from core.splat.raster import render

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


def facing_map(det, camera, size):
    """``[size, size]``: the alpha-weighted ``|cos|`` between the Gaussians' shortest axes (their
    normals) and the lines of sight from ``camera``, over the rendered alpha; 1 off the part."""
    cloud = det.cloud
    axes = quaternion_to_rotation(cloud.quats)  # [N, 3, 3], columns the Gaussian's axes
    normal = torch.gather(axes, 2, cloud.log_scales.argmin(1)[:, None, None].expand(-1, 3, 1))[..., 0]
    sight = torch.nn.functional.normalize(cloud.means - camera.center.to(cloud.means), dim=1)
    cos = (normal * sight).sum(1).abs()
    out = render(replace(cloud.detach(), colors=rgb_to_sh(cos[:, None].expand(-1, 3))), camera,
                 torch.zeros(3, device=cloud.means.device))
    both = torch.stack([out.image[0], out.alpha[0]])[None]
    num, a = torch.nn.functional.interpolate(both, size=(size, size), mode="bilinear", align_corners=False)[0]
    return torch.where(a > 0.05, num / a.clamp_min(0.05), torch.ones_like(a)).cpu()


def signed_distance(det, camera, size, bins):
    """``[size, size]`` integer signed distance (map pixels) from the render's silhouette
    (alpha 0.5), positive inside, clipped to ``[-bins, bins]``."""
    out = render(det.cloud.detach(), camera, torch.zeros(3, device=det.cloud.means.device))
    a = torch.nn.functional.interpolate(out.alpha[None], size=(size, size), mode="bilinear", align_corners=False)[0, 0]
    inside = (a > 0.5).cpu().numpy().astype(np.uint8)
    d = cv2.distanceTransform(inside, cv2.DIST_L2, 3) - cv2.distanceTransform(1 - inside, cv2.DIST_L2, 3)
    return torch.from_numpy(np.clip(np.round(d), -bins, bins).astype(np.int64))


def edge_profile(maps, dists, bins):
    """``[2 bins + 1]`` divisors by signed distance: the normals' median per-bin peak over
    their median peak deeper inside than ``bins``, at least 1."""
    peaks = np.array([[float(m[d == b].max()) if (d == b).any() else np.nan for b in range(-bins, bins + 1)]
                      for m, d in zip(maps, dists)])
    ref = np.nanmedian(peaks[:, -1])
    return torch.from_numpy(np.maximum(1.0, np.nan_to_num(np.nanmedian(peaks, 0) / ref, nan=1.0))).float()


def training_view_scores(det, d):
    """``[T, 4]``: each training view's image score at its own camera and its direction."""
    path = f"{d}/train_scores.npy"
    try:
        return np.load(path)
    except FileNotFoundError:
        pass
    rows = []
    for v in det.model.train_views:
        pose = PoseResult(v.camera.world_to_cam.to(det.device), 0.0, 0, True)
        c = det.compare(det.working_image(v.image), pose)
        rows.append([float(det.anomaly_map(c, pose).max()), *direction(v.camera).tolist()])
    rows = np.array(rows)
    np.save(path, rows)
    return rows


def training_log_near(tr, u, sigma_deg):
    """The training views' (``tr [T, 4]``, :func:`training_view_scores`) log score near the
    direction ``u [3]``: their mean weighted by :func:`view_kernel`."""
    k = view_kernel(tr[:, 1:], u, sigma_deg) + 1e-6
    return float((k * tr[:, 0].log()).sum() / k.sum())


def reach_directions(train_dirs, count=4000, seed=0):
    """``[M, 3]`` of ``count`` directions uniform on the sphere, those within the views'
    spacing (the largest nearest-neighbour angle among ``train_dirs [T, 3]``) of one of them."""
    u = np.random.default_rng(seed).normal(size=(count, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    t = np.asarray(train_dirs)
    nn = np.sort(np.arccos(np.clip(t @ t.T, -1, 1)), 1)[:, 1].max()
    return u[np.arccos(np.clip(u @ t.T, -1, 1)).min(1) <= nn]


def mixture_exceedance(log_expected, residuals, count):
    """``P(new normal's score > T)`` as a function of ``T``, when its log score is
    ``log_expected[u] + mean(residuals) + t_{n-1} sd(residuals) sqrt(1 + 1/n)`` at a direction
    ``u`` drawn from ``log_expected [M]`` (``n = count``); also the range to search ``log T`` in."""
    c, sd = float(np.mean(residuals)), float(np.std(residuals, ddof=1)) * np.sqrt(1 + 1 / count)
    g = np.asarray(log_expected) + c
    return (lambda x: float(st.sf((x - g) / sd, count - 1).mean())), (g.min() - 20 * sd, g.max() + 20 * sd)


def mixture_bound(log_expected, residuals, alpha, count):
    """The score that a new normal exceeds with probability ``alpha`` (:func:`mixture_exceedance`)."""
    p, (a, b) = mixture_exceedance(log_expected, residuals, count)
    return float(np.exp(brentq(lambda x: p(x) - alpha, a, b)))


def direction_weights(held_dirs, all_dirs, count=200000, seed=0):
    """``[V]`` weights (mean 1) of held-out views of directions ``held_dirs [V, 3]``: the share
    of :func:`reach_directions` (of ``all_dirs [A, 3]``) nearest to each view."""
    owner = np.argmax(reach_directions(all_dirs, count, seed) @ np.asarray(held_dirs).T, 1)
    w = np.bincount(owner, minlength=len(held_dirs)).astype(float)
    return w / w.mean()


def weighted_threshold(scores, view_of, w_view, defects, z=6.0, alpha=0.05):
    """The image threshold with each normal (``scores``, of held-out views ``view_of``) weighed
    ``w_view[view] / (normals of that view)``: the log-normal tail bound of the weighted fit
    (its count the views' effective number), the highest F1 against ``defects`` above it
    whose weighted false alarms are within the budget, at most the robust cap."""
    sc, view_of = np.asarray(scores), np.asarray(view_of)
    w = w_view[view_of] / np.bincount(view_of, minlength=len(w_view))[view_of]
    x = np.log(sc)
    m = np.average(x, weights=w)
    sd = np.sqrt(np.average((x - m) ** 2, weights=w) * len(x) / (len(x) - 1))
    wv = np.bincount(view_of, weights=w, minlength=len(w_view))
    n = wv.sum() ** 2 / (wv ** 2).sum()
    floor = float(np.exp(m + st.ppf(1 - alpha, n - 1) * sd * np.sqrt(1 + 1 / n)))
    d = np.asarray(defects)
    values = np.unique(np.concatenate([sc, d]))
    cuts = [floor] + [t for t in (values[:-1] + values[1:]) / 2 if t > floor] + [values[-1] * (1 + 1e-9)]
    best, best_f1, budget = cuts[-1], -1.0, false_alarm_budget(len(sc))
    for t in cuts:
        if w[sc > t].sum() / w.sum() > budget:
            continue
        tp, fp = (d > t).sum(), (sc > t).sum()
        f1 = 2 * tp / (2 * tp + fp + len(d) - tp)
        if f1 > best_f1:
            best, best_f1 = t, f1
    return min(best, robust_threshold(list(sc), z))


def replay(det, data, variant, d=None):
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
        if "grazing" in variant:
            c0, power = variant["grazing"]
            m = m * (facing_map(det, c, m.shape[-1]) / c0).clamp(max=1.0) ** power
        if "mask" in e:
            maps[e["name"]] = resize_map(m, e["mask"].shape).numpy()
        return float(m.max())

    if "edge" in variant:  # the normals' excess by distance from the silhouette taken out
        bins, base_score, side = variant["edge"], score, n_maps[0].shape[-1]
        dist = lambda e: signed_distance(det, cam(e), side, bins)  # noqa: E731
        n_norm = [field_at(c, v).normalise(m, c) for m, c, v in zip(n_maps, n_cams, n_view)]
        n_dist = [dist(e) for e in n]
        profiles = {v: edge_profile([m for m, w, ok in zip(n_norm, n_view, sure) if ok and w != v],
                                    [d for d, w, ok in zip(n_dist, n_view, sure) if ok and w != v], bins)
                    for v in [None, *range(views)]}

        def score(e, leave=None):
            base_score(e, leave)
            c = cam(e)
            m = field_at(c, leave).normalise(combine(e), c) / profiles[leave][dist(e) + bins]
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
    if "train_sigma" in variant:  # each score over the training views' near its direction
        tr = torch.from_numpy(training_view_scores(det, d))
        power = variant.get("train_power", 1.0)

        def expected_raw(e):
            return float(np.exp(power * training_log_near(tr, direction(cam(e)), variant["train_sigma"])))

        ref = float(np.median([expected_raw(e) for e in n[:views]])) if variant.get("train_floor") else None

        def expected(e):
            return expected_raw(e) if ref is None else max(1.0, expected_raw(e) / ref)

        raw_n_scores = n_scores
        n_scores = [sc / expected(e) for sc, e in zip(n_scores, n)]
        p_scores = [sc / expected(e) for sc, e in zip(p_scores, data["pseudo"])]
        unscaled = score

        def score(e):
            return unscaled(e) / expected(e)
    extra = []
    if "train_normals" in variant:  # the training views, scaled to the held-out views, as normals
        tr = torch.from_numpy(training_view_scores(det, d))

        def near(e):
            return float(np.exp(training_log_near(tr, direction(cam(e)), variant["train_normals"])))

        ratio = float(np.median([sc / near(e) for sc, e, ok in zip(n_scores, n, sure) if ok]))
        extra = (tr[:, 0] * ratio).tolist()
    k_line = variant.get("line", 0)  # the first K line photos join the normals, as the service adds them
    added = [score(e) for e in data["line"][:k_line] if e["agreement"] >= lo]
    cal = image_operating_point({"line_scores": extra + added,
        "scores": n_scores, "pose_agreement_normal": agree, "uncertain_below": lo,
        "views": views, "tail_count": "views", "z": 6.0, "predicted_false_alarm_target": 0.05,
        "operating_point": "pseudo",
        "pseudo_defects": [{"kind": e["kind"], "area": e["area"], "agreement": e["agreement"], "score": sc}
                           for e, sc in zip(data["pseudo"], p_scores)]})
    ok = [i for i, a in enumerate(agree) if a >= lo] or list(range(len(n)))  # the normals that count
    conf = [p["score"] for p in cal["pseudo_defects"] if p["agreement"] >= lo] or [p["score"] for p in cal["pseudo_defects"]]

    def above(normals, floor):
        """The highest-F1 threshold at or above ``floor`` within the budget, at most the cap."""
        return min(f1_threshold(normals, conf, false_alarm_budget(len(normals)), floor), robust_threshold(normals, 6.0))
    if "mix" in variant:  # the floor from a log-normal per direction, over the directions
        tr = torch.from_numpy(training_view_scores(det, d))
        res = [np.log(n_scores[i]) - training_log_near(tr, direction(n_cams[i]), variant["mix"]) for i in ok]
        g = [training_log_near(tr, torch.from_numpy(u), variant["mix"]) for u in reach_directions(tr[:, 1:].numpy())]
        count = len({n_view[i] for i in ok})
        normals = [n_scores[i] for i in ok]
        cal["image_threshold"] = above(normals, mixture_bound(g, res, 0.05, count))
        cal["predicted_false_alarm_rate"] = mixture_exceedance(g, res, count)[0](np.log(cal["image_threshold"]))
    if variant.get("raw_spread"):  # the tail's spread at least the raw scores' (train_sigma)
        normals = [n_scores[i] for i in ok] + added
        raw = [raw_n_scores[i] for i in ok] + [unscaled(e) for e in data["line"][:k_line] if e["agreement"] >= lo]
        count = len({n_view[i] for i in ok}) + len(added)
        spread = max(np.log(raw).std(ddof=1), np.log(normals).std(ddof=1)) * np.sqrt(1 + 1 / count)
        cal["image_threshold"] = above(normals, float(np.exp(np.log(normals).mean() + st.ppf(0.95, count - 1) * spread)))
        cal["predicted_false_alarm_rate"] = float(st.sf((np.log(cal["image_threshold"]) - np.log(normals).mean()) / spread, count - 1))
    if variant.get("weighted"):
        held = dirs.numpy()
        w_view = direction_weights(held, np.concatenate([training_view_scores(det, d)[:, 1:], held]))
        w_view = np.concatenate([w_view, np.ones(len(added))])  # a line photo: a view of weight 1
        cal["image_threshold"] = weighted_threshold([n_scores[i] for i in ok] + added,
                                                    [n_view[i] for i in ok] + list(range(views, views + len(added))), w_view, conf)
    if variant.get("conformal") and len(added) >= 19:  # at least the k-th largest line photo, over the cap
        k = int(0.05 * (len(added) + 1))
        top = {"cap": cal["robust_threshold"], "defects": float(np.median(conf))}.get(variant["conformal"], np.inf)
        under = sorted(s for s in added if s <= top)
        print(variant["conformal"], f"top {top:.3g}", "photos", " ".join(f"{s:.3g}" for s in sorted(added)[-5:]), file=sys.stderr)
        if len(under) >= k:
            cal["image_threshold"] = max(cal["image_threshold"], under[-k])
    thr = cal["image_threshold"]
    verdict = lambda e, s: "uncertain" if e["agreement"] < lo else "anomalous" if s > thr else "normal"  # noqa: E731
    test = [(e, score(e)) for e in data["test"]]
    line = [(e, score(e)) for e in data["line"][variant.get("count_from", max(k_line, 20 if k_line else 0)):]]
    labels = [e["label"] for e, _ in test]
    r = verdict_rates([verdict(e, s) for e, s in test], labels)
    goods = [verdict(e, s) for e, s in test + line if not e.get("label")]
    stains = [(s, e["label"]) for e, s in test if e["type"] in ("good", "Stains")]
    return {"threshold": thr, "cal_recall": np.mean([sc > thr for sc in conf]),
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
        r = replay(det, data, v, d)
        rows[group][name].append(r)
        pt = "/".join(f"{100 * r['per_type'][t]:.0f}" for t in ("Burrs", "Missing", "Stains"))
        print(f"| {group} | {d.rstrip('/').split('/')[-1]} | {name} | {r['threshold']:.3f} | {r['f1']:.3f} | {r['fa']:.0%} | "
              f"{r['recall']:.1%} | {r['fa40']:.1%} | {r['auroc']:.3f} | {r['stains']:.3f} | {r['pixel']:.4f} | {r['aupro']:.3f} | {pt} | {r['cal_recall']:.0%}, {r['cal_fa']:.1%} | {r['diff']:.2g} |", flush=True)
for group, by in rows.items():
    for name, rs in by.items():
        m = {k: float(np.mean([r[k] for r in rs])) for k in keys}
        print(f"| **{group}, mean of {len(rs)}** | | {name} | | {m['f1']:.3f} | {m['fa']:.1%} | {m['recall']:.1%} | "
              f"{m['fa40']:.1%} | {m['auroc']:.3f} | {m['stains']:.3f} | {m['pixel']:.4f} | {m['aupro']:.3f} | | | |")
