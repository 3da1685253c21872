"""Evaluation of a detector on a test set: pose accuracy (when true poses are known) and
MAD-style detection metrics. The ``eval-pose`` and ``eval`` commands print these."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import torch
from torch import Tensor

from ..geometry.se3 import pose_errors
from ..io.views import TestItem
from .metrics import aupro, image_auroc, pixel_auroc

SUCCESS_ROTATION_RAD = 0.05
SUCCESS_TRANSLATION = 0.05


def _mean(xs):
    return float(statistics.fmean(xs)) if xs else float("nan")


def _median(xs):
    return float(statistics.median(xs)) if xs else float("nan")


def subset(items, limit):
    """``limit`` items spread evenly over ``items`` (all when ``limit`` is None)."""
    if limit and limit < len(items):
        step = len(items) / limit
        return [items[int(i * step)] for i in range(limit)]
    return items


COARSE_HIT_ROTATION_RAD = 0.1  # a coarse start "in the right basin" (issue 17)
COARSE_HIT_TRANSLATION = 0.05  # of the camera's distance to the origin
MARGIN_NO_RIVAL = 10.0  # the basin margin counted when no start screened into another basin


def image_displacement_px(cloud, camera, truth_world_to_cam: Tensor) -> float:
    """How far the found pose moves the part in the image: the mean distance, in pixels of
    ``camera`` (the found pose at the working size), between the projections of the
    cloud's Gaussian centres at ``camera``'s pose and at the true ``truth_world_to_cam
    [4, 4]``, weighted by their opacities. A turn about a thin part's long axis shows as a
    large rotation error and a small displacement: the image barely tells it."""
    means = cloud.means.detach()
    camera = camera.to(means.device)
    d = (camera.project(means)
         - camera.project(means, truth_world_to_cam.to(means.device))).norm(dim=1)
    w = cloud.opacities.detach().double().reshape(-1)
    keep = torch.isfinite(d)
    return float((d[keep] * w[keep]).sum() / w[keep].sum().clamp_min(1e-12))


def evaluate_pose(detector, items: list[TestItem],
                  log: Callable[[str], None] | None = None) -> dict:
    """Estimate each item's pose without its truth, then compare with ``item.camera``.

    Besides the errors: the coarse stage's hit rate (share of queries with a starting
    pose within 0.1 rad and 5 % of the camera distance of the truth: among all the starts
    handed to refinement, and as the first start) and how well a pose confidence tells a
    right pose (success) from a wrong one: the AUROC of the pose agreement
    (:func:`core.anomaly.agreement.pose_agreement` at the refined pose), of the negated
    refinement residual and of the margin to the second-best basin
    (:attr:`core.pose.PoseDiagnostics.basin_margin`). The errors in the image as well: the
    part's displacement in pixels of the working size (:func:`image_displacement_px`)."""
    from ..anomaly.agreement import pose_agreement

    items = [it for it in items if it.camera is not None]
    if not items:
        raise ValueError("no test item has a known pose to compare with")
    rot, trans, c_rot, c_trans, secs, renders, px = [], [], [], [], [], [], []
    hit_any, hit_top, agree, resid, margin = [], [], [], [], []
    for k, it in enumerate(items):
        t0 = time.perf_counter()
        pose, c, stages, _ = detector.locate_photo(detector.working_image(it.image))
        # the pose search's own time (coarse, refine, a re-refinement after an exposure drift)
        secs.append(time.perf_counter() - t0 - stages["score"])
        truth = it.camera.cam_to_world
        r, t = pose_errors(pose.cam_to_world, truth)
        coarse = torch.linalg.inv(pose.diagnostics.coarse_world_to_cam.double())
        cr, ct = pose_errors(coarse, truth)
        rot.append(r), trans.append(t), c_rot.append(cr), c_trans.append(ct)
        px.append(image_displacement_px(detector.cloud, detector.pose_camera(pose),
                                        torch.linalg.inv(truth.double())))
        renders.append(pose.renders)
        dist = float(truth[:3, 3].double().norm())
        hits = []
        for w2c in pose.diagnostics.candidates_world_to_cam:
            hr, ht = pose_errors(torch.linalg.inv(w2c.double()), truth)
            hits.append(hr < COARSE_HIT_ROTATION_RAD and ht < COARSE_HIT_TRANSLATION * dist)
        hit_any.append(any(hits)), hit_top.append(bool(hits and hits[0]))
        agree.append(pose_agreement(c.query, c.rendered)), resid.append(pose.loss)
        m = pose.diagnostics.basin_margin  # None: no other basin among the starts
        margin.append(MARGIN_NO_RIVAL if m is None else min(m, MARGIN_NO_RIVAL))
        if log:
            log(f"{k + 1}/{len(items)} {it.name}: rot {r:.4f} rad, trans {t:.4f}, "
                f"{px[-1]:.3f} px in the image "
                f"(coarse {cr:.3f} / {ct:.3f}, right basin among starts: {any(hits)}), "
                f"agreement {agree[-1]:.3f}, residual {resid[-1]:.5f}, basin margin "
                f"{margin[-1]:.4g}, {pose.renders} renders, {secs[-1]:.2f} s")
    ok = [r < SUCCESS_ROTATION_RAD and t < SUCCESS_TRANSLATION for r, t in zip(rot, trans)]
    both = 0 < sum(ok) < len(ok)
    return {
        "queries": len(items),
        "translation_error_mean": _mean(trans),
        "translation_error_median": _median(trans),
        "rotation_error_mean_rad": _mean(rot),
        "rotation_error_median_rad": _median(rot),
        "image_displacement_px_mean": _mean(px),
        "image_displacement_px_median": _median(px),
        "success_rate": sum(ok) / len(ok),
        "coarse_translation_error_mean": _mean(c_trans),
        "coarse_rotation_error_mean_rad": _mean(c_rot),
        "coarse_hit_rate": sum(hit_any) / len(hit_any),
        "coarse_top_hit_rate": sum(hit_top) / len(hit_top),
        "pose_agreement_mean": _mean(agree),
        # None when every pose is right (or every one wrong): nothing to separate
        "confidence_auroc_agreement": image_auroc(agree, [int(o) for o in ok]) if both else None,
        "confidence_auroc_residual": image_auroc([-x for x in resid], [int(o) for o in ok])
        if both else None,
        "confidence_auroc_margin": image_auroc(margin, [int(o) for o in ok]) if both else None,
        "seconds_per_query_median": _median(secs),
        "renders_per_query_median": _median(renders),
    }


