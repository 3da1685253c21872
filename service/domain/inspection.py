"""One inspection: decode the image, take the model's detector, detect (under the model's
lock when detections on one model are serialised) and shape the answer: score, label,
thresholds, pose, mask and anomaly map as PNG bytes at the input's resolution, and the
time of each stage. Runs in a worker thread; raises domain errors only."""

from __future__ import annotations

import math
import time
from contextlib import nullcontext
from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np
import torch

from core.io.jsonio import json_number

from ..settings import Settings
from .errors import BadInput
from .images import decode
from .registry import ModelEntry, ModelRegistry, effective_thresholds


@dataclass
class Inspection:
    """The answer to one image (images as PNG bytes, ``None`` when not asked for)."""

    model_id: str
    product: str
    version: int
    score: float
    normalized_score: Optional[float]
    label: str
    image_threshold: Optional[float]
    pixel_threshold: Optional[float]
    width: int
    height: int
    cam_to_world: list[list[float]]  # [4, 4], OpenCV axes
    quaternion_wxyz: list[float]
    translation: list[float]
    anomalous_fraction: float
    anomaly_map_max: float
    mask_png: Optional[bytes]
    anomaly_map_png: Optional[bytes]
    timings: dict[str, float]  # seconds per stage


def encode_png(gray: np.ndarray) -> bytes:
    """An ``[H, W]`` uint8 array as PNG bytes."""
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(gray))
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 array
        raise RuntimeError("could not encode a PNG")
    return buf.tobytes()


def inspect(entry: ModelEntry, registry: ModelRegistry, data: bytes, name: str,
            settings: Settings, *, want_map: bool, want_mask: bool,
            waited: float) -> Inspection:
    """Inspect the image ``data`` (already checked: a complete PNG/JPEG within the limits)
    with ``entry``'s detector; ``waited`` is the time the request queued for a slot."""
    t0 = time.perf_counter()
    image = decode(data, name)
    t_decode = time.perf_counter() - t0
    det = registry.detector(entry)
    t1 = time.perf_counter()
    lock = entry.detect_lock if settings.serialize_per_model else nullcontext()
    with lock:
        t_locked = time.perf_counter()
        try:
            result = det.detect(image)
        except ValueError as exc:
            raise BadInput(f"{name}: {exc}", kind="invalid-image") from exc
        image_threshold, pixel_threshold = effective_thresholds(det)
    t2 = time.perf_counter()
    h, w = int(image.shape[1]), int(image.shape[2])
    amap = result.anomaly_map.cpu().numpy().astype(np.float32)
    mask = result.mask.cpu().numpy().astype(bool)
    finite = amap[np.isfinite(amap)]
    vmax = float(finite.max()) if finite.size else 0.0
    map_png = None
    if want_map:
        scaled = np.nan_to_num(amap / vmax if vmax > 0 else np.zeros_like(amap), nan=0.0)
        map_png = encode_png((np.clip(scaled, 0, 1) * 255 + 0.5).astype(np.uint8))
    mask_png = encode_png(mask.astype(np.uint8) * 255) if want_mask else None
    t3 = time.perf_counter()

    timings = {k: float(v) for k, v in result.timings.items() if math.isfinite(v)}
    timings["detect"] = timings.pop("total")
    timings["decode"] = timings.get("decode", 0.0) + t_decode
    timings["load"] = t1 - t0 - t_decode
    timings["wait"] = waited + (t_locked - t1)
    timings["encode"] = t3 - t2
    timings["total"] = waited + (t3 - t0)
    c2w = result.cam_to_world.double()
    return Inspection(
        model_id=entry.id, product=entry.product, version=entry.version,
        score=float(result.score), normalized_score=json_number(result.normalized_score),
        label=str(result.label), image_threshold=json_number(image_threshold),
        pixel_threshold=json_number(pixel_threshold), width=w, height=h,
        cam_to_world=c2w.tolist(),
        quaternion_wxyz=[float(x) for x in torch.as_tensor(result.quaternion_wxyz)],
        translation=[float(x) for x in torch.as_tensor(result.translation)],
        anomalous_fraction=float(mask.mean()) if mask.size else 0.0, anomaly_map_max=vmax,
        mask_png=mask_png, anomaly_map_png=map_png,
        timings={k: round(v, 6) for k, v in timings.items()})
