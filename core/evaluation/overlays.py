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


def save_overlay(path: str | Path, image: Tensor, result) -> None:
    """Query | anomaly-free render | heatmap overlay, side by side, as a PNG."""
    over = heatmap_overlay(image, result.anomaly_map, result.mask,
                           vmax=2 * result.score if result.label == "normal" else None)
    h, w = over.shape[:2]
    panels = [to_uint8(image)]
    if result.render is not None:
        r = to_uint8(result.render)
        panels.append(cv2.resize(r, (w, h), interpolation=cv2.INTER_LINEAR))
    panels.append(over)
    path = Path(path).with_suffix(".png")
    write_png(path, np.concatenate(panels, 1))
