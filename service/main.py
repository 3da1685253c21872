"""The FastAPI app: ``create_app(settings)`` builds it; the lifespan loads the model store,
recovers the job records, starts the job monitor and, on shutdown, stops the workers.

Run it with ``splatpose serve`` (uvicorn) or ``uvicorn --factory service.main:create_app``.
"""

from __future__ import annotations

import asyncio
import logging
import threading
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from core import __version__

from .api import errors
from .api.middleware import RequestContextMiddleware
from .api.routes import detect, docs, health, jobs, models, oip
from .api.schemas import InferenceError, InferenceRequest, Problem
from .domain.jobs import JobManager, JobStore
from .domain.load import DetectionLoad
from .domain.registry import ModelRegistry
from .settings import Settings
from .telemetry import Metrics

log = logging.getLogger("splatpose.service")

DESCRIPTION = """\
Pose-agnostic 3D anomaly detection with Gaussian splatting (SplatPose) as an inspection
service.

1. `POST /models` with posed defect-free views of a product: a training job starts in a
   worker process (`202`, poll the `Location`).
2. `GET /jobs/{id}` until `succeeded`; the model is then at `/models/{model_id}`.
3. `POST /models/{id}/detect` (or `POST /detect` with `model`) with one image in any pose:
   score, label, estimated pose, anomaly mask and map.

Errors are RFC 9457 problem documents (`application/problem+json`); every response has an
`X-Request-ID` (the caller's, when it sends one).
"""

TAGS = [
    {"name": "models", "description": "Product models: create by training, list, tune, "
                                      "delete, download the Gaussian cloud."},
    {"name": "jobs", "description": "Training jobs: status, progress, cancellation."},
    {"name": "detect", "description": "Inspect an image."},
    {"name": "inference protocol", "description": "The Open Inference Protocol (KServe v2): "
                                                  "health, model metadata, inference."},
    {"name": "health", "description": "Prometheus metrics."},
]


def body_limit(settings: Settings):
    def limit(method: str, path: str) -> int:
        if method == "POST" and path.rstrip("/") == "/models":
            return settings.max_upload_bytes
        if method == "POST" and path.rstrip("/").endswith("/detect"):
            return settings.max_image_bytes
        if method == "POST" and path.rstrip("/").endswith("/infer"):  # base64 in JSON
            return settings.max_image_bytes * 4 // 3 + 65536
        return 1024 * 1024

    return limit


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    metrics = Metrics()
    registry = ModelRegistry(settings.model_dir, settings.device, settings.serialize_per_model,
                             settings.max_loaded_models, settings.max_loaded_mb)
    store = JobStore(settings.job_dir)
    ready = threading.Event()

    def on_model(model_id: str) -> None:
        entry = registry.add(model_id)
        if settings.preload:
            threading.Thread(target=registry.preload, args=(entry,), daemon=True,
                             name=f"splatpose-load-{model_id}").start()

    if settings.job_engine == "celery":
        from .domain.celery_jobs import CeleryJobManager

        manager = CeleryJobManager(settings, store, registry.next_version)
    else:
        manager = JobManager(settings, store, on_model, registry.next_version)
    metrics.watch(manager.counts, registry.count, registry.loaded_count)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        app.state.detect_slots = asyncio.Semaphore(settings.detect_concurrency)
        app.state.detect_load = DetectionLoad(settings.detect_concurrency)
        app.state.staging_slots = asyncio.Semaphore(2)
        n = await asyncio.to_thread(registry.scan)
        await asyncio.to_thread(manager.start)
        n -= await asyncio.to_thread(reconcile, registry, manager, settings)
        log.info("model store %s: %d models; job store %s", settings.model_dir, n,
                 settings.job_dir)
        if settings.preload:
            def preload():
                try:
                    registry.preload()
                finally:
                    ready.set()

            threading.Thread(target=preload, daemon=True, name="splatpose-preload").start()
        else:
            ready.set()
        stop_refresh = threading.Event()
        threading.Thread(target=_refresh_loop, args=(registry, settings.store_poll_s,
                                                     stop_refresh),
                         daemon=True, name="splatpose-store-refresh").start()
        try:
            yield
        finally:
            stop_refresh.set()
            await asyncio.to_thread(manager.stop)
            ready.clear()

    app = FastAPI(title="SplatPose inspection service", version=__version__,
                  description=DESCRIPTION, openapi_tags=TAGS, lifespan=lifespan,
                  docs_url=None, redoc_url=None)
    app.state.settings = settings
    app.state.registry = registry
    app.state.jobs = manager
    app.state.metrics = metrics
    app.state.ready = ready
    errors.install(app)
    app.add_middleware(RequestContextMiddleware, metrics=metrics,
                       body_limit=body_limit(settings))
    for router in (models.router, jobs.router, detect.router, oip.router, oip.models_router,
                   health.router):
        app.include_router(router)
    docs.install(app)

    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version,
                                 description=app.description, routes=app.routes,
                                 tags=app.openapi_tags)
            components = schema.setdefault("components", {}).setdefault("schemas", {})
            for doc in (Problem, InferenceError, InferenceRequest):
                for name, sub in doc.model_json_schema(
                        ref_template="#/components/schemas/{model}").pop("$defs", {}).items():
                    components.setdefault(name, sub)
                components[doc.__name__] = doc.model_json_schema(
                    ref_template="#/components/schemas/{model}")
                components[doc.__name__].pop("$defs", None)
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi
    return app


def _refresh_loop(registry: ModelRegistry, every_s: float, stop: threading.Event) -> None:
    """Re-read the model store every ``every_s`` seconds (other replicas write to it)."""
    while not stop.wait(every_s):
        try:
            registry.refresh()
        except Exception:  # noqa: BLE001 - the loop must survive a store hiccup
            log.exception("model store refresh failed")


def reconcile(registry: ModelRegistry, manager: JobManager, settings: Settings) -> int:
    """The rule at start-up: a model directory whose metadata names a training job that
    did not succeed (a worker that outlived a crashed server, say) is moved to
    ``<job_dir>/quarantine/`` and never served; models without a job id (copied in from
    ``splatpose train``) and models of unknown jobs are kept. Returns how many moved."""
    moved = 0
    for entry in registry.list():
        job_id = entry.metadata.get("job_id")
        status = manager.status_of(job_id) if isinstance(job_id, str) else None
        if status is not None and status != "succeeded":
            registry.quarantine(entry.id, settings.job_dir / "quarantine",
                                f"its job {job_id} is {status}")
            moved += 1
    return moved
