"""Inspection: one image in, score, label, pose, mask and anomaly map out.

Detections run off the event loop (``asyncio.to_thread``), at most
``detect_concurrency`` at once (a semaphore; a request that waits longer than
``detect_wait_s`` for a slot gets a 503 with ``Retry-After``). With
``serialize_per_model`` (the default) detections on one model also take that model's lock,
so a detector never runs two queries at once and a threshold change never lands in the
middle of one; detections on different models run side by side.
"""

from __future__ import annotations

import asyncio
import math
import time
from contextlib import nullcontext
from typing import Optional

import cv2
import numpy as np
from fastapi import APIRouter, Query, Request, Response
from starlette.datastructures import UploadFile

from ...errors import Problem, bad_input, responses, unsupported
from ...images import check_image, decode, png_base64
from ...registry import ModelEntry, ModelRegistry, _num, effective_thresholds
from ...schemas import Detection, Pose
from ...settings import Settings
from ..deps import MetricsDep, RegistryDep, SettingsDep, check_fields, media_type, parse_bool, \
    read_form, text_field

router = APIRouter(tags=["detect"])
IMAGE_TYPES = ("image/png", "image/jpeg", "application/octet-stream")


def _body(with_model: bool) -> dict:
    props = {"image": {"type": "string", "format": "binary",
                       "description": "the image to inspect, PNG or JPEG, any size"},
             "include_map": {"type": "boolean", "default": True},
             "include_mask": {"type": "boolean", "default": True}}
    required = ["image"]
    if with_model:
        props["model"] = {"type": "string",
                          "description": "a model id, or a product name (its newest model); "
                                         "may also be sent as the `model` query parameter"}
    return {"required": True,
            "description": "multipart with an `image` file part, or the raw image bytes "
                           "with Content-Type image/png or image/jpeg",
            "content": {"multipart/form-data": {"schema": {"type": "object",
                                                           "properties": props,
                                                           "required": required}},
                        "image/png": {"schema": {"type": "string", "format": "binary"}},
                        "image/jpeg": {"schema": {"type": "string", "format": "binary"}}}}


_DESCRIPTION = ("Estimates the pose of the image against the model (coarse search, then "
                "refinement), renders the model there, compares features and thresholds the "
                "result. Answers the raw and normalised score, the label, the pose, the mask "
                "and the anomaly map as base64 PNGs at the input's resolution, and the time "
                "per stage (also in the `Server-Timing` header, in milliseconds). "
                "`include_map=false` / `include_mask=false` leave those out.")
_RESPONSES = {**responses(400, 404, 409, 413, 415, 422, 501, 503),
              200: {"description": "Detection result",
                    "headers": {"Server-Timing": {"description": "stage durations (ms)",
                                                  "schema": {"type": "string"}}}}}


@router.post("/models/{model_id}/detect", response_model=Detection,
             summary="Inspect one image with a model", description=_DESCRIPTION,
             openapi_extra={"requestBody": _body(False)}, responses=_RESPONSES)
async def detect_with_model(
        model_id: str, request: Request, response: Response, settings: SettingsDep,
        registry: RegistryDep, metrics: MetricsDep,
        include_map: Optional[bool] = Query(None, description="include the anomaly map "
                                                               "(default true)"),
        include_mask: Optional[bool] = Query(None, description="include the mask "
                                                                "(default true)")) -> Detection:
    entry = registry.get(model_id)
    data, fields = await _read_image(request, settings, allow_model=False)
    return await _detect(request, response, entry, data, fields, settings, registry, metrics,
                         include_map, include_mask)


@router.post("/detect", response_model=Detection,
             summary="Inspect one image; the model or product is a field",
             description=_DESCRIPTION + " The model is the `model` form field or query "
                                        "parameter: a model id or a product name (its newest "
                                        "model).",
             openapi_extra={"requestBody": _body(True)}, responses=_RESPONSES)
async def detect(
        request: Request, response: Response, settings: SettingsDep, registry: RegistryDep,
        metrics: MetricsDep,
        model: Optional[str] = Query(None, description="model id or product name"),
        include_map: Optional[bool] = Query(None, description="include the anomaly map "
                                                               "(default true)"),
        include_mask: Optional[bool] = Query(None, description="include the mask "
                                                                "(default true)")) -> Detection:
    data, fields = await _read_image(request, settings, allow_model=True)
    ref = fields.get("model") or model
    if not ref:
        raise bad_input("say which model: a 'model' field or query parameter with a model "
                        "id or a product name")
    entry = registry.resolve(ref)
    return await _detect(request, response, entry, data, fields, settings, registry, metrics,
                         include_map, include_mask)


async def _read_image(request: Request, settings: Settings, allow_model: bool
                      ) -> tuple[bytes, dict]:
    mt = media_type(request)
    if mt == "multipart/form-data":
        form = await read_form(request, max_files=1, max_fields=8)
        try:
            allowed = {"image", "include_map", "include_mask"} | ({"model"} if allow_model
                                                                   else set())
            check_fields(form, allowed)
            parts = form.getlist("image")
            if len(parts) != 1 or not isinstance(parts[0], UploadFile):
                raise bad_input("send exactly one image, as a file part named 'image'",
                                kind="invalid-image")
            data = await parts[0].read()
            name = parts[0].filename or "image"
            fields = {k: text_field(form, k) for k in allowed - {"image"}}
        finally:
            await form.close()
    elif mt in IMAGE_TYPES:
        data, name, fields = await request.body(), "image", {}
    else:
        raise unsupported(f"expected multipart/form-data or image/png or image/jpeg, got "
                          f"{mt or 'no content type'}")
    if not data:
        raise bad_input("the image is empty", kind="invalid-image")
    check_image(data, name, min_side=settings.min_image_side,
                max_pixels=settings.max_image_pixels)
    fields["_name"] = name
    return data, fields


