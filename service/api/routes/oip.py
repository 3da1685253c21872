"""The Open Inference Protocol (KServe v2) beside the native API, so that KServe / Triton
clients and gateways work unchanged.

* ``GET /v2``, ``/v2/health/live``, ``/v2/health/ready``: server metadata and health
  (``{"live": true}``, ``{"ready": true, ...}``; not ready: 503);
* ``GET /v2/models/{name}[/versions/{v}]``: model metadata; ``.../ready``: model ready;
* ``POST /v2/models/{name}[/versions/{v}]/infer``: one image as the ``BYTES`` input
  ``image`` (shape ``[1]``): base64 in JSON, or raw bytes with the binary tensor extension
  (``Inference-Header-Content-Length``, as ``tritonclient`` sends it). Outputs, all by
  default or those asked for: ``score``, ``normalized_score`` (-1 when uncalibrated),
  ``label`` and ``reason`` (BYTES), ``pose_agreement``, ``cam_to_world`` ``[4, 4]``,
  ``mask`` ``[h, w]`` UINT8 (1 anomalous) and ``anomaly_map`` ``[h, w]`` FP32 at the
  detection's resolution (the input's, or at most 4x the model's view size for larger
  inputs); an output with ``"parameters": {"binary_data": true}`` (or every output with
  the request's ``binary_data_output``) comes back in the binary section.

``{name}`` is a model id or a product name (its newest model); ``{v}`` a version of that
product. Errors are ``{"error": "<message>"}`` with the native status codes.
"""

from __future__ import annotations

import base64
import binascii
import json
import math
import struct
from typing import Optional

import numpy as np
from fastapi import APIRouter, Query, Request, Response
from pydantic import ValidationError

from core import __version__

from ...domain.errors import NotFound
from ...domain.images import check_image
from ...domain.registry import ModelEntry, ModelRegistry
from ..auth import DETECT
from ..deps import MetricsDep, RegistryDep, SettingsDep
from ..errors import Problem, oip_responses
from ..schemas import (
    InferenceRequest,
    InferenceResponse,
    Live,
    ModelMetadata,
    ModelReady,
    Ready,
    ServerMetadata,
    TensorMetadata,
)
from .detect import run_inspection

router = APIRouter(tags=["inference protocol"])
models_router = APIRouter(tags=["inference protocol"], dependencies=[DETECT],
                          responses=oip_responses(401, 403))
HEADER_LENGTH = "inference-header-content-length"
EXTENSIONS = ["binary_tensor_data"]
INPUTS = [TensorMetadata(name="image", datatype="BYTES", shape=[1])]
OUTPUTS = [TensorMetadata(name="score", datatype="FP32", shape=[1]),
           TensorMetadata(name="normalized_score", datatype="FP32", shape=[1]),
           TensorMetadata(name="label", datatype="BYTES", shape=[1]),
           TensorMetadata(name="reason", datatype="BYTES", shape=[1]),
           TensorMetadata(name="pose_agreement", datatype="FP32", shape=[1]),
           TensorMetadata(name="cam_to_world", datatype="FP32", shape=[4, 4]),
           TensorMetadata(name="mask", datatype="UINT8", shape=[-1, -1]),
           TensorMetadata(name="anomaly_map", datatype="FP32", shape=[-1, -1])]
OUTPUT_NAMES = [o.name for o in OUTPUTS]


# --- health and metadata --------------------------------------------------------------------
@router.get("/v2", response_model=ServerMetadata, summary="Server metadata")
async def server_metadata() -> ServerMetadata:
    return ServerMetadata(name="splatpose", version=__version__, extensions=EXTENSIONS)


@router.get("/v2/health/live", response_model=Live, summary="Liveness: the process answers")
async def live() -> Live:
    return Live(live=True)


@router.get("/v2/health/ready", response_model=Ready,
            summary="Readiness: this replica can serve (and, with load=true, a detection "
                    "would be served in time)",
            description="200 once the model store has been read (and, with "
                        "`SPLATPOSE_PRELOAD`, the detectors loaded up to "
                        "`SPLATPOSE_MAX_LOADED_MODELS`); 503 before. With `load=true` also "
                        "503 while a detection arriving now would wait longer than "
                        "`SPLATPOSE_DETECT_WAIT_S` for a slot (point a load balancer's check "
                        "there); `Retry-After` gives the expected wait. The answer lists the "
                        "models in memory on this replica.",
            responses=oip_responses(422, 503))
async def ready(request: Request, registry: RegistryDep, settings: SettingsDep,
                load: bool = Query(False, description="also report overload")) -> Ready:
    if not request.app.state.ready.is_set():
        raise Problem(503, "the model store is still loading", kind="not-ready",
                      headers={"Retry-After": "1"})
    if load:
        wait = request.app.state.detect_load.expected_wait()
        if wait > settings.detect_wait_s:
            raise Problem(503, f"overloaded: a detection arriving now would wait about "
                               f"{wait:.0f} s for a slot (the budget is "
                               f"{settings.detect_wait_s:g} s)", kind="overloaded",
                          headers={"Retry-After": str(max(1, math.ceil(wait)))})
    return Ready(ready=True, models=registry.count(), loaded_models=registry.loaded_ids())


