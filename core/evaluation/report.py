"""The calibration report for people (``calibration.png``): a histogram of the normal and
synthetic-defect scores with the threshold, and example pseudo-defects with their masks."""

from __future__ import annotations

import cv2
import numpy as np

from ..io.images import to_uint8

BLUE, RED, BLACK, GREY = (40, 90, 200), (210, 50, 40), (20, 20, 20), (150, 150, 150)


def _text(img: np.ndarray, text: str, xy: tuple[int, int], scale: float = 0.45,
          colour=BLACK) -> None:
    cv2.putText(img, text, xy, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


def score_histogram(normal: list[float], defect: list[float], threshold: float,
                    width: int = 640, height: int = 240) -> np.ndarray:
    """RGB uint8 ``[height, width, 3]``: both score histograms (log-spaced bins) and the
    threshold as a vertical line."""
    img = np.full((height, width, 3), 255, np.uint8)
    every = np.asarray(list(normal) + list(defect) + [threshold], dtype=np.float64)
    lo, hi = np.log10(max(every.min(), 1e-6)), np.log10(max(every.max(), 1e-6))
    hi = hi if hi > lo else lo + 1.0
    bins = np.linspace(lo, hi + 1e-9, 31)
    left, right, top, bottom = 40, width - 10, 30, height - 40

    def x_of(v):
        return int(left + (np.log10(max(v, 1e-6)) - lo) / (hi - lo) * (right - left))

    hn = np.histogram(np.log10(np.maximum(normal, 1e-6)), bins)[0]
    hd = np.histogram(np.log10(np.maximum(defect, 1e-6)), bins)[0]
    peak = max(1, int(max(hn.max(initial=0), hd.max(initial=0))))
    bw = (right - left) / (len(bins) - 1)
    for i, (a, b) in enumerate(zip(hn, hd)):
        x0 = int(left + i * bw)
        for count, colour, off in ((a, BLUE, 0), (b, RED, bw / 2)):
            if count:
                y = int(bottom - count / peak * (bottom - top))
                cv2.rectangle(img, (int(x0 + off), y), (int(x0 + off + bw / 2) - 1, bottom),
                              colour, -1)
    cv2.line(img, (left, bottom), (right, bottom), GREY, 1)
    tx = x_of(threshold)
    cv2.line(img, (tx, top - 10), (tx, bottom), BLACK, 2)
    _text(img, f"threshold {threshold:.4g}", (min(tx + 4, width - 140), top))
    _text(img, f"normal ({len(normal)})", (left, height - 22), colour=BLUE)
    _text(img, f"synthetic defects ({len(defect)})", (left + 150, height - 22), colour=RED)
    _text(img, f"score (log): {10 ** lo:.3g} .. {10 ** hi:.3g}", (left + 380, height - 22))
    return img


def calibration_report(cal: dict, tile: int = 120) -> np.ndarray:
    """RGB uint8: the histogram above a row of example pseudo-defects (the photo with the
    defect, its mask outlined in green, its kind and score)."""
    defects = cal.get("pseudo_defects", [])
    normals = list(cal["scores"]) + list(cal.get("line_scores") or [])  # with line photos
    hist = score_histogram(normals, [d["score"] for d in defects], cal["image_threshold"])
    panels = []
    for ex in cal.get("examples", []):
        img = cv2.resize(to_uint8(ex["image"]), (tile, tile), interpolation=cv2.INTER_NEAREST)
        mask = cv2.resize(ex["mask"].numpy().astype(np.uint8), (tile, tile),
                          interpolation=cv2.INTER_NEAREST)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(img, contours, -1, (0, 200, 0), 1)
        caption = np.full((18, tile, 3), 255, np.uint8)
        _text(caption, f"{ex['kind']} {ex['score']:.3g}", (3, 13), 0.4,
              RED if ex["score"] > cal["image_threshold"] else BLACK)
        panels.append(np.concatenate([img, caption], 0))
    if not panels:
        return hist
    row = np.concatenate(panels, 1)
    width = max(hist.shape[1], row.shape[1])
    pad = lambda a: np.pad(a, ((0, 0), (0, width - a.shape[1]), (0, 0)), constant_values=255)
    return np.concatenate([pad(hist), pad(row)], 0)
