"""Detection and segmentation metrics: image AUROC, pixel AUROC, AUPRO, F1.

Conventions: larger scores mean "more anomalous"; image labels are 1 for anomalous and 0
for normal; ground-truth masks are anomalous where ``mask > 0.5`` (so {0, 1} floats,
booleans and {0, 255} uint8 all work). Maps and masks may be numpy arrays, torch tensors
or sequences of per-image ``[H, W]`` arrays (sizes may differ from image to image);
a channel axis of size 1 (``[N, 1, H, W]``, as ``core`` stores masks) is dropped.

Undefined cases raise ``ValueError``: an AUROC with only one class present, an AUPRO
without any anomalous or without any normal pixel. :func:`f1_at_threshold` returns
``nan`` when there are neither true nor predicted positives (0/0).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy import ndimage
from sklearn.metrics import auc, f1_score, roc_auc_score

# 8-connectivity for the ground-truth regions (MVTec AD's AUPRO).
_EIGHT = np.ones((3, 3), dtype=bool)


def _np(x) -> np.ndarray:
    if hasattr(x, "detach"):  # torch tensor, any device
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _vector(x, name: str) -> np.ndarray:
    a = _np(x).astype(np.float64, copy=False).reshape(-1)
    if a.size == 0:
        raise ValueError(f"{name} is empty")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains nan or inf")
    return a


def _images(x, name: str) -> list[np.ndarray]:
    """A list of 2-D arrays from ``[N, H, W]``, ``[N, 1, H, W]``, ``[H, W]`` or a sequence."""
    if isinstance(x, Sequence) and not isinstance(x, np.ndarray):
        items = [_np(a) for a in x]
    else:
        arr = _np(x)
        if arr.ndim == 2:
            arr = arr[None]
        if arr.ndim == 4 and arr.shape[1] == 1:
            arr = arr[:, 0]
        if arr.ndim != 3:
            raise ValueError(f"{name} must be [N, H, W] (or [N, 1, H, W]), got {arr.shape}")
        items = list(arr)
    out = []
    for a in items:
        if a.ndim == 3 and a.shape[0] == 1:
            a = a[0]
        if a.ndim != 2:
            raise ValueError(f"each of {name} must be [H, W] (or [1, H, W]), got {a.shape}")
        out.append(a)
    if not out:
        raise ValueError(f"{name} is empty")
    return out


def _pairs(maps, masks) -> tuple[list[np.ndarray], list[np.ndarray]]:
    ms, gs = _images(maps, "maps"), _images(masks, "masks")
    if len(ms) != len(gs):
        raise ValueError(f"{len(ms)} maps but {len(gs)} masks")
    for i, (m, g) in enumerate(zip(ms, gs)):
        if m.shape != g.shape:
            raise ValueError(f"map {i} is {m.shape} but its mask is {g.shape} "
                             f"(resize the map first: core.anomaly.score.resize_map)")
    maps_f = [m if m.dtype in (np.float32, np.float64) else m.astype(np.float64) for m in ms]
    if not all(np.all(np.isfinite(m)) for m in maps_f):
        raise ValueError("maps contain nan or inf")
    return maps_f, [g > 0.5 for g in gs]


def _need_both(labels: np.ndarray, what: str) -> None:
    n_pos = int(labels.sum())
    if n_pos == 0 or n_pos == labels.size:
        only = "anomalous" if n_pos else "normal"
        raise ValueError(f"{what} is undefined: only {only} samples are present")


def image_auroc(scores, labels) -> float:
    """Area under the ROC curve of image scores; ``labels`` 1 = anomalous, 0 = normal.

    Ties count one half. Raises ``ValueError`` if only one class is present.

    Example:
        >>> image_auroc([0.1, 0.4, 0.35, 0.8], [0, 0, 1, 1])
        0.75
    """
    s = _vector(scores, "scores")
    y = _vector(labels, "labels")
    if s.shape != y.shape:
        raise ValueError(f"{s.size} scores but {y.size} labels")
    if not np.all((y == 0) | (y == 1)):
        raise ValueError("labels must be 0 (normal) or 1 (anomalous)")
    y = y.astype(bool)
    _need_both(y, "image AUROC")
    return float(roc_auc_score(y, s))


def pixel_auroc(maps, masks) -> float:
    """ROC AUC over all pixels of all images (background included, as the paper does).

    ``maps`` and ``masks`` must have the same per-image shapes. Raises ``ValueError`` if
    no pixel, or every pixel, is anomalous.
    """
    ms, gs = _pairs(maps, masks)
    y = np.concatenate([g.ravel() for g in gs])
    s = np.concatenate([m.ravel() for m in ms])
    _need_both(y, "pixel AUROC")
    return float(roc_auc_score(y, s))


def pro_curve(maps, masks, fpr_limit: float | None = None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The exact per-region-overlap curve of MVTec AD, at every distinct score.

    The ground truth is split into connected regions (8-connectivity, per image). At a
    threshold ``t`` (a pixel is predicted anomalous when its score ``>= t``):

    * PRO(t) = mean over all regions ``k`` of all images of ``|{score >= t} & C_k| / |C_k|``;
    * FPR(t) = ``|{score >= t} & normal| / |normal|`` over the normal pixels of all images.

    One sort gives the whole curve: each region pixel adds ``1 / (K |C_k|)`` to PRO and
    each normal pixel ``1 / |normal|`` to FPR, so cumulative sums in descending score
    order, read at the last pixel of each run of equal scores, are the curve's points.

    Args:
        fpr_limit: if given, the curve stops at the first point with FPR above it (enough
            to integrate up to the limit). Only pixels scoring at least the
            ``(floor(fpr_limit * |normal|) + 1)``-th highest normal score are then sorted,
            found in linear time: about ``fpr_limit`` of the pixels.

    Returns:
        ``(fpr, pro, thresholds)``, each ``[T + 1]``, fpr and pro non-decreasing from
        ``(0, 0)`` (threshold ``+inf``) to ``(1, 1)`` at the smallest score (or to the
        first point past ``fpr_limit``).
    """
    ms, gs = _pairs(maps, masks)
    labels, sizes, offset = [], [np.zeros(1)], 0
    for g in gs:
        lab, n = ndimage.label(g, structure=_EIGHT)
        labels.append(np.where(lab > 0, lab + offset, 0).astype(np.int32).ravel())
        sizes.append(np.bincount(lab.ravel(), minlength=n + 1)[1:].astype(np.float64))
        offset += n
    if offset == 0:
        raise ValueError("AUPRO is undefined: the masks contain no anomalous pixel")
    lab = np.concatenate(labels)
    del labels
    sizes = np.concatenate(sizes)  # index 0: the normal class
    normal = lab == 0
    n_normal = int(normal.sum())
    if n_normal == 0:
        raise ValueError("AUPRO is undefined: the masks contain no normal pixel")
    scores = np.concatenate([m.ravel() for m in ms])

    if fpr_limit is not None and fpr_limit < 1.0:
        # The first curve point past the limit is at the (k+1)-th highest normal score.
        k = int(np.floor(fpr_limit * n_normal))
        normal_scores = scores[normal]
        cut = np.partition(normal_scores, n_normal - k - 1)[n_normal - k - 1]
        del normal_scores
        keep = scores >= cut
        scores, lab = scores[keep], lab[keep]
        del keep
    del normal

    # Each region pixel adds 1/(K |C_k|) to PRO; each normal pixel adds 1/|normal| to FPR.
    weight = np.zeros(offset + 1)
    weight[1:] = 1.0 / (offset * sizes[1:])
    order = np.argsort(-scores, kind="stable")
    s_sorted = scores[order]
    lab_sorted = lab[order]
    del order, scores, lab
    last = np.flatnonzero(np.r_[s_sorted[1:] != s_sorted[:-1], True])  # end of tie runs
    pro = np.r_[0.0, np.cumsum(weight[lab_sorted])[last]]
    fpr = np.r_[0.0, np.cumsum(lab_sorted == 0)[last] / n_normal]
    if fpr_limit is None or fpr_limit >= 1.0:
        pro[-1] = 1.0  # exact end point (cumsum rounding)
    return fpr, np.minimum(pro, 1.0), np.r_[np.inf, s_sorted[last]]


