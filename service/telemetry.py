"""Prometheus metrics (base units, ``_total`` / ``_seconds`` suffixes), one registry per
app so that several apps in one process (tests) do not collide."""

from __future__ import annotations

import platform
from collections.abc import Callable

from prometheus_client import CollectorRegistry, Counter, Histogram, Info
from prometheus_client.core import GaugeMetricFamily

LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)


class _StateCollector:
    """Gauges computed when scraped: jobs by status, models in the store and in memory."""

    def __init__(self, job_counts: Callable[[], dict], models: Callable[[], int],
                 loaded: Callable[[], int]):
        self.job_counts, self.models, self.loaded = job_counts, models, loaded

    def collect(self):
        jobs = GaugeMetricFamily("splatpose_training_jobs", "Training jobs by status",
                                 labels=["status"])
        for status, n in self.job_counts().items():
            jobs.add_metric([status], n)
        yield jobs
        yield GaugeMetricFamily("splatpose_models", "Product models in the store",
                                value=self.models())
        yield GaugeMetricFamily("splatpose_models_loaded",
                                "Product models whose detector is in memory",
                                value=self.loaded())


class Metrics:
    def __init__(self):
        self.registry = CollectorRegistry(auto_describe=True)
        self.requests = Counter("splatpose_http_requests_total", "HTTP requests answered",
                                ["method", "route", "status"], registry=self.registry)
        self.latency = Histogram("splatpose_http_request_duration_seconds",
                                 "Time to answer an HTTP request", ["method", "route"],
                                 buckets=LATENCY_BUCKETS, registry=self.registry)
        self.stages = Histogram("splatpose_detection_stage_duration_seconds",
                                "Duration of each detection stage", ["stage"],
                                buckets=LATENCY_BUCKETS, registry=self.registry)
        self.detections = Counter("splatpose_detections_total", "Images inspected",
                                  ["label"], registry=self.registry)
        self.good_photos = Counter("splatpose_good_photos_total",
                                   "Good photos from the line sent for the image threshold, "
                                   "by whether they were added", ["added"],
                                   registry=self.registry)
        self.build = Info("splatpose_build", "Versions of this build", registry=self.registry)
        self.build.info(_build_info())

    def watch(self, job_counts: Callable[[], dict], models: Callable[[], int],
              loaded: Callable[[], int]) -> None:
        self.registry.register(_StateCollector(job_counts, models, loaded))


def _build_info() -> dict[str, str]:
    from core import __version__

    info = {"version": __version__, "python": platform.python_version()}
    try:
        import torch

        info["torch"] = torch.__version__
    except ImportError:  # pragma: no cover
        pass
    return info
