"""``splatpose worker``: run training jobs from the Celery queue (``SPLATPOSE_JOB_ENGINE=
celery``), one at a time, until stopped. Start one per training slot, on any host that
reaches the broker (``SPLATPOSE_BROKER_URL``) and shares the API replicas' ``job_dir`` and
``model_dir``."""

from __future__ import annotations

import argparse
import logging


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--broker-url", help="Redis URL (SPLATPOSE_BROKER_URL, default "
                                        "redis://127.0.0.1:6379/0)")
    p.add_argument("--model-dir", help="the shared model store (SPLATPOSE_MODEL_DIR)")
    p.add_argument("--job-dir", help="the shared staged uploads (SPLATPOSE_JOB_DIR)")
    p.add_argument("--device", help="torch device (SPLATPOSE_DEVICE, default cpu)")
    p.add_argument("--log-level", help="SPLATPOSE_LOG_LEVEL, default info")


def run(args: argparse.Namespace) -> int:
    from service.domain.celery_worker import run_worker
    from service.settings import Settings

    overrides = {"broker_url": args.broker_url, "model_dir": args.model_dir,
                 "job_dir": args.job_dir, "device": args.device, "log_level": args.log_level}
    settings = Settings(**{k: v for k, v in overrides.items() if v is not None})
    logging.basicConfig(level=settings.log_level.upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    run_worker(settings, settings.log_level.upper())
    return 0
