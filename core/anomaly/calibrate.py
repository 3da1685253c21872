"""Thresholds set before any real defect was seen, from the product's held-out defect-free
views and synthetic 3D defects on its own cloud (:mod:`core.anomaly.pseudo`).

The whole detection (coarse and fine pose, then scoring) runs on every calibration image,
whose pose it does not get:

* normals: each held-out view, and ``shifts`` copies of it moved by a few pixels (a small
  pan of the camera; the background is white, so nothing is lost at the border);
* pseudo-defects: for each held-out view, ``defects_per_kind`` defects of each kind (Burrs,
  Missing, Stains; one by default: two moved no threshold at 64 px and added a false alarm
  at 128 px, docs/RESULTS.md), of a random size, added to the real photo.

From them:

* term weights: each term of the anomaly map (RGB, each feature layer) divided by its mean
  over the normals, so that every term counts about equally (the normals whose pose was
  lost, see ``uncertain_below``, set neither the weights nor the field);
* the normal-error field (:mod:`core.anomaly.normal_error`): the normals' maps splatted
  back onto the cloud; every map (normals, pseudo-defects, and later every detection) is
  divided by it at its pose plus a level. A calibration image is divided by the field of
  the *other* views (leave one view out), so that its own error does not hide itself;
* thresholds, by ``statistic``: ``"pseudo"`` (the default): the highest F1 between normals
  (with shifted copies) and pseudo-defects with at most 5% false alarms on the normals
  (:func:`f1_threshold`) and at least the score that 5% of *new* normals exceed by the
  normals' log-normal tail (:func:`normal_tail_bound`: about 11 held-out views cannot hold
  5% empirically, a new normal exceeds the largest of them 1 time in 12; a view and its
  shifted copies count as one draw, :func:`_independent_normals`), and the highest
  pixel-level F1 against the pseudo-defect masks;
  ``"robust"``: image threshold = median + ``z`` x 1.4826 x MAD of the held-out scores,
  pixel threshold = (1 + margin) x the ``pixel_quantile`` quantile of their map values.
  Chosen on two generated classes (seed 0, classes 00 and 01, the first generator): mean
  F1 0.939, false alarms 5%, recall 90% for ``"pseudo"`` against 0.849, 0%, 75% for
  ``"robust"`` (too conservative: it never sees a defect); reported on classes never tuned
  on in docs/RESULTS.md. The tail bound, on nine tuning classes (seeds 0, 5, 7, 9): false
  alarms 7.8% -> 3.3%, recall 86 -> 83%, F1 0.911 -> 0.898
  (``bench/issue12_operating_point.py``);
* expected recall per defect kind and size, at the image threshold;
* ``uncertain_below``: the median pose agreement
  (:func:`core.anomaly.agreement.pose_agreement`) of the normals less 4 robust sigmas (at
  least 0.1): below it the pose search lost the part and the answer is "uncertain"; such
  calibration images are left out of the thresholds below. The detector's second-look
  level (at least 0.05 below the median, :func:`core.anomaly.agreement.second_look_level`)
  and its restart level (:func:`core.anomaly.agreement.restart_level`) are derived from the
  same stored agreements (``pose_agreement_normal``);
* ``score_spread``: the robust spread of the normal scores (1.4826 MAD), for the
  normalised score.

All is stored in the model's metadata (``calibration``), with the scores it came from; the
field's values per Gaussian in its extras (``normal_error``). Because the scores are stored,
the image threshold can be derived again without detecting anything
(:func:`image_operating_point`): good photos from the line, detected as the line detects
them, join the normals that way (:func:`add_good_photos`, :func:`with_good_scores`; the
service's ``POST /models/{id}/good-photos``).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from scipy.stats import t as student_t
from torch import Tensor

from ..geometry.camera import Camera
from ..io.views import View
from .agreement import pose_agreement, restart_level, second_look_level, uncertain_level
from .detect import NORMAL_ERROR
from .normal_error import NormalErrorField, field_values, splat_back
from .pseudo import KINDS, pseudo_defect
from .score import resize_map

STATISTICS = ("pseudo", "robust")
SIZE_BUCKETS = ((0.005, "under 0.5% of the image"), (0.02, "0.5-2% of the image"),
                (1.01, "over 2% of the image"))
MAX_FALSE_ALARM = 0.05  # the operating point: at most this share of calibration normals
# ... and at most this share of new normals by the normals' log-normal tail
# (normal_tail_bound); recorded by a calibration (calibrations from before it: none)
PREDICTED_FALSE_ALARM = 0.05
MIN_TAIL_NORMALS = 5  # fewer normals than this: no tail bound


def false_alarm_budget(n_normals: int) -> float:
    """Share of the calibration normals the image threshold may call anomalous:
    :data:`MAX_FALSE_ALARM`, but at least one image, so that with few held-out views one
    badly fitted view does not set the threshold on its own."""
    return max(MAX_FALSE_ALARM, 1.0 / max(n_normals, 1))


def _log_normal_fit(scores: list[float], independent: int | None = None
                    ) -> tuple[float, float, int] | None:
    """(mean, standard deviation, count) of the logs of ``scores``, the count being
    ``independent`` (how many of them are independent draws; default all) and at most
    ``len(scores)``; ``None`` under :data:`MIN_TAIL_NORMALS` of them or without spread."""
    x = np.log(np.maximum(np.asarray(scores, dtype=np.float64), 1e-12))
    n = len(x) if independent is None else min(int(independent), len(x))
    if n < MIN_TAIL_NORMALS or not np.std(x) > 0:
        return None
    return float(x.mean()), float(x.std(ddof=1)), n


def normal_tail_bound(scores: list[float], alpha: float, independent: int | None = None
                      ) -> float:
    """The score that a new defect-free image exceeds with probability ``alpha`` if the
    normals' ``scores`` are log-normal: the upper ``1 - alpha`` prediction bound
    ``exp(m + t_{n-1}(1 - alpha) * s * sqrt(1 + 1/n))`` of their logs (mean ``m``, standard
    deviation ``s`` of all of them; ``n`` the ``independent`` ones among them, default all).
    The largest of ``n`` normals is exceeded by about ``1 / (n + 1)`` of new ones (8 % with 11
    held-out views), so an empirical budget on so few cannot hold 5 %; the bound
    extrapolates the tail. A view and its shifted copy score nearly alike: counted as two
    draws, 11 views and their copies give a bound that 6.5 % of new normals exceed instead of
    5 % (simulated, docs/RESULTS.md). ``-inf`` (no bound) when the fit is undefined
    (:func:`_log_normal_fit`)."""
    fit = _log_normal_fit(scores, independent)
    if fit is None:
        return float("-inf")
    m, s, n = fit
    return float(np.exp(m + student_t.ppf(1.0 - alpha, n - 1) * s * np.sqrt(1.0 + 1.0 / n)))


def predicted_false_alarm(scores: list[float], threshold: float,
                          independent: int | None = None) -> float | None:
    """The share of new defect-free images above ``threshold`` under the same log-normal
    predictive distribution as :func:`normal_tail_bound` (``None`` when undefined)."""
    fit = _log_normal_fit(scores, independent)
    if fit is None or not threshold > 0:
        return None
    m, s, n = fit
    return float(student_t.sf((np.log(threshold) - m) / (s * np.sqrt(1.0 + 1.0 / n)), n - 1))


def robust_threshold(scores: list[float], z: float = 6.0) -> float:
    """``median + z * 1.4826 * MAD`` of ``scores`` (at least just above their median)."""
    t = torch.tensor(scores, dtype=torch.float64)
    med = t.median()
    sigma = 1.4826 * (t - med).abs().median()
    return float(med + z * sigma.clamp_min(1e-6 * med.abs().clamp_min(1.0)))


def f1_threshold(normal: list[float], defect: list[float],
                 max_false_alarm: float = 1.0, floor: float = float("-inf")) -> float:
    """The threshold (``score > t`` is anomalous) of the highest F1 of ``defect`` against
    ``normal`` scores among those at or above ``floor`` that call at most
    ``max_false_alarm`` of the normals anomalous, half-way between the two scores it falls
    between or at ``floor`` itself (the lowest such threshold when several tie)."""
    values = sorted(set(normal) | set(defect))
    cuts = [values[0] - 1e-9 * max(1.0, abs(values[0]))]
    cuts += [(a + b) / 2 for a, b in zip(values, values[1:])]
    cuts.append(values[-1] * (1 + 1e-9) + 1e-12)
    if np.isfinite(floor):
        cuts = sorted([floor] + [t for t in cuts if t > floor])
    n, d = np.asarray(normal), np.asarray(defect)
    best, best_f1 = cuts[-1], -1.0
    for t in cuts:
        tp = int((d > t).sum())
        fp = int((n > t).sum())
        if fp > max_false_alarm * len(n):
            continue
        f1 = 2 * tp / (2 * tp + fp + (len(d) - tp)) if len(d) else 0.0
        if f1 > best_f1:
            best, best_f1 = t, f1
    return float(best)


def shifted(image: Tensor, dx: int, dy: int) -> Tensor:
    """``image [3, H, W]`` moved by ``(dx, dy)`` pixels, white where it moved away."""
    out = torch.ones_like(image)
    h, w = image.shape[-2:]
    ys, yd = (slice(0, h - dy), slice(dy, h)) if dy >= 0 else (slice(-dy, h), slice(0, h + dy))
    xs, xd = (slice(0, w - dx), slice(dx, w)) if dx >= 0 else (slice(-dx, w), slice(0, w + dx))
    out[:, yd, xd] = image[:, ys, xs]
    return out


def _pixel_f1_threshold(maps: list[Tensor], masks: list[Tensor], normals: list[Tensor],
                        rng: np.random.Generator) -> float:
    """The map value of the highest pixel F1 against the masks (normal maps: all
    negatives), over 64 candidates between quantiles of the defect pixels' values."""
    pos = torch.cat([m[k] for m, k in zip(maps, masks)]).double()
    neg = torch.cat([m[~k] for m, k in zip(maps, masks)] + [m.flatten() for m in normals])
    if neg.numel() > 2_000_000:
        neg = neg[torch.from_numpy(rng.choice(neg.numel(), 2_000_000, replace=False))]
    neg = neg.double()
    best, best_f1 = float(pos.quantile(0.5)), -1.0
    for t in torch.quantile(pos, torch.linspace(0.02, 0.98, 64, dtype=torch.float64)):
        tp = int((pos > t).sum())
        fp = int((neg > t).sum())
        f1 = 2 * tp / (2 * tp + fp + (pos.numel() - tp))
        if f1 > best_f1:
            best, best_f1 = float(t), f1
    return best