def _entry(registry: ModelRegistry, name: str, version: Optional[str]) -> ModelEntry:
    entry = registry.resolve(name)
    if version is None:
        return entry
    for e in registry.list(product=entry.product):
        if str(e.version) == version:
            return registry.get(e.id)
    raise NotFound(f"model {name!r} has no version {version!r}", kind="model-not-found")


def _metadata(registry: ModelRegistry, name: str, version: Optional[str]) -> ModelMetadata:
    entry = _entry(registry, name, version)
    versions = [str(e.version) for e in registry.list(product=entry.product)]
    return ModelMetadata(name=name, versions=versions, platform="splatpose_gaussian_splat",
                         inputs=INPUTS, outputs=OUTPUTS)


@models_router.get("/v2/models/{name}", response_model=ModelMetadata,
                   summary="Model metadata", responses=oip_responses(404))
async def model_metadata(name: str, registry: RegistryDep) -> ModelMetadata:
    return _metadata(registry, name, None)


@models_router.get("/v2/models/{name}/versions/{version}", response_model=ModelMetadata,
                   summary="Model metadata of one version", responses=oip_responses(404))
async def model_version_metadata(name: str, version: str, registry: RegistryDep) -> ModelMetadata:
    return _metadata(registry, name, version)


def _ready(registry: ModelRegistry, name: str, version: Optional[str]) -> ModelReady:
    entry = _entry(registry, name, version)
    ok = not entry.error and not (entry.load_error and entry.detector is None)
    if not ok:
        raise Problem(503, f"model {name!r} cannot serve: {entry.error or entry.load_error}",
                      kind="model-unusable")
    return ModelReady(name=name, ready=True)


@models_router.get("/v2/models/{name}/ready", response_model=ModelReady,
                   summary="Model ready: it can serve (loaded on first use)",
                   responses=oip_responses(404, 503))
async def model_ready(name: str, registry: RegistryDep) -> ModelReady:
    return _ready(registry, name, None)


@models_router.get("/v2/models/{name}/versions/{version}/ready", response_model=ModelReady,
                   summary="Model ready, one version", responses=oip_responses(404, 503))
async def model_version_ready(name: str, version: str, registry: RegistryDep) -> ModelReady:
    return _ready(registry, name, version)


# --- inference ------------------------------------------------------------------------------
_INFER_BODY = {"required": True,
               "description": "an inference request; the `image` input's data is one base64 "
                              "string, or (binary tensor extension) the raw image after the "
                              "JSON header, with `Inference-Header-Content-Length`",
               "content": {"application/json": {"schema": {
                   "$ref": "#/components/schemas/InferenceRequest"}}}}


def _bad(detail: str) -> Problem:
    return Problem(400, detail, kind="invalid-inference-request")


def _parse(body: bytes, header_length: Optional[str]) -> tuple[InferenceRequest, bytes]:
    """The request header and the binary section after it (empty without the extension)."""
    if header_length is not None:
        try:
            n = int(header_length)
        except ValueError:
            raise _bad(f"{HEADER_LENGTH} must be an integer, got {header_length!r}") from None
        if not 0 <= n <= len(body):
            raise _bad(f"{HEADER_LENGTH} {n} does not fit a body of {len(body)} bytes")
        head, binary = body[:n], body[n:]
    else:
        head, binary = body, b""
    try:
        doc = json.loads(head)
    except (ValueError, UnicodeDecodeError) as exc:
        raise _bad(f"the inference request is not valid JSON: {exc}") from None
    try:
        return InferenceRequest.model_validate(doc), binary
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ())) or "request"
        raise _bad(f"invalid inference request at {where}: {first.get('msg')}") from None


def _image_bytes(req: InferenceRequest, binary: bytes) -> bytes:
    if len(req.inputs) != 1 or req.inputs[0].name != "image":
        raise _bad(f"expected one input named 'image', got "
                   f"{[i.name for i in req.inputs] or 'none'}")
    inp = req.inputs[0]
    if inp.datatype != "BYTES":
        raise _bad(f"input 'image' must be BYTES, got {inp.datatype}")
    if int(np.prod(inp.shape or [0])) != 1:
        raise _bad(f"input 'image' holds one image: shape [1], got {inp.shape}")
    size = (inp.parameters or {}).get("binary_data_size")
    if size is not None:
        if not isinstance(size, int) or size != len(binary):
            raise _bad(f"binary_data_size {size!r} does not match the {len(binary)} bytes "
                       f"after the header")
        if len(binary) < 4:
            raise _bad("the binary BYTES element has no 4-byte length prefix")
        (n,) = struct.unpack("<I", binary[:4])
        if n != len(binary) - 4:
            raise _bad(f"the BYTES element says {n} bytes but {len(binary) - 4} follow")
        return binary[4:]
    if binary:
        raise _bad("binary data sent, but input 'image' has no binary_data_size")
    if not isinstance(inp.data, list) or len(inp.data) != 1 or not isinstance(inp.data[0], str):
        raise _bad("input 'image' needs data: one base64 string (or the binary extension)")
    try:
        return base64.b64decode(inp.data[0], validate=True)
    except (binascii.Error, ValueError):
        raise _bad("input 'image' data is not base64") from None


