"""The Celery side of ``job_engine=celery``: the app (broker, late acknowledgement) and the
training task, run by ``splatpose worker`` (one job at a time per worker process: start
one per training slot, on any host that shares ``job_dir`` and ``model_dir``)."""

from __future__ import annotations

import logging

from ..settings import Settings
from .celery_jobs import QUEUE, TASK, run_job

log = logging.getLogger("splatpose.worker")


def make_celery(settings: Settings):
    """A Celery app on ``settings.broker_url`` with the training task registered."""
    from celery import Celery

    app = Celery("splatpose", broker=settings.broker_url)
    app.conf.update(
        task_acks_late=True,  # the message stays in the queue until the job has ended
        task_reject_on_worker_lost=True,  # a worker killed mid-job: the job is run again
        worker_prefetch_multiplier=1,  # a worker holds only the job it runs
        task_default_queue=QUEUE,
        task_serializer="json", accept_content=["json"],
        task_ignore_result=True,
        broker_connection_retry_on_startup=True,
        worker_hijack_root_logger=False,
        # an unacknowledged job (its worker vanished) is delivered again after this
        broker_transport_options={"visibility_timeout": 4 * 3600},
    )

    @app.task(name=TASK, acks_late=True, reject_on_worker_lost=True)
    def train(job_id: str) -> str:
        status = run_job(settings, job_id)
        log.info("job %s: %s", job_id, status)
        return status

    return app


def run_worker(settings: Settings, loglevel: str = "INFO") -> None:
    """Serve training jobs until stopped (blocks); the solo pool runs the job in this
    process, so that a ``kill -9`` of the worker takes the job with it."""
    app = make_celery(settings)
    app.worker_main(["worker", "--pool", "solo", "--concurrency", "1", "--queues", QUEUE,
                     "--loglevel", loglevel, "--without-gossip", "--without-mingle"])