def calibrate(detector, views: list[View], *, statistic: str = "pseudo", shifts: int = 1,
              seed: int = 0, margin: float = 0.1, pixel_quantile: float = 0.999,
              z: float = 6.0, normal_error: bool = True, defects_per_kind: int = 1,
              progress: Callable[[str], None] | None = None) -> dict:
    """Run ``detector`` (a :class:`core.anomaly.Detector`) on calibration images made from
    ``views`` (held-out, defect-free, with their cameras) and derive its term weights,
    thresholds and expected recall; returns the ``calibration`` metadata (also applied).
    With ``normal_error`` the maps are divided by the normal-error field
    (:mod:`core.anomaly.normal_error`), stored in the model's extras. Good photos from the
    line join the normals of the image threshold afterwards (:func:`add_good_photos`)."""
    if not views:
        raise ValueError("calibration needs at least one defect-free view")
    if statistic not in STATISTICS:
        raise ValueError(f"unknown statistic {statistic!r}: one of {STATISTICS}")
    if defects_per_kind < 1:
        raise ValueError(f"defects_per_kind must be >= 1, got {defects_per_kind}")
    rng = np.random.default_rng(seed)
    detector.apply_calibration({})  # start uncalibrated: the config's feature distance
    size = detector.working_size

    def run(image: Tensor) -> tuple[Tensor, float, Camera]:
        query = detector.working_image(image)
        pose, c, _ = detector.locate(query)  # as detection does: exposure corrected
        return c.terms, pose_agreement(c.query, c.rendered), detector.pose_camera(pose)

    normals = [v.image for v in views]
    if statistic == "pseudo":
        for v in views:
            for _ in range(shifts):
                dx, dy = (int(x) for x in rng.integers(-4, 5, 2))
                normals.append(shifted(v.image, dx, dy))
    normal_view = normal_view_of(len(views), len(normals))
    n_terms, n_agree, n_cams = [], [], []
    for k, img in enumerate(normals):
        t, a, cam = run(img)
        n_terms.append(t), n_agree.append(a), n_cams.append(cam)
        if progress:
            progress(f"calibration: normal {k + 1}/{len(normals)}")
    uncertain_below = uncertain_level(n_agree)
    found = [a >= uncertain_below for a in n_agree]  # the normals whose pose was found
    sure = found if any(found) else [True] * len(n_agree)
    # a normal whose pose was lost sets neither the weights nor the field
    weights = (1.0 / torch.cat([t for t, ok in zip(n_terms, sure) if ok])
               .mean(dim=(0, 2, 3)).clamp_min(1e-12)).tolist()
    n_maps = [detector.combine(t, weights) for t in n_terms]
    field_of_others = None
    if normal_error:
        field_of_others, field, level, n_maps = _normal_error_fields(
            detector, n_maps, n_cams, normal_view, len(views), sure)
    n_scores = [float(m.max()) for m in n_maps]
    cal = {"sensitivity": 0.5, "term_weights": weights,
           "feature_distance": detector.feature_distance, "rgb_shift": detector.rgb_shift,
           "rgb_subpixel": detector.rgb_subpixel, "rgb_orbit": detector.rgb_orbit,
           "views": len(views),
           "normals": len(normals), "scores": n_scores, "score_min": min(n_scores),
           "score_max": max(n_scores), "pose_agreement_normal": n_agree}
    detector.model.extras.pop(NORMAL_ERROR, None)
    if normal_error:
        cal["normal_error_level"] = level
        detector.model.extras[NORMAL_ERROR] = field.cpu()

    cal["uncertain_below"] = uncertain_below
    # the pseudo-defects are located as the line's photos will be: a pose below these levels
    # gets the detector's second looks (DetectConfig.sides_when_doubtful, turn_when_uncertain,
    # restarts_when_doubtful)
    detector.uncertain_below = uncertain_below
    detector.second_look_below = second_look_level(n_agree, uncertain_below)
    detector.restart_below = restart_level(n_agree, detector.second_look_below)
    defects = []
    cloud = detector.cloud.to("cpu")
    # pseudo-defects, for the expected recall and the report always; round by round, so that
    # a calibration with more rounds begins with the same defects as one with fewer
    for vi, v, kind in [(vi, v, kind) for _ in range(defects_per_kind)
                        for vi, v in enumerate(views) for kind in KINDS]:
        pd = pseudo_defect(cloud, v.camera.scaled(*size), v.image, kind, rng)
        if pd is None:
            continue
        t, a, cam = run(pd.image)
        amap = detector.combine(t, weights)
        if field_of_others is not None:  # the view's own normal error left out
            amap = field_of_others(vi).normalise(amap, cam)
        defects.append({"kind": kind, "area": pd.area, "score": float(amap.max()),
                        "agreement": a, "map": resize_map(amap, size[::-1]).cpu(),
                        "mask": pd.mask.cpu(), "image": pd.image})
        if progress:
            progress(f"calibration: pseudo-defect {len(defects)} ({kind})")
    cal["z"] = z
    cal["predicted_false_alarm_target"] = PREDICTED_FALSE_ALARM
    cal["tail_count"] = "views"  # a view and its shifted copies: one draw of the tail
    if statistic == "robust" or not defects:
        cal["operating_point"] = "robust"
        # the pixel threshold from the normals under their own robust threshold
        inliers = [m for m, s in zip(n_maps, n_scores) if s <= robust_threshold(n_scores, z)]
        pixels = torch.cat([m.flatten() for m in inliers])
        if pixels.numel() > 4_000_000:  # torch.quantile's input limit is 16M; subsample
            pixels = pixels[torch.from_numpy(rng.choice(pixels.numel(), 4_000_000,
                                                        replace=False))]
        cal.update(pixel_threshold=(1 + margin) * float(torch.quantile(pixels, pixel_quantile)),
                   margin=margin, pixel_quantile=pixel_quantile,
                   outliers=len(n_maps) - len(inliers), no_visible_pseudo_defect=statistic != "robust")
    else:
        cal["operating_point"] = "pseudo"
        confident = [d for d in defects if d["agreement"] >= uncertain_below] or defects
        n_small = [resize_map(m, size[::-1]).cpu() for m, ok in zip(n_maps, sure) if ok]
        cal["pixel_threshold"] = _pixel_f1_threshold([d["map"] for d in confident],
                                                     [d["mask"] for d in confident], n_small,
                                                     rng)
    if defects:
        cal["pseudo_defects"] = [{k: d[k] for k in ("kind", "area", "score", "agreement")}
                                 for d in defects]
        cal["uncertain_rate"] = float(np.mean([not ok for ok in found]
                                              + [d["agreement"] < uncertain_below
                                                 for d in defects]))
    cal = image_operating_point(cal)
    detector.apply_calibration(dict(cal))
    if defects:
        cal["examples"] = defects[:6]  # for the report; not stored (see strip_examples)
    return cal