def verdict_rates(verdicts: list[str], labels: list[int]) -> dict:
    """Figures of the labels a detector gave (``normal`` / ``anomalous`` / ``uncertain``)
    against the truth (1 defective): F1 of "anomalous", the false-alarm rate (good images
    called anomalous), the recall (defective images called anomalous) and the uncertain
    rate (of all images; an uncertain image counts as neither alarm nor detection)."""
    good = [v for v, y in zip(verdicts, labels) if y == 0]
    bad = [v for v, y in zip(verdicts, labels) if y == 1]
    tp = sum(v == "anomalous" for v in bad)
    fp = sum(v == "anomalous" for v in good)
    fn = len(bad) - tp
    out = {"image_f1_at_threshold": 2 * tp / (2 * tp + fp + fn) if tp + fp + fn else float("nan"),
           "false_alarm_rate": fp / len(good) if good else float("nan"),
           "recall": tp / len(bad) if bad else float("nan"),
           "uncertain_rate": sum(v == "uncertain" for v in verdicts) / max(len(verdicts), 1)}
    return out


def evaluate_detection(detector, items: list[TestItem],
                       log: Callable[[str], None] | None = None,
                       keep: Callable[[TestItem, object], None] | None = None,
                       baseline: bool = False) -> dict:
    """Detect every item; image AUROC, pixel AUROC, AUPRO and, from the labels the line
    would act on (:func:`verdict_rates`), F1, false-alarm rate, recall and uncertain rate,
    overall and per defect type (each type against the good images; ``images`` counts
    both, ``good_images`` and ``defective_images`` each). ``baseline``: the
    no-pose baseline instead (each query against its most similar training image)."""
    scores, labels, maps, masks, types, secs, verdicts = [], [], [], [], [], [], []
    for k, it in enumerate(items):
        t0 = time.perf_counter()
        if baseline:
            score, amap = detector.detect_without_pose(it.image)
            verdict = ""
        else:
            res = detector.detect(it.image)
            score, amap, verdict = res.score, res.anomaly_map, f" ({res.label})"
            verdicts.append(res.label)
            if keep:
                keep(it, res)
        secs.append(time.perf_counter() - t0)
        scores.append(score), labels.append(it.label), types.append(it.defect_type)
        maps.append(amap.numpy()), masks.append(it.mask[0].numpy())
        if log:
            log(f"{k + 1}/{len(items)} {it.name}: score {score:.4g}{verdict}, {secs[-1]:.2f} s")
    decided = detector.calibrated and not baseline

    def block(idx: list[int]) -> dict:
        s = [scores[i] for i in idx]
        lab = [labels[i] for i in idx]
        out = {"images": len(idx), "good_images": len(idx) - sum(lab),
               "defective_images": sum(lab)}
        if 0 < sum(lab) < len(lab):  # rankings need both kinds (a capture has good ones only)
            out.update(image_auroc=image_auroc(s, lab),
                       pixel_auroc=pixel_auroc([maps[i] for i in idx], [masks[i] for i in idx]),
                       aupro=aupro([maps[i] for i in idx], [masks[i] for i in idx]))
        else:
            out.update(image_auroc=None, pixel_auroc=None, aupro=None)
        if decided:
            out.update(verdict_rates([verdicts[i] for i in idx], lab))
        return out

    good = [i for i, t in enumerate(types) if labels[i] == 0]
    result = block(list(range(len(items))))
    result["seconds_per_image_median"] = _median(secs)
    result["per_type"] = {t: block(good + [i for i, tt in enumerate(types) if tt == t])
                          for t in sorted({t for i, t in enumerate(types) if labels[i] == 1})}
    return result
