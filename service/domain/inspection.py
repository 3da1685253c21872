"""One inspection: decode the image, take the model's detector, detect (under the model's
lock when detections on one model are serialised) and shape the answer: score, label,
thresholds, pose, mask and anomaly map as PNG bytes at the input's resolution, and the
time of each stage. Runs in a worker thread; raises domain errors only."""

from __future__ import annotations

import math
import time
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
    reason: Optional[str]
    pose_agreement: Optional[float]
    pose_residual: Optional[float]  # photometric loss at the refined pose (working size)
    pose_margin: Optional[float]  # core.pose.PoseDiagnostics.basin_margin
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
    background: str = "white"  # how the part was isolated (core.io.foreground's rules)
    exposure: Optional[dict] = None  # {gain [3], offset [3], pixels}
    mask: Optional[np.ndarray] = None  # [h, w] bool at the decoded size (want_arrays)
    anomaly_map: Optional[np.ndarray] = None  # [h, w] float32 at the decoded size


DECODE_FACTOR = 4  # images are decoded at most this many times the model's working size


def _at_size(gray: np.ndarray, width: int, height: int, interp: int) -> np.ndarray:
    if gray.shape == (height, width):
        return gray
    return cv2.resize(gray, (width, height), interpolation=interp)


def encode_png(gray: np.ndarray) -> bytes:
    """An ``[H, W]`` uint8 array as PNG bytes."""
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(gray))
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 array
        raise RuntimeError("could not encode a PNG")
    return buf.tobytes()


def inspect(entry: ModelEntry, registry: ModelRegistry, data: bytes, name: str,
            size: tuple[int, int], settings: Settings, *, want_map: bool, want_mask: bool,
            waited: float, want_arrays: bool = False) -> Inspection:
    """Inspect the image ``data`` (already checked: a complete PNG/JPEG within the limits,
    ``size = (width, height)`` from its header) with ``entry``'s detector; ``waited`` is the
    time the request queued for a slot. ``want_arrays``: also the raw map and mask at the
    decoded size (at most :data:`DECODE_FACTOR` times the working size).

    Memory stays bounded whatever the image's size: it is shrunk to at most
    :data:`DECODE_FACTOR` times the model's working size while still 8-bit, detection runs
    on that, and the map and mask are brought back to the input's size as 8-bit PNGs."""
    t_load = time.perf_counter()
    det = registry.detector(entry)
    t0 = time.perf_counter()
    image = decode(data, name, max_side=DECODE_FACTOR * max(det.working_size))
    t_decode = time.perf_counter() - t0
    t1 = time.perf_counter()
    with entry.gate.shared():
        t_locked = time.perf_counter()
        try:
            result = det.detect(image)
        except ValueError as exc:
            raise BadInput(f"{name}: {exc}", kind="invalid-image") from exc
        image_threshold, pixel_threshold = effective_thresholds(det)
    t2 = time.perf_counter()
    w, h = size
    amap = result.anomaly_map.cpu().numpy().astype(np.float32)  # at the decoded size
    mask = result.mask.cpu().numpy().astype(np.uint8) * 255
    finite = amap[np.isfinite(amap)]
    vmax = float(finite.max()) if finite.size else 0.0
    map_png = None
    if want_map:
        scaled = np.nan_to_num(amap / vmax if vmax > 0 else np.zeros_like(amap), nan=0.0)
        map8 = (np.clip(scaled, 0, 1) * 255 + 0.5).astype(np.uint8)
        map_png = encode_png(_at_size(map8, w, h, cv2.INTER_LINEAR))
    anomalous_fraction = float(mask.mean() / 255) if mask.size else 0.0
    mask_png = encode_png(_at_size(mask, w, h, cv2.INTER_NEAREST)) if want_mask else None
    t3 = time.perf_counter()

    timings = {k: float(v) for k, v in result.timings.items() if math.isfinite(v)}
    timings["detect"] = timings.pop("total")
    timings["decode"] = timings.get("decode", 0.0) + t_decode
    timings["load"] = t0 - t_load
    timings["wait"] = waited + (t_locked - t1)
    timings["encode"] = t3 - t2
    timings["total"] = waited + (t3 - t_load)
    c2w = result.cam_to_world.double()
    return Inspection(
        model_id=entry.id, product=entry.product, version=entry.version,
        score=float(result.score), normalized_score=json_number(result.normalized_score),
        label=str(result.label), reason=result.reason,
        pose_agreement=json_number(result.pose_agreement),
        pose_residual=json_number(result.pose.loss),
        pose_margin=json_number(result.pose.diagnostics.basin_margin),
        image_threshold=json_number(image_threshold),
        pixel_threshold=json_number(pixel_threshold), width=w, height=h,
        cam_to_world=c2w.tolist(),
        quaternion_wxyz=[float(x) for x in torch.as_tensor(result.quaternion_wxyz)],
        translation=[float(x) for x in torch.as_tensor(result.translation)],
        anomalous_fraction=anomalous_fraction, anomaly_map_max=vmax,
        mask_png=mask_png, anomaly_map_png=map_png,
        timings={k: round(v, 6) for k, v in timings.items()},
        background=result.background,
        exposure=result.exposure.to_dict() if result.exposure is not None else None,
        mask=mask > 0 if want_arrays else None, anomaly_map=amap if want_arrays else None)
