"""Prometheus metrics (liveness and readiness: the Open Inference Protocol's paths,
:mod:`service.api.routes.oip`)."""

from __future__ import annotations

from fastapi import APIRouter, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from ..deps import MetricsDep

router = APIRouter()


@router.get("/metrics", tags=["health"], summary="Prometheus metrics",
            description="Requests and latency per route, detection stage durations, "
                        "training jobs by status, models in the store and in memory, build "
                        "info (text exposition format).",
            response_class=Response,
            responses={200: {"description": "Prometheus text exposition format",
                             "content": {"text/plain": {"schema": {"type": "string"}}}}})
def metrics(m: MetricsDep) -> Response:
    return Response(generate_latest(m.registry), media_type=CONTENT_TYPE_LATEST)
