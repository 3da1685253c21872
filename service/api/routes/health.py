"""Liveness and readiness (KServe Open Inference Protocol paths), and Prometheus metrics."""

from __future__ import annotations

import math

from fastapi import APIRouter, Query, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from ..deps import MetricsDep, RegistryDep, SettingsDep
from ..errors import Problem, responses
from ..schemas import Health

router = APIRouter()


@router.get("/v2/health/live", response_model=Health, tags=["health"],
            summary="Liveness: the process answers")
async def live() -> Health:
    return Health(status="live")


@router.get("/v2/health/ready", response_model=Health, tags=["health"],
            summary="Readiness: the model store is loaded (and, with load=true, a detection "
                    "would be served in time)",
            description="200 once the model store has been read (and, with "
                        "`SPLATPOSE_PRELOAD`, every model's detector loaded); 503 before. "
                        "With `load=true` also 503 while a detection arriving now would "
                        "wait longer than `SPLATPOSE_DETECT_WAIT_S` for a slot (point a load "
                        "balancer's check there); `Retry-After` gives the expected wait.",
            responses=responses(422, 503))
async def ready(request: Request, registry: RegistryDep, settings: SettingsDep,
                load: bool = Query(False, description="also report overload")) -> Health:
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
    return Health(status="ready", models=registry.count())


@router.get("/metrics", tags=["health"], summary="Prometheus metrics",
            description="Requests and latency per route, detection stage durations, "
                        "training jobs by status, models in the store and in memory, build "
                        "info (text exposition format).",
            response_class=Response,
            responses={200: {"description": "Prometheus text exposition format",
                             "content": {"text/plain": {"schema": {"type": "string"}}}}})
async def metrics(m: MetricsDep) -> Response:
    return Response(generate_latest(m.registry), media_type=CONTENT_TYPE_LATEST)