def aupro(maps, masks, fpr_limit: float = 0.3) -> float:
    """Normalised area under the PRO curve up to ``fpr_limit`` (MVTec AD's AUPRO).

    The curve of :func:`pro_curve` is integrated by the trapezoid rule over
    ``FPR in [0, fpr_limit]`` (the PRO at ``fpr_limit`` linearly interpolated) and divided
    by ``fpr_limit``, so a perfect map gives 1 and a random or constant map about
    ``fpr_limit / 2`` (0.15). 100 maps of 224 x 224 (5 M pixels): ~0.7 s, ~90 MB peak
    (~18 bytes per pixel; 100 maps of 800 x 800 need ~1.2 GB, so score at 224 if short).

    Raises ``ValueError`` if the masks have no anomalous or no normal pixel.
    """
    if not 0.0 < fpr_limit <= 1.0:
        raise ValueError(f"fpr_limit must be in (0, 1], got {fpr_limit}")
    fpr, pro, _ = pro_curve(maps, masks, fpr_limit)
    # Last point at or before the limit; cut the segment that crosses it.
    i = int(np.searchsorted(fpr, fpr_limit, side="right"))  # fpr[i-1] <= limit < fpr[i]
    x, y = fpr[:i], pro[:i]
    if x[-1] < fpr_limit:
        x0, x1, y0, y1 = fpr[i - 1], fpr[i], pro[i - 1], pro[i]
        y_lim = y0 + (y1 - y0) * (fpr_limit - x0) / (x1 - x0)
        x, y = np.r_[x, fpr_limit], np.r_[y, y_lim]
    return float(auc(x, y) / fpr_limit)


def f1_at_threshold(scores, labels, threshold: float) -> float:
    """F1 of ``score >= threshold`` against ``labels`` (1/True = anomalous).

    Works at image level (``scores [N]``, ``labels [N]``) and at pixel level (maps and
    masks of the same shapes; masks binarised at 0.5, everything flattened). Returns
    ``nan`` when there are neither true nor predicted positives.
    """
    s, y = np.squeeze(_np(scores)), np.squeeze(_np(labels))
    if s.shape != y.shape:
        raise ValueError(f"scores {s.shape} and labels {y.shape} differ in shape")
    s = _vector(s, "scores")
    y = y.reshape(-1) > 0.5
    pred = s >= threshold
    return float(f1_score(y, pred, zero_division=np.nan))