async def _detect(request: Request, response: Response, entry: ModelEntry, data: bytes,
                  fields: dict, settings: Settings, registry: ModelRegistry, metrics,
                  include_map: Optional[bool], include_mask: Optional[bool]) -> Detection:
    want_map = include_map if include_map is not None else \
        parse_bool("include_map", fields.get("include_map"), True)
    want_mask = include_mask if include_mask is not None else \
        parse_bool("include_mask", fields.get("include_mask"), True)
    slots: asyncio.Semaphore = request.app.state.detect_slots
    start = time.perf_counter()
    try:
        await asyncio.wait_for(slots.acquire(), timeout=settings.detect_wait_s)
    except (asyncio.TimeoutError, TimeoutError):
        raise Problem(503, f"all {settings.detect_concurrency} detection slots stayed busy "
                           f"for {settings.detect_wait_s:g} s; try again", kind="busy",
                      headers={"Retry-After": "2"}) from None
    loop = asyncio.get_running_loop()

    def work():
        try:
            return _run(entry, registry, data, fields["_name"], settings, want_map, want_mask,
                        time.perf_counter() - start)
        finally:  # released when the work ends, even if the client has gone
            loop.call_soon_threadsafe(slots.release)

    out, timings = await asyncio.to_thread(work)
    for stage, seconds in timings.items():
        metrics.stages.labels(stage).observe(seconds)
    metrics.detections.labels(out["label"]).inc()
    response.headers["Server-Timing"] = ", ".join(
        f"{k};dur={v * 1000:.1f}" for k, v in timings.items())
    return Detection(**out, timings=timings,
                     request_id=getattr(request.state, "request_id", None))


def _run(entry: ModelEntry, registry: ModelRegistry, data: bytes, name: str,
         settings: Settings, want_map: bool, want_mask: bool, waited: float):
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
            raise bad_input(f"{name}: {exc}", kind="invalid-image") from exc
        image_threshold, pixel_threshold = effective_thresholds(det)
    t2 = time.perf_counter()
    h, w = int(image.shape[1]), int(image.shape[2])
    amap = _as_hw(result.anomaly_map, h, w, cv2.INTER_LINEAR).astype(np.float32)
    mask = _as_hw(result.mask, h, w, cv2.INTER_NEAREST).astype(bool)
    finite = amap[np.isfinite(amap)]
    vmax = float(finite.max()) if finite.size else 0.0
    out = {
        "model_id": entry.id, "product": entry.product, "version": entry.version,
        "score": float(result.score), "normalized_score": _num(result.normalized_score),
        "label": str(result.label), "image_threshold": _num(image_threshold),
        "pixel_threshold": _num(pixel_threshold), "width": w, "height": h,
        "pose": _pose(result),
        "anomalous_fraction": float(mask.mean()) if mask.size else 0.0,
        "anomaly_map_max": vmax,
        "mask_png": png_base64(mask.astype(np.uint8) * 255) if want_mask else None,
        "anomaly_map_png": None,
    }
    if want_map:
        scaled = np.nan_to_num(amap / vmax if vmax > 0 else np.zeros_like(amap), nan=0.0)
        out["anomaly_map_png"] = png_base64((np.clip(scaled, 0, 1) * 255 + 0.5).astype(np.uint8))
    t3 = time.perf_counter()

    timings = {k: float(v) for k, v in (getattr(result, "timings", None) or {}).items()
               if isinstance(v, (int, float)) and math.isfinite(v)}
    if "total" in timings:
        timings["detect"] = timings.pop("total")
    timings["decode"] = timings.get("decode", 0.0) + t_decode
    timings["load"] = t1 - t0 - t_decode
    timings["wait"] = waited + (t_locked - t1)
    timings["encode"] = t3 - t2
    timings["total"] = waited + (t3 - t0)
    return out, {k: round(v, 6) for k, v in timings.items()}


def _as_hw(t, h: int, w: int, interp: int) -> np.ndarray:
    a = t.detach().cpu().numpy() if hasattr(t, "detach") else np.asarray(t)
    a = np.squeeze(a)
    if a.ndim != 2:
        raise Problem(500, f"detector returned a map of shape {a.shape}", kind="internal-error")
    if a.shape != (h, w):
        a = cv2.resize(a.astype(np.float32), (w, h), interpolation=interp)
    return a


def _pose(result) -> Pose:
    import torch

    c2w = torch.as_tensor(result.cam_to_world, dtype=torch.float64).reshape(4, 4)
    q = getattr(result, "quaternion_wxyz", None)
    if q is None:
        from core.se3 import rotation_to_quaternion

        q = rotation_to_quaternion(c2w[:3, :3])
    t = getattr(result, "translation", None)
    if t is None:
        t = c2w[:3, 3]
    return Pose(cam_to_world=c2w.tolist(),
                quaternion_wxyz=[float(x) for x in torch.as_tensor(q).reshape(4)],
                translation=[float(x) for x in torch.as_tensor(t).reshape(3)])
