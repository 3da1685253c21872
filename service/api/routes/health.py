"""Liveness and readiness (KServe Open Inference Protocol paths), and Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from ..deps import MetricsDep, RegistryDep
from ..errors import Problem, responses
from ..schemas import Health

router = APIRouter()


@router.get("/v2/health/live", response_model=Health, tags=["health"],
            summary="Liveness: the process answers")
async def live() -> Health:
    return Health(status="live")


@router.get("/v2/health/ready", response_model=Health, tags=["health"],
            summary="Readiness: the model store is loaded",
            description="200 once the model store has been read (and, with "
                        "`SPLATPOSE_PRELOAD`, every model's detector loaded); 503 before.",
            responses=responses(503))
async def ready(request: Request, registry: RegistryDep) -> Health:
    if not request.app.state.ready.is_set():
        raise Problem(503, "the model store is still loading", kind="not-ready",
                      headers={"Retry-After": "1"})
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
