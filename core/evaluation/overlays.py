"""Pictures for people: the anomaly map as a heatmap over the image, and the mask outline."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from torch import Tensor

from ..io.images import to_uint8, write_png


def heatmap_overlay(image: Tensor, anomaly_map: Tensor, mask: Tensor | None = None,
                    vmax: float | None = None, weight: float = 0.5) -> np.ndarray:
    """RGB uint8 ``[H, W, 3]``: ``image [3, H, W]`` blended with a JET heatmap of
    ``anomaly_map [H, W]`` (scaled to ``vmax``, default its max), the mask outlined in white."""
    img = to_uint8(image)
    m = anomaly_map.cpu().numpy().astype(np.float32)
    top = float(vmax) if vmax else float(m.max()) or 1.0
    heat = cv2.applyColorMap((np.clip(m / top, 0, 1) * 255).astype(np.uint8), cv2.COLORMAP_JET)
    out = cv2.addWeighted(img, 1 - weight, cv2.cvtColor(heat, cv2.COLOR_BGR2RGB), weight, 0)
    if mask is not None and mask.any():
        contours, _ = cv2.findContours(mask.cpu().numpy().astype(np.uint8), cv2.RETR_EXTERNAL,
                                       cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, contours, -1, (255, 255, 255), 1)
    return out


def _caption(width: int, result, vmax: float, threshold: float | None) -> np.ndarray:
    """A white strip with the label, score and threshold, and the heatmap's colour bar."""
    strip = np.full((34, width, 3), 255, np.uint8)
    colour = {"anomalous": (200, 30, 30), "uncertain": (200, 120, 0)}.get(result.label,
                                                                         (20, 120, 20))
    thr = f" / threshold {threshold:.4g}" if threshold is not None else ""
    cv2.putText(strip, f"{result.label}: score {result.score:.4g}{thr}", (4, 13),
                cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA)
    ramp = np.linspace(0, 255, max(1, width - 8)).astype(np.uint8)[None].repeat(8, 0)
    bar = cv2.cvtColor(cv2.applyColorMap(ramp, cv2.COLORMAP_JET), cv2.COLOR_BGR2RGB)
    strip[18:26, 4:4 + bar.shape[1]] = bar
    cv2.putText(strip, f"0 .. {vmax:.3g}", (4, 33), cv2.FONT_HERSHEY_SIMPLEX, 0.3, (0, 0, 0),
                1, cv2.LINE_AA)
    return strip


def save_overlay(path: str | Path, image: Tensor, result, truth: Tensor | None = None,
                 threshold: float | None = None) -> None:
    """Query | anomaly-free render | heatmap overlay (the predicted mask outlined in white,
    ``truth [H, W]``, when given, in green), side by side, with a caption (label, score,
    threshold, colour bar), as a PNG."""
    vmax = 2 * result.score if result.label == "normal" else float(result.anomaly_map.max())
    over = heatmap_overlay(image, result.anomaly_map, result.mask, vmax=vmax)
    if truth is not None and truth.any():
        contours, _ = cv2.findContours(truth.cpu().numpy().astype(np.uint8), cv2.RETR_EXTERNAL,
                                       cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(over, contours, -1, (0, 255, 0), 1)
    h, w = over.shape[:2]
    panels = [to_uint8(image)]
    if result.render is not None:
        r = to_uint8(result.render)
        panels.append(cv2.resize(r, (w, h), interpolation=cv2.INTER_LINEAR))
    panels.append(over)
    row = np.concatenate(panels, 1)
    row = np.concatenate([row, _caption(row.shape[1], result, vmax or 1.0, threshold)], 0)
    write_png(Path(path).with_suffix(".png"), row)