def normal_view_of(views: int, normals: int) -> list[int]:
    """The held-out view of each calibration normal, in :func:`calibrate`'s order: the
    ``views`` views, then each view's shifted copies view by view (``normals`` in all, a
    multiple of ``views``)."""
    copies = normals // views - 1
    return list(range(views)) + [(i - views) // copies for i in range(views, normals)]


def _found_normals(cal: dict) -> list[bool]:
    """For each calibration normal (``scores``): whether it counts for the image threshold,
    that is its pose was found (agreement at or above ``uncertain_below``); all of them when
    none was or the agreements are not stored."""
    lo, agree = cal.get("uncertain_below"), cal.get("pose_agreement_normal")
    n = len(cal.get("scores") or [])
    if lo is None or agree is None or len(agree) != n or not any(a >= lo for a in agree):
        return [True] * n
    return [a >= lo for a in agree]


def _normal_scores(cal: dict) -> list[float]:
    """The scores of the calibration normals whose pose was found (:func:`_found_normals`),
    then the good line photos': the normals of the image threshold."""
    scores = [s for s, ok in zip(cal.get("scores") or [], _found_normals(cal)) if ok]
    return scores + [float(s) for s in cal.get("line_scores") or []]


def _independent_normals(cal: dict) -> int:
    """How many of :func:`_normal_scores` are independent draws for the log-normal tail:
    with ``tail_count == "views"`` (recorded by calibrations since it), the held-out views
    with at least one image that counts (a view's shifted copies are nearly the same image)
    and the good line photos; otherwise (older calibrations) every score."""
    held, views = list(cal.get("scores") or []), int(cal.get("views") or 0)
    if cal.get("tail_count") != "views" or not views or len(held) % views:
        return len(_normal_scores(cal))
    counted = {v for v, ok in zip(normal_view_of(views, len(held)), _found_normals(cal)) if ok}
    return len(counted) + len(cal.get("line_scores") or [])


def image_operating_point(cal: dict) -> dict:
    """``cal`` with its image threshold, false-alarm rate, expected recall, score spread and
    statistic derived (again) from the scores it stores: the normals' (``scores``, those with
    ``pose_agreement_normal >= uncertain_below``), the good line photos' (``line_scores``)
    and the pseudo-defects' (``pseudo_defects``). The pixel threshold is left as it is."""
    cal = dict(cal)
    z = float(cal.get("z", 6.0))
    normals, independent = _normal_scores(cal), _independent_normals(cal)
    lo = cal.get("uncertain_below")
    defects = cal.get("pseudo_defects") or []
    n_line = len(cal.get("line_scores") or [])
    line = f"; for the image threshold also {n_line} good photos from the line" if n_line else ""
    point = cal.get("operating_point") or str(cal.get("statistic", "pseudo")).split(":")[0]
    if point == "robust" or not defects:
        t = robust_threshold(normals, z)
        note = (" (no visible pseudo-defect could be drawn on the cloud)"
                if cal.get("no_visible_pseudo_defect") else "")
        cal.update(image_threshold=t, statistic=(
            f"robust: image median + {z:g} x 1.4826 x MAD of held-out scores{line}; pixel "
            f"(1+{cal.get('margin', 0.1)}) x {cal.get('pixel_quantile', 0.999)} quantile of "
            f"their maps{note}"))
    else:
        confident = [d for d in defects if lo is None or d["agreement"] >= lo] or defects
        budget = false_alarm_budget(len(normals))
        alpha = cal.get("predicted_false_alarm_target")
        floor = normal_tail_bound(normals, alpha, independent) if alpha else float("-inf")
        f1_thr = f1_threshold(normals, [d["score"] for d in confident], budget, floor)
        cap = robust_threshold(normals, z)
        t = min(f1_thr, cap)
        tail = (f", at least the score that {alpha:.1%} of new normals exceed by the "
                f"normals' log-normal tail ({floor:.4g}, {independent} independent normals)"
                if np.isfinite(floor) else "")
        cal.update(image_threshold=t, f1_threshold=f1_thr, robust_threshold=cap,
                   tail_bound=floor if np.isfinite(floor) else None, statistic=(
            "pseudo: image and pixel thresholds of the highest F1 between held-out normals "
            f"(and shifted copies{line}) and synthetic 3D defects on the product's cloud "
            f"added to the held-out photos, with at most {budget:.0%} false alarms on the "
            f"normals{tail}, at most their median + {z:g} robust sigmas; images whose pose "
            f"agreement is below {lo if lo is not None else 0:.2f} are uncertain and left out"))
    cal["false_alarm_rate"] = float(np.mean(np.asarray(normals) > t))
    cal["predicted_false_alarm_rate"] = predicted_false_alarm(normals, t, independent)
    if defects:
        cal["expected_recall"] = expected_recall(defects, t)
    med = float(np.median(normals))
    spread = 1.4826 * float(np.median(np.abs(np.asarray(normals) - med)))
    cal["score_spread"] = max(spread, 0.05 * abs(t))
    return cal


MAX_LINE_SCORES = 1000  # good line photos kept for the image threshold (the newest)
# good line photos to add before the false-alarm rate can be trusted: a good part's score
# grows towards the part's side, and the few held-out side views do not bound that tail
# (on three sets of parts never tuned on: 7.0, 11.0 and 4.2 % false alarms with the
# held-out views alone, 5.0, 2.0 and 11.7 % with 20 photos; on the third the photos, many
# seen from above, lowered two thresholds; with the turned renders of DetectConfig.rgb_orbit
# 4.4 and 1.7 % alone, 0 and 6.7 % with 20 photos on a fresh set and the third;
# docs/RESULTS.md, 32nd to 34th sessions)
RECOMMENDED_LINE_PHOTOS = 20


def line_photo_advice(cal: dict) -> str | None:
    """For people: what to do while a calibration has fewer than
    :data:`RECOMMENDED_LINE_PHOTOS` good line photos among its normals (``None`` once it
    has them, or without an image threshold)."""
    have = len(cal.get("line_scores") or [])
    if not cal.get("image_threshold") or have >= RECOMMENDED_LINE_PHOTOS:
        return None
    return (f"{have} good photos from the line are among the normals of the image threshold; "
            f"the held-out views alone under-count good parts seen from the side (up to "
            f"11 % false alarms were measured on parts never tuned on): add at least "
            f"{RECOMMENDED_LINE_PHOTOS - have} more (`splatpose calibrate MODEL --add-good DIR` "
            f"or POST /models/{{id}}/good-photos)")


def require_calibration(cal: dict) -> None:
    """``ValueError`` unless ``cal`` is a calibration whose image threshold can be derived
    again from its stored scores."""
    if not cal.get("image_threshold") or cal.get("uncertain_below") is None \
            or not cal.get("scores"):
        raise ValueError("the model has no calibration to add good photos to; calibrate it "
                         "first")


def with_good_scores(cal: dict, scores: list[float], photos: int | None = None) -> dict:
    """``cal`` with the scores of more good line photos (those whose pose was found) added to
    its ``line_scores`` (the newest :data:`MAX_LINE_SCORES` kept) and the image threshold
    derived again (:func:`image_operating_point`); ``photos``: how many photos were sent
    (default ``len(scores)``), counted in ``line_photos``."""
    require_calibration(cal)
    if any(not np.isfinite(s) for s in scores):
        raise ValueError("a good photo's score is not finite")
    kept = (list(cal.get("line_scores") or []) + [float(s) for s in scores])[-MAX_LINE_SCORES:]
    sent = int(cal.get("line_photos") or 0) + (len(scores) if photos is None else photos)
    return image_operating_point({**cal, "line_scores": kept, "line_photos": sent})


def without_good_scores(cal: dict) -> dict:
    """``cal`` without good line photos: the image threshold of the held-out views alone."""
    require_calibration(cal)
    rest = {k: v for k, v in cal.items() if k not in ("line_scores", "line_photos")}
    return image_operating_point(rest)


def add_good_photos(detector, photos: list[Tensor],
                    progress: Callable[[str], None] | None = None) -> dict:
    """Score defect-free ``photos`` (``[3, H, W]`` each, in [0, 1], any pose) from the line
    exactly as detection scores them; those whose pose is found join the normals of the
    image threshold (:func:`with_good_scores`). The weights, the normal-error field and the
    pixel threshold stay. Applies and returns the new calibration (its ``line_photos``
    counts every photo sent)."""
    cal = detector.model.metadata.get("calibration") or {}
    require_calibration(cal)
    scores = []
    for k, img in enumerate(photos):
        result = detector.detect(img)
        if result.label != "uncertain":  # a lost pose says nothing of normals
            scores.append(float(result.score))
        if progress:
            progress(f"calibration: good photo {k + 1}/{len(photos)}")
    cal = with_good_scores(strip_examples(cal), scores, photos=len(photos))
    detector.apply_calibration(dict(cal))
    return cal


def _normal_error_fields(detector, maps: list[Tensor], cams: list[Camera], view_of: list[int],
                         n_views: int, use: list[bool]):
    """The normal-error field from the normals' raw maps ``[S, S]`` at their estimated
    cameras (those with ``use``, whose pose was found): (a function of a view index giving
    the field of the other views, for that view's own calibration images; the field values
    of all views ``[N]``; the level, the median peak of the other views' field over the
    normals used; all the normals' maps divided)."""
    cloud = detector.cloud
    num = torch.zeros(n_views, len(cloud), device=cloud.means.device)
    den = torch.zeros_like(num)
    h, w = detector.working_size[::-1]
    for m, cam, v, ok in zip(maps, cams, view_of, use):
        if ok:
            a, b = splat_back(cloud, cam, resize_map(m, (h, w)))
            num[v] += a
            den[v] += b
    prior = float(np.median([float(m.max()) for m, ok in zip(maps, use) if ok]))
    values = {None: field_values(num.sum(0), den.sum(0), prior)}
    for v in range(n_views):
        values[v] = field_values(num.sum(0) - num[v], den.sum(0) - den[v], prior)
    fields = {v: NormalErrorField(cloud, val, 1.0) for v, val in values.items()}
    side = maps[0].shape[-1]
    seen = [fields[v].at(cam, side) for cam, v in zip(cams, view_of)]  # the others' field
    level = max(float(np.median([float(f.max()) for f, ok in zip(seen, use) if ok])),
                1e-3 * prior, 1e-12)
    for f in fields.values():
        f.level = level
    return (fields.__getitem__, values[None], level,
            [m / (f.to(m) + level) for m, f in zip(maps, seen)])


def strip_examples(cal: dict) -> dict:
    """The calibration without its example tensors (what goes into ``model.json``)."""
    return {k: v for k, v in cal.items() if k != "examples"}


def expected_recall(defects: list[dict], threshold: float) -> dict:
    """Share of the pseudo-defects of each kind, and of each kind and size, scoring above
    ``threshold``: ``{kind: {"recall", "count", "by_size": {bucket: {"recall", "count"}}}}``."""
    out = {}
    for kind in sorted({d["kind"] for d in defects}):
        mine = [d for d in defects if d["kind"] == kind]
        by_size, lo = {}, 0.0
        for hi, name in SIZE_BUCKETS:
            group = [d for d in mine if lo <= d["area"] < hi]
            if group:
                by_size[name] = {"recall": sum(d["score"] > threshold for d in group) / len(group),
                                 "count": len(group)}
            lo = hi
        out[kind] = {"recall": sum(d["score"] > threshold for d in mine) / len(mine),
                     "count": len(mine), "by_size": by_size}
    return out


def recall_summary(recall: dict) -> list[str]:
    """Lines for people: ``Stains over 2% of the image: 95% (20)``."""
    lines = []
    for kind, r in recall.items():
        lines.append(f"{kind}: {100 * r['recall']:.0f}% of {r['count']}")
        for name, b in r["by_size"].items():
            lines.append(f"  {kind} {name}: {100 * b['recall']:.0f}% ({b['count']})")
    return lines
