"""Inspection: one image in, score, label, pose, mask and anomaly map out.

Detections run off the event loop (``asyncio.to_thread``), at most
``detect_concurrency`` at once (a semaphore; a request that waits longer than
``detect_wait_s`` for a slot gets a 503 with ``Retry-After``: the expected wait from the
queue ahead and the recent time per detection). Detections share their model's gate, which
a threshold change takes alone, so a change never lands in the middle of one; with
``serialize_per_model`` a model runs one detection at a time.
"""

from __future__ import annotations

import asyncio
import base64
import math
import time
from typing import Optional

from fastapi import APIRouter, Query, Request, Response
from starlette.datastructures import UploadFile

from ...domain.errors import Busy
from ...domain.images import check_image
from ...domain.inspection import Inspection, inspect
from ...domain.load import DetectionLoad
from ...domain.registry import ModelEntry, ModelRegistry
from ...settings import Settings
from ..auth import DETECT
from ..deps import (
    MetricsDep,
    RegistryDep,
    SettingsDep,
    check_fields,
    media_type,
    parse_bool,
    read_form,
    text_field,
)
from ..errors import bad_input, responses, unsupported
from ..schemas import Detection, Pose

router = APIRouter(tags=["detect"], dependencies=[DETECT], responses=responses(401, 403))
IMAGE_TYPES = ("image/png", "image/jpeg", "application/octet-stream")


def _body(with_model: bool) -> dict:
    props = {"image": {"type": "string", "format": "binary",
                       "description": ("the image to inspect: PNG or JPEG, at least 16 px per "
                                      "side (`SPLATPOSE_MIN_IMAGE_SIDE`), at most "
                                      "`SPLATPOSE_MAX_IMAGE_PIXELS` pixels, with the aspect "
                                      "of the model's views")},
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
_RESPONSES = {**responses(400, 404, 409, 413, 415, 422, 503),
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
    data, fields = await read_image_request(request, settings, allow_model=False)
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
    data, fields = await read_image_request(request, settings, allow_model=True)
    ref = fields.get("model") or model
    if not ref:
        raise bad_input("say which model: a 'model' field or query parameter with a model "
                        "id or a product name")
    entry = registry.resolve(ref)
    return await _detect(request, response, entry, data, fields, settings, registry, metrics,
                         include_map, include_mask)


async def read_image_request(request: Request, settings: Settings, allow_model: bool
                             ) -> tuple[bytes, dict]:
    """The one image of a request (a multipart `image` part, or an image/png|jpeg body),
    checked; (bytes, the form's other fields + `_name`, `_size`)."""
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
    _, width, height = check_image(data, name, min_side=settings.min_image_side,
                                   max_pixels=settings.max_image_pixels)
    fields["_name"], fields["_size"] = name, (width, height)
    return data, fields


async def run_inspection(request: Request, entry: ModelEntry, data: bytes, name: str,
                         size: tuple[int, int], settings: Settings, registry: ModelRegistry,
                         metrics, *, want_map: bool, want_mask: bool,
                         want_arrays: bool = False) -> Inspection:
    """Inspect ``data`` in one of the ``detect_concurrency`` slots (``Busy`` after
    ``detect_wait_s``), off the event loop; records the stage metrics."""
    slots: asyncio.Semaphore = request.app.state.detect_slots
    load: DetectionLoad = request.app.state.detect_load
    start = time.perf_counter()
    load.queued()
    try:
        await asyncio.wait_for(slots.acquire(), timeout=settings.detect_wait_s)
    except (asyncio.TimeoutError, TimeoutError):
        load.gave_up()
        wait = max(1, math.ceil(load.expected_wait()))
        raise Busy(f"all {settings.detect_concurrency} detection slots stayed busy for "
                   f"{settings.detect_wait_s:g} s; a slot is expected in about {wait} s",
                   retry_after_s=wait) from None
    except BaseException:  # the client went away while waiting
        load.gave_up()
        raise
    load.started()
    loop = asyncio.get_running_loop()

    def work() -> Inspection:
        began, seconds = time.perf_counter(), None
        try:
            out = inspect(entry, registry, data, name, size, settings, want_map=want_map,
                          want_mask=want_mask, waited=began - start, want_arrays=want_arrays)
            seconds = time.perf_counter() - began
            return out
        finally:  # released when the work ends, even if the client has gone
            load.finished(seconds)
            loop.call_soon_threadsafe(slots.release)

    out = await asyncio.to_thread(work)
    for stage, seconds in out.timings.items():
        metrics.stages.labels(stage).observe(seconds)
    metrics.detections.labels(out.label).inc()
    return out


async def _detect(request: Request, response: Response, entry: ModelEntry, data: bytes,
                  fields: dict, settings: Settings, registry: ModelRegistry, metrics,
                  include_map: Optional[bool], include_mask: Optional[bool]) -> Detection:
    want_map = include_map if include_map is not None else \
        parse_bool("include_map", fields.get("include_map"), True)
    want_mask = include_mask if include_mask is not None else \
        parse_bool("include_mask", fields.get("include_mask"), True)
    out = await run_inspection(request, entry, data, fields["_name"], fields["_size"], settings,
                               registry, metrics, want_map=want_map, want_mask=want_mask)
    response.headers["Server-Timing"] = ", ".join(
        f"{k};dur={v * 1000:.1f}" for k, v in out.timings.items())
    return Detection(
        model_id=out.model_id, product=out.product, version=out.version, score=out.score,
        normalized_score=out.normalized_score, label=out.label, reason=out.reason,
        pose_agreement=out.pose_agreement, pose_residual=out.pose_residual,
        pose_margin=out.pose_margin,
        image_threshold=out.image_threshold, pixel_threshold=out.pixel_threshold,
        width=out.width, height=out.height,
        pose=Pose(cam_to_world=out.cam_to_world, quaternion_wxyz=out.quaternion_wxyz,
                  translation=out.translation),
        anomalous_fraction=out.anomalous_fraction, anomaly_map_max=out.anomaly_map_max,
        mask_png=_b64(out.mask_png), anomaly_map_png=_b64(out.anomaly_map_png),
        background=out.background, exposure=out.exposure, timings=out.timings,
        request_id=getattr(request.state, "request_id", None))


def _b64(png: bytes | None) -> str | None:
    return None if png is None else base64.b64encode(png).decode("ascii")
