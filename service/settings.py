"""Service settings, read from ``SPLATPOSE_*`` environment variables (pydantic-settings).

Every setting has a default that works on a 2-core CPU, so ``splatpose serve`` runs with no
configuration at all. Example: ``SPLATPOSE_MODEL_DIR=/var/lib/splatpose/models``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


def _default_train_threads() -> int:
    # leave at least one core to detection on a small machine
    return max(1, (os.cpu_count() or 2) // 2)


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="SPLATPOSE_", frozen=True, extra="ignore",
                                      protected_namespaces=())

    model_dir: Path = Field(Path("splatpose-data/models"),
                            description="product models, one directory each")
    job_dir: Path = Field(Path("splatpose-data/jobs"),
                          description="training job records (JSON) and staged uploads")
    max_upload_mb: float = Field(512.0, gt=0,
                                 description="largest request body for POST /models (MiB)")
    max_image_mb: float = Field(32.0, gt=0,
                                description="largest request body for detection (MiB)")
    max_extracted_mb: float = Field(2048.0, gt=0,
                                    description="largest unpacked size of an uploaded archive")
    max_files: int = Field(5000, gt=0, description="most files in one training upload")
    max_image_pixels: int = Field(50_000_000, gt=0,
                                  description="largest image (width x height) accepted")
    min_image_side: int = Field(16, ge=16, description="smallest image side accepted (pixels); "
                                                           "the detector needs 16")
    min_views: int = Field(4, ge=1, description="fewest posed views a training upload needs")
    detect_concurrency: int = Field(2, ge=1, description="detections running at once")
    detect_wait_s: float = Field(30.0, gt=0,
                                 description="longest wait for a detection slot before 503")
    serialize_per_model: bool = Field(
        False, description="run detections on one model one at a time (off: up to "
                           "detect_concurrency at once, which doubled throughput on 2 cores)")
    queue_size: int = Field(4, ge=0, description="training jobs waiting beyond those running")
    train_workers: int = Field(1, ge=1, description="training processes running at once")
    train_threads: int = Field(default_factory=_default_train_threads, ge=1,
                               description="torch threads in each training process")
    cancel_grace_s: float = Field(15.0, gt=0,
                                  description="seconds a worker gets to honour a cancel "
                                              "before it is terminated")
    job_timeout_s: float = Field(0.0, ge=0,
                                 description="fail a training job that runs longer (0: never)")
    job_engine: Literal["local", "celery"] = Field(
        "local", description="local: training processes of this server, job records in "
                             "job_dir; celery: training on Celery workers (`splatpose "
                             "worker`) through broker_url, job records in Redis, staged "
                             "uploads in job_dir (a path every host shares)")
    broker_url: str = Field("redis://127.0.0.1:6379/0",
                            description="celery engine: the Redis broker and record store")
    heartbeat_s: float = Field(2.0, gt=0, description="celery engine: how often a worker "
                                                       "reports that it is alive")
    worker_lost_s: float = Field(30.0, gt=0, description="celery engine: a running job "
                                                          "whose worker has not reported for "
                                                          "this long fails (its worker died)")
    device: str = Field("cpu", description="torch device for training and detection")
    preload: bool = Field(True, description="load every model's detector at start-up (at "
                                            "most max_loaded_models of them)")
    max_loaded_models: int = Field(20, ge=0, description="most detectors in memory at once; "
                                                          "the least recently used is dropped "
                                                          "(0: no bound)")
    max_loaded_mb: float = Field(0.0, ge=0, description="most MiB of detector tensors in "
                                                        "memory at once (0: no bound)")
    store_poll_s: float = Field(2.0, gt=0, description="how often the model list is "
                                                       "re-read from the (possibly shared) "
                                                       "store; a model in use is checked "
                                                       "before each detection")
    keep_uploads: bool = Field(False, description="keep staged training data after a job")
    host: str = Field("127.0.0.1", description="`splatpose serve` bind address")
    port: int = Field(8000, description="`splatpose serve` port")
    log_level: str = Field("info", description="uvicorn/logging level")
    detect_keys: str = Field("", description="comma-separated API keys that may detect and "
                                             "read models (empty: no keys)")
    manage_keys: str = Field("", description="comma-separated API keys that may do "
                                             "everything (empty: no keys)")

    @property
    def detect_key_list(self) -> list[str]:
        return [k.strip() for k in self.detect_keys.split(",") if k.strip()]

    @property
    def manage_key_list(self) -> list[str]:
        return [k.strip() for k in self.manage_keys.split(",") if k.strip()]

    @property
    def auth_enabled(self) -> bool:
        return bool(self.detect_key_list or self.manage_key_list)

    @property
    def max_upload_bytes(self) -> int:
        return int(self.max_upload_mb * 1024 * 1024)

    @property
    def max_image_bytes(self) -> int:
        return int(self.max_image_mb * 1024 * 1024)

    @property
    def max_extracted_bytes(self) -> int:
        return int(self.max_extracted_mb * 1024 * 1024)
