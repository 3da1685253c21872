"""Training jobs on Celery workers, with the job records in Redis (``job_engine=celery``).

Celery with a Redis broker: the conventional task engine beside FastAPI, one Redis for the
queue and the records, and a worker process (``splatpose worker``) that needs nothing but
the package. The API replicas and the workers share Redis and two paths: ``job_dir`` (the
staged uploads) and ``model_dir`` (the model store).

* A record is the JSON of a :class:`~service.domain.jobs.JobRecord` at
  ``splatpose:job:<id>``; every change of state is a compare-and-set (``WATCH``), so an API
  replica's cancel, the worker's progress and the lost-worker rule never overwrite each
  other. ``splatpose:jobs`` orders the ids by creation, ``splatpose:active`` holds the
  pending and running ones, ``splatpose:product:<name>`` the one active job of a product.
* The task is acknowledged late and rejected when its worker is lost, so a worker killed
  while training leaves the message in the queue: another worker runs the job again
  (``attempts`` counts the runs).
* A running worker refreshes ``splatpose:alive:<id>`` every ``heartbeat_s`` (it expires
  after ``worker_lost_s``). A running job whose key has expired fails (any replica
  notices, on the next read of the record): its worker died or lost Redis. A redelivered
  message of a job failed that way is dropped.
* Cancel (any replica) sets ``splatpose:cancel:<id>``; the worker polls it about every
  0.5 s and stops; a pending job is cancelled at once.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import socket
import threading
import time
from collections.abc import Callable
from datetime import datetime, timezone
from typing import Optional

from ..settings import Settings
from . import worker
from .errors import Conflict, NotFound, QueueFull, Unavailable
from .jobs import (
    ACTIVE_STATUSES,
    JOB_STATUSES,
    JobRecord,
    JobStore,
    Reservation,
    apply_message,
    new_id,
    set_final,
)

log = logging.getLogger("splatpose.jobs")
PREFIX = "splatpose:"
TASK = "splatpose.train"
QUEUE = "splatpose-train"
RESERVE_TTL_S = 900  # a reservation whose upload never completes frees its product after this


def _redis_errors(method):
    """Redis unreachable (or timing out) -> :class:`Unavailable` (503), not a 500."""
    import functools

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        import redis

        try:
            return method(self, *args, **kwargs)
        except redis.RedisError as exc:
            raise Unavailable(f"the job engine's Redis at {self.settings.broker_url} did not "
                              f"answer ({type(exc).__name__}); try again shortly") from exc

    return wrapper


def _redis(url: str):
    import redis

    return redis.Redis.from_url(url, socket_timeout=10, socket_connect_timeout=5,
                                health_check_interval=30)


class RedisRecords:
    """Job records in Redis, changed by compare-and-set."""

    def __init__(self, client):
        self.r = client

    def key(self, job_id: str) -> str:
        return f"{PREFIX}job:{job_id}"

    def load(self, job_id: str) -> Optional[JobRecord]:
        raw = self.r.get(self.key(job_id))
        return None if raw is None else JobRecord.from_dict(json.loads(raw))

    def load_many(self, ids: list[str]) -> list[JobRecord]:
        if not ids:
            return []
        return [JobRecord.from_dict(json.loads(raw))
                for raw in self.r.mget([self.key(i) for i in ids]) if raw is not None]

    def create(self, rec: JobRecord) -> None:
        with self.r.pipeline() as p:
            p.set(self.key(rec.id), json.dumps(rec.to_dict()))
            p.zadd(f"{PREFIX}jobs", {rec.id: time.time()})
            p.sadd(f"{PREFIX}active", rec.id)
            p.execute()

    def change(self, job_id: str, fn: Callable[[JobRecord], bool]) -> Optional[JobRecord]:
        """Apply ``fn`` to the current record and write it when ``fn`` returns True (retried
        when someone else wrote in between). Returns the record as written, or as it was
        when ``fn`` declined (``None``: no such record)."""
        import redis

        key = self.key(job_id)
        while True:
            with self.r.pipeline() as p:
                try:
                    p.watch(key)
                    raw = p.get(key)
                    if raw is None:
                        return None
                    rec = JobRecord.from_dict(json.loads(raw))
                    if not fn(rec):
                        return rec
                    p.multi()
                    p.set(key, json.dumps(rec.to_dict()))
                    if rec.status not in ACTIVE_STATUSES:
                        p.srem(f"{PREFIX}active", rec.id)
                    p.execute()
                    return rec
                except redis.WatchError:
                    continue

    def ids(self) -> list[str]:
        return [i.decode() for i in self.r.zrevrange(f"{PREFIX}jobs", 0, -1)]

    def active_ids(self) -> list[str]:
        return [i.decode() for i in self.r.smembers(f"{PREFIX}active")]

    def alive(self, job_id: str) -> bool:
        return bool(self.r.exists(f"{PREFIX}alive:{job_id}"))

    def beat(self, job_id: str, ttl_s: float) -> None:
        self.r.set(f"{PREFIX}alive:{job_id}", "1", px=int(ttl_s * 1000))

    def cancel_requested(self, job_id: str) -> bool:
        return bool(self.r.exists(f"{PREFIX}cancel:{job_id}"))

    def request_cancel(self, job_id: str) -> None:
        self.r.set(f"{PREFIX}cancel:{job_id}", "1", ex=7 * 86400)

    def release_product(self, product: str, job_id: str) -> None:
        """Free ``product`` if ``job_id`` holds it (a compare-and-delete)."""
        self.r.eval("if redis.call('get', KEYS[1]) == ARGV[1] then "
                    "return redis.call('del', KEYS[1]) else return 0 end", 1,
                    f"{PREFIX}product:{product}", job_id)


def _age_s(iso: Optional[str]) -> float:
    if not iso:
        return 0.0
    try:
        return (datetime.now(timezone.utc) - datetime.fromisoformat(iso)).total_seconds()
    except ValueError:
        return 0.0


class CeleryJobManager:
    """The job manager of an API replica when training runs on Celery workers; the same
    interface as :class:`~service.domain.jobs.JobManager`."""

    def __init__(self, settings: Settings, store: JobStore,
                 next_model_version: Callable[[str], int], client=None):
        self.settings = settings
        self.store = store
        self._model_version = next_model_version
        self.records = RedisRecords(client or _redis(settings.broker_url))
        self._celery = None
        self._lock = threading.Lock()

    # --- life cycle ----------------------------------------------------------------------
    def start(self) -> None:
        self.store.prepare()
        try:
            self.records.r.ping()
        except Exception as exc:  # noqa: BLE001 - redis raises its own family
            raise RuntimeError(f"the job engine is celery but Redis at "
                               f"{self.settings.broker_url} cannot be reached: {exc}") from exc

    def stop(self, timeout: float = 10.0) -> None:
        """Nothing to stop: the jobs belong to the workers, not to this replica."""

    @property
    def celery(self):
        with self._lock:
            if self._celery is None:
                from .celery_worker import make_celery

                self._celery = make_celery(self.settings)
            return self._celery

    # --- submission ----------------------------------------------------------------------
    @_redis_errors
    def reserve(self, product: str) -> Reservation:
        key = f"{PREFIX}product:{product}"
        jid = new_id()
        r = self.records.r
        for _ in range(3):
            if r.set(key, jid, nx=True, ex=RESERVE_TTL_S):
                break
            other = (r.get(key) or b"").decode()
            rec = self.records.load(other) if other else None
            if rec is not None and rec.status not in ACTIVE_STATUSES:
                self.records.release_product(product, other)  # a job that ended
                continue
            raise Conflict(f"product {product!r} already has an active training job "
                           f"({other}); wait for it or cancel it", kind="job-conflict",
                           job_id=other)
        else:
            raise Conflict(f"product {product!r} is being submitted by another request",
                           kind="job-conflict")
        active = len(self.records.active_ids())
        if active >= self.settings.train_workers + self.settings.queue_size:
            self.records.release_product(product, jid)
            raise QueueFull(f"the training queue is full ({active} jobs running or "
                            f"waiting); try again later", 60)
        return Reservation(self, product, jid)

    def _release(self, rsv: Reservation) -> None:
        self.records.release_product(rsv.product, rsv.job_id)

    @_redis_errors
    def submit(self, rsv: Reservation, *, views: int, source: str, config: dict,
               train_config: dict) -> JobRecord:
        rsv.used = True
        product = rsv.product
        versions = [r.version for r in self.records.load_many(self.records.ids())
                    if r.product == product and r.status in ("succeeded", *ACTIVE_STATUSES)]
        version = max([self._model_version(product) - 1, *versions]) + 1
        rec = JobRecord(id=rsv.job_id, product=product, model_id=new_id(), version=version,
                        views=views, source=source, config=config, train_config=train_config,
                        iterations=int(train_config.get("iterations", 0)))
        self.records.create(rec)
        self.records.r.persist(f"{PREFIX}product:{product}")  # held until the job ends
        try:
            self.celery.send_task(TASK, args=[rec.id], task_id=rec.id, queue=QUEUE)
        except Exception as exc:  # noqa: BLE001
            self._fail(rec.id, f"could not queue the job: {exc}")
            raise
        return rec

    # --- queries -------------------------------------------------------------------------
    def _view(self, rec: JobRecord) -> JobRecord:
        """The record as this replica reports it: a lost worker fails the job; a cancel
        asked for shows."""
        if rec.status == "running" and not self.records.alive(rec.id) and \
                _age_s(rec.started) > self.settings.worker_lost_s:
            rec = self._fail(rec.id, f"the training worker ({rec.worker}) stopped answering "
                                     f"for more than {self.settings.worker_lost_s:g} s: it "
                                     f"died or lost its connection; submit again",
                             only_if_lost=True) or rec
        if rec.status in ACTIVE_STATUSES and self.records.cancel_requested(rec.id):
            rec.cancel_requested = True
            if rec.status == "running":
                rec.stage = "cancelling"
        return rec

    def _fail(self, job_id: str, error: str, only_if_lost: bool = False) -> Optional[JobRecord]:
        def fn(rec: JobRecord) -> bool:
            if rec.status not in ACTIVE_STATUSES:
                return False
            if only_if_lost and (rec.status != "running" or self.records.alive(rec.id)):
                return False
            set_final(rec, "failed", error)
            return True

        rec = self.records.change(job_id, fn)
        if rec is not None and rec.status == "failed":
            self.records.release_product(rec.product, rec.id)
        return rec

    @_redis_errors
    def get(self, job_id: str) -> JobRecord:
        rec = self.records.load(job_id)
        if rec is None:
            raise NotFound(f"no job with id {job_id!r}", kind="job-not-found")
        return self._view(rec)

    @_redis_errors
    def list(self, status: Optional[str] = None, product: Optional[str] = None) -> list[JobRecord]:
        recs = [self._view(r) for r in self.records.load_many(self.records.ids())]
        recs = [r for r in recs if (status is None or r.status == status)
                and (product is None or r.product == product)]
        return sorted(recs, key=lambda r: (r.created, r.id), reverse=True)

    @_redis_errors
    def status_of(self, job_id: str) -> Optional[str]:
        rec = self.records.load(job_id)
        return None if rec is None else self._view(rec).status

    def counts(self) -> dict[str, int]:
        out = {s: 0 for s in JOB_STATUSES}
        try:
            for rec in self.records.load_many(self.records.ids()):
                out[rec.status] = out.get(rec.status, 0) + 1
        except Exception:  # noqa: BLE001 - metrics must not fail with Redis
            log.warning("job counts: Redis unavailable")
        return out

    @_redis_errors
    def cancel(self, job_id: str) -> tuple[JobRecord, bool]:
        rec = self.get(job_id)
        if rec.status not in ACTIVE_STATUSES:
            raise Conflict(f"job {job_id} is already {rec.status}", kind="job-finished")
        self.records.request_cancel(job_id)

        def fn(r: JobRecord) -> bool:
            if r.status != "pending":
                return False
            set_final(r, "cancelled", None)
            return True

        now = self.records.change(job_id, fn)
        if now is not None and now.status == "cancelled":
            self.records.release_product(now.product, now.id)
            shutil.rmtree(self.store.upload_dir(job_id), ignore_errors=True)
            return now, True
        return self._view(now or rec), False


# --- the worker side ----------------------------------------------------------------------
class _Heartbeat(threading.Thread):
    def __init__(self, records: RedisRecords, job_id: str, every_s: float, ttl_s: float):
        super().__init__(name=f"splatpose-heartbeat-{job_id}", daemon=True)
        self.records, self.job_id, self.every_s, self.ttl_s = records, job_id, every_s, ttl_s
        self.halt = threading.Event()

    def run(self) -> None:
        while not self.halt.is_set():
            try:
                self.records.beat(self.job_id, self.ttl_s)
            except Exception:  # noqa: BLE001 - a Redis hiccup: the next beat may pass
                log.warning("heartbeat of job %s failed", self.job_id)
            self.halt.wait(self.every_s)


def run_job(settings: Settings, job_id: str, client=None) -> str:
    """Run job ``job_id`` in this (worker) process; returns its final status, or
    ``"skipped"`` when the record is gone or already over (a cancelled job, a redelivered
    message of a job that failed when its worker was lost)."""
    records = RedisRecords(client or _redis(settings.broker_url))
    me = f"{socket.gethostname()}:{os.getpid()}"

    def claim(rec: JobRecord) -> bool:
        rerun = rec.status == "running" and not records.alive(rec.id)
        if rec.status != "pending" and not rerun:
            return False
        rec.status, rec.stage, rec.started = "running", "starting", \
            datetime.now(timezone.utc).isoformat(timespec="seconds")
        rec.attempts += 1
        rec.worker = me
        return True

    records.beat(job_id, settings.worker_lost_s)  # before the claim: never seen as lost
    rec = records.change(job_id, claim)
    if rec is None or rec.status != "running" or rec.worker != me:
        return "skipped"
    beat = _Heartbeat(records, job_id, settings.heartbeat_s, settings.worker_lost_s)
    beat.start()
    store = JobStore(settings.job_dir)
    state = {"rec": rec, "written": 0.0, "polled": 0.0, "stop": False}

    def mine(r: JobRecord) -> bool:
        return r.status == "running" and r.worker == me

    def send(msg) -> None:
        if isinstance(msg, worker.Done):
            return
        urgent = apply_message(state["rec"], msg)
        now = time.monotonic()
        if urgent or now - state["written"] >= 1.0:
            state["written"] = now
            snapshot = state["rec"]

            def fn(r: JobRecord) -> bool:
                if not mine(r):
                    return False
                for k in ("stage", "progress", "iteration", "iterations", "holdout_psnr",
                          "gaussians", "elapsed_s", "eta_s"):
                    setattr(r, k, getattr(snapshot, k))
                return True

            now_rec = records.change(job_id, fn)
            if now_rec is None or not mine(now_rec):
                state["stop"] = True  # failed elsewhere (lost) or gone: stop working

    def should_stop() -> bool:
        now = time.monotonic()
        if now - state["polled"] >= 0.5:
            state["polled"] = now
            state["stop"] = state["stop"] or records.cancel_requested(job_id)
        return state["stop"]

    spec = {"job_id": job_id, "parent_pid": os.getppid(),
            "data_dir": str(store.upload_dir(job_id) / "data"),
            "model_path": str(settings.model_dir / rec.model_id),
            "config": rec.train_config, "device": settings.device,
            "threads": settings.train_threads,
            "metadata": {"product": rec.product, "version": rec.version,
                         "model_id": rec.model_id, "job_id": rec.id}}
    try:
        status, error, summary = worker._run(spec, send, should_stop)
    except Exception as exc:  # noqa: BLE001 - recorded, never swallowed silently
        log.exception("job %s failed", job_id)
        status, error, summary = "failed", f"{type(exc).__name__}: {exc}", worker.Summary()
    finally:
        beat.halt.set()
    if status == "cancelled" and not records.cancel_requested(job_id):
        status, error = "failed", error or "stopped: the job was failed elsewhere"

    def finish(r: JobRecord) -> bool:
        if not mine(r):
            return False
        if status == "succeeded":
            r.holdout_psnr = summary.holdout_psnr if summary.holdout_psnr is not None \
                else r.holdout_psnr
            r.gaussians = summary.gaussians if summary.gaussians is not None else r.gaussians
            r.iteration = r.iterations
        set_final(r, status, error)
        return True

    final = records.change(job_id, finish)
    records.release_product(rec.product, job_id)
    if not settings.keep_uploads:
        shutil.rmtree(store.upload_dir(job_id), ignore_errors=True)
    return final.status if final is not None else "skipped"