def _wanted(req: InferenceRequest) -> list[tuple[str, bool]]:
    all_binary = bool((req.parameters or {}).get("binary_data_output", False))
    if not req.outputs:
        return [(n, all_binary) for n in OUTPUT_NAMES]
    out = []
    for o in req.outputs:
        if o.name not in OUTPUT_NAMES:
            raise _bad(f"unknown output {o.name!r}; the outputs are {', '.join(OUTPUT_NAMES)}")
        out.append((o.name, bool((o.parameters or {}).get("binary_data", all_binary))))
    return out


@models_router.post("/v2/models/{name}/infer", response_model=InferenceResponse,
                    summary="Inference (Open Inference Protocol)",
                    openapi_extra={"requestBody": _INFER_BODY},
                    responses=oip_responses(400, 404, 409, 413, 415, 422, 503))
async def infer(name: str, request: Request, settings: SettingsDep, registry: RegistryDep,
                metrics: MetricsDep) -> Response:
    return await _infer(name, None, request, settings, registry, metrics)


@models_router.post("/v2/models/{name}/versions/{version}/infer",
                    response_model=InferenceResponse, summary="Inference, one version",
                    openapi_extra={"requestBody": _INFER_BODY},
                    responses=oip_responses(400, 404, 409, 413, 415, 422, 503))
async def infer_version(name: str, version: str, request: Request, settings: SettingsDep,
                        registry: RegistryDep, metrics: MetricsDep) -> Response:
    return await _infer(name, version, request, settings, registry, metrics)


async def _infer(name: str, version: Optional[str], request: Request, settings, registry,
                 metrics) -> Response:
    req, binary = _parse(await request.body(), request.headers.get(HEADER_LENGTH))
    data = _image_bytes(req, binary)
    wanted = _wanted(req)
    entry = _entry(registry, name, version)
    _, width, height = check_image(data, "image", min_side=settings.min_image_side,
                                   max_pixels=settings.max_image_pixels)
    out = await run_inspection(request, entry, data, "image", (width, height), settings,
                               registry, metrics, want_map=False, want_mask=False,
                               want_arrays=True)
    tensors = {
        "score": ("FP32", np.array([out.score], np.float32)),
        "normalized_score": ("FP32", np.array(
            [-1.0 if out.normalized_score is None else out.normalized_score], np.float32)),
        "label": ("BYTES", [out.label]),
        "reason": ("BYTES", [out.reason or ""]),
        "pose_agreement": ("FP32", np.array(
            [-1.0 if out.pose_agreement is None else out.pose_agreement], np.float32)),
        "cam_to_world": ("FP32", np.asarray(out.cam_to_world, np.float32)),
        "mask": ("UINT8", out.mask.astype(np.uint8)),
        "anomaly_map": ("FP32", np.nan_to_num(out.anomaly_map.astype(np.float32))),
    }
    outputs, chunks = [], []
    for tname, as_binary in wanted:
        dtype, value = tensors[tname]
        shape = [len(value)] if dtype == "BYTES" else list(value.shape)
        if as_binary:
            raw = (b"".join(struct.pack("<I", len(v.encode())) + v.encode() for v in value)
                   if dtype == "BYTES" else np.ascontiguousarray(value).tobytes())
            chunks.append(raw)
            outputs.append({"name": tname, "shape": shape, "datatype": dtype,
                            "parameters": {"binary_data_size": len(raw)}})
        else:
            flat = list(value) if dtype == "BYTES" else value.reshape(-1).tolist()
            outputs.append({"name": tname, "shape": shape, "datatype": dtype, "data": flat})
    doc = {"model_name": name, "model_version": str(entry.version), "outputs": outputs}
    if req.id is not None:
        doc["id"] = req.id
    head = json.dumps(doc, separators=(",", ":")).encode()
    headers = {"Server-Timing": ", ".join(f"{k};dur={v * 1000:.1f}"
                                          for k, v in out.timings.items())}
    if not chunks:
        return Response(head, media_type="application/json", headers=headers)
    headers["Inference-Header-Content-Length"] = str(len(head))
    return Response(head + b"".join(chunks), media_type="application/octet-stream",
                    headers=headers)
