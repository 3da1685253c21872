"""Training jobs: records persisted as JSON, a bounded queue, and worker processes.

* Each job is a JSON file ``<job_dir>/records/<id>.json``, rewritten atomically on every
  change of state (and at most about once a second while progress moves).
* The staged upload of a job lives in ``<job_dir>/uploads/<id>/`` until the job ends.
* At most ``train_workers`` jobs run at once, each in its own *spawn* process
  (:mod:`service.worker`); at most ``queue_size`` more wait. A product has at most one
  pending or running job.
* A monitor thread reads the workers' pipes, updates the records, notices workers that
  died, terminates workers that ignore a cancel for ``cancel_grace_s`` and starts pending
  jobs when a slot frees up.
* At start-up, a record left pending or running by a crash becomes ``failed`` (or
  ``succeeded`` when its model directory was completely written before the crash).
"""

from __future__ import annotations

import ctypes
import logging
import multiprocessing as mp
import os
import shutil
import socket
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from multiprocessing.connection import wait as wait_connections
from pathlib import Path
from typing import Optional

from core.io.jsonio import json_number, utc_now, write_json_atomic

from ..settings import Settings
from . import worker
from .errors import Conflict, NotFound, QueueFull

JOB_STATUSES: tuple[str, ...] = ("pending", "running", "succeeded", "failed", "cancelled")
ACTIVE_STATUSES = ("pending", "running")

log = logging.getLogger("splatpose.jobs")


def new_id() -> str:
    return uuid.uuid4().hex[:16]


@dataclass
class JobRecord:
    id: str
    product: str
    model_id: str
    version: int
    views: int
    source: str
    config: dict  # JobConfig fields
    train_config: dict  # core.training.TrainConfig.to_dict()
    status: str = "pending"
    progress: float = 0.0
    stage: str = "queued"
    iteration: int = 0
    iterations: int = 0
    holdout_psnr: Optional[float] = None
    gaussians: Optional[int] = None
    elapsed_s: Optional[float] = None
    eta_s: Optional[float] = None
    error: Optional[str] = None
    cancel_requested: bool = False
    attempts: int = 0  # times a worker started it (more than 1: re-run after a lost worker)
    worker: Optional[str] = None  # the host (and process) that runs or ran it
    created: str = field(default_factory=utc_now)
    started: Optional[str] = None
    finished: Optional[str] = None

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> JobRecord:
        names = {f.name for f in fields(JobRecord)}
        return JobRecord(**{k: v for k, v in d.items() if k in names})

    def public(self) -> dict:
        d = self.to_dict()
        d.pop("train_config")
        return d


def apply_message(rec: JobRecord, msg) -> bool:
    """Update ``rec`` from a worker's :class:`~service.domain.worker.Stage` or
    :class:`~service.domain.worker.Progress`; returns whether it should be written now (a
    stage) rather than with the next batch (progress)."""
    if isinstance(msg, worker.Stage):
        if not rec.cancel_requested:
            rec.stage = msg.stage
        floor = {"calibrating": 0.9, "saving": 0.97}.get(msg.stage)
        if floor is not None:
            rec.progress = max(rec.progress, floor)
        return True
    if isinstance(msg, worker.Progress):
        rec.iteration = int(msg.iteration)
        rec.iterations = int(msg.iterations)
        frac = rec.iteration / max(rec.iterations, 1)
        rec.progress = round(min(0.9, 0.02 + 0.88 * frac), 4)
        rec.holdout_psnr = json_number(msg.holdout_psnr)
        rec.gaussians = msg.gaussians
        rec.elapsed_s = json_number(msg.elapsed_s, 2)
        rec.eta_s = json_number(msg.eta_s, 1)
        return False
    raise TypeError(f"not a progress message: {msg!r}")


def set_final(rec: JobRecord, status: str, error: Optional[str]) -> None:
    """Put ``rec`` in its final ``status`` (succeeded, failed, cancelled)."""
    rec.status = status
    rec.error = error
    rec.finished = utc_now()
    rec.eta_s = 0.0 if status == "succeeded" else None
    rec.stage = {"succeeded": "done"}.get(status, status)
    if status == "succeeded":
        rec.progress = 1.0
    log.info("job %s (%s v%d): %s%s", rec.id, rec.product, rec.version, status,
             f": {error}" if error else "")


class JobStore:
    """Job records on disk, one JSON file each."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.records = self.root / "records"
        self.uploads = self.root / "uploads"

    def prepare(self) -> None:
        self.records.mkdir(parents=True, exist_ok=True)
        self.uploads.mkdir(parents=True, exist_ok=True)

    def load_all(self) -> list[JobRecord]:
        import json

        out = []
        for p in sorted(self.records.glob("*.json")):
            try:
                out.append(JobRecord.from_dict(json.loads(p.read_text())))
            except (OSError, ValueError, TypeError) as exc:
                log.warning("ignoring unreadable job record %s: %s", p, exc)
        return out

    def save(self, rec: JobRecord) -> None:
        write_json_atomic(self.records / f"{rec.id}.json", rec.to_dict())

    def upload_dir(self, job_id: str) -> Path:
        return self.uploads / job_id


@dataclass
class _Run:
    process: mp.process.BaseProcess
    conn: object
    flag: object
    cancel_at: Optional[float] = None
    done: Optional[worker.Done] = None
    done_at: Optional[float] = None
    closed: bool = False
    terminated_at: Optional[float] = None
    started_at: float = field(default_factory=time.monotonic)
    timed_out: bool = False


class Reservation:
    """A place held in the queue for a product while its upload is validated."""

    def __init__(self, manager: JobManager, product: str, job_id: str):
        self.manager, self.product, self.job_id = manager, product, job_id
        self.used = False

    def __enter__(self) -> Reservation:
        return self

    def __exit__(self, *exc) -> None:
        if not self.used:
            self.manager._release(self)


class JobManager:
    def __init__(self, settings: Settings, store: JobStore,
                 on_model: Callable[[str], None], next_model_version: Callable[[str], int]):
        self.settings = settings
        self.store = store
        self._on_model = on_model
        self._model_version = next_model_version
        self._ctx = mp.get_context("spawn")
        self._lock = threading.RLock()
        self._records: dict[str, JobRecord] = {}
        self._pending: deque[str] = deque()
        self._running: dict[str, _Run] = {}
        self._reserved: dict[str, str] = {}  # job id -> product
        self._dirty: dict[str, float] = {}
        self._written: dict[str, float] = {}
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None

    # --- life cycle ----------------------------------------------------------------------
    def start(self) -> None:
        self.store.prepare()
        for rec in self.store.load_all():
            if rec.status in ACTIVE_STATUSES:
                self._recover(rec)
            self._records[rec.id] = rec
        for d in self.store.uploads.iterdir():
            rec = self._records.get(d.name)
            if rec is None or rec.status not in ACTIVE_STATUSES:
                shutil.rmtree(d, ignore_errors=True)
        self._thread = threading.Thread(target=self._loop, name="splatpose-jobs", daemon=True)
        self._thread.start()

    def _recover(self, rec: JobRecord) -> None:
        model_json = self.settings.model_dir / rec.model_id / "model.json"
        rec.finished = utc_now()
        rec.cancel_requested = False
        if model_json.is_file():  # saved atomically before the crash: the work is done
            rec.status, rec.stage, rec.progress = "succeeded", "done", 1.0
            rec.error = None
        else:
            rec.error = (f"interrupted: the service stopped while the job was {rec.status}; "
                         f"submit the data again")
            rec.status, rec.stage = "failed", "failed"
        rec.eta_s = None
        self.store.save(rec)

    def stop(self, timeout: float = 10.0) -> None:
        """Stop the monitor; cancel running workers (terminating them after ``timeout``);
        jobs that did not finish are recorded as failed (interrupted)."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        with self._lock:
            runs = dict(self._running)
            for run in runs.values():
                run.flag.value = True
        deadline = time.monotonic() + timeout
        for run in runs.values():
            run.process.join(max(0.0, deadline - time.monotonic()))
        with self._lock:
            for jid, run in runs.items():
                if run.process.is_alive():
                    run.process.terminate()
                    run.process.join(2)
                    if run.process.is_alive():
                        run.process.kill()
                        run.process.join(2)
                self._drain(jid, run)
                status = run.done.status if run.done else None
                if status == "succeeded" or (status == "cancelled"
                                             and self._records[jid].cancel_requested):
                    self._finish(jid, run)
                else:
                    self._set_final(self._records[jid], "failed",
                                    "interrupted: the service shut down before the job "
                                    "finished; submit again")
                self._close(run)
            self._running.clear()
            for jid in list(self._pending):
                self._set_final(self._records[jid], "failed",
                                "interrupted: the service shut down before the job "
                                "started; submit again")
            self._pending.clear()

    # --- submission ----------------------------------------------------------------------
    def _active_product(self, product: str) -> Optional[str]:
        for jid in list(self._pending) + list(self._running):
            if self._records[jid].product == product:
                return jid
        for jid, p in self._reserved.items():
            if p == product:
                return jid
        return None

    def reserve(self, product: str) -> Reservation:
        """Hold a place for ``product``; :class:`Conflict` when it has an active job,
        :class:`QueueFull` when there is no room."""
        with self._lock:
            other = self._active_product(product)
            if other is not None:
                raise Conflict(f"product {product!r} already has an active training job "
                               f"({other}); wait for it or cancel it",
                               kind="job-conflict", job_id=other)
            active = len(self._pending) + len(self._running) + len(self._reserved)
            if active >= self.settings.train_workers + self.settings.queue_size:
                raise QueueFull(f"the training queue is full ({active} jobs running or "
                                f"waiting); try again later", self._retry_after())
            rsv = Reservation(self, product, new_id())
            self._reserved[rsv.job_id] = product
            return rsv

    def _retry_after(self) -> int:
        etas = [self._records[j].eta_s for j in self._running if self._records[j].eta_s]
        return int(max(5, min(600, min(etas) if etas else 60)))

    def _release(self, rsv: Reservation) -> None:
        with self._lock:
            self._reserved.pop(rsv.job_id, None)

    def submit(self, rsv: Reservation, *, views: int, source: str, config: dict,
               train_config: dict) -> JobRecord:
        with self._lock:
            self._reserved.pop(rsv.job_id, None)
            rsv.used = True
            product = rsv.product
            versions = [r.version for r in self._records.values() if r.product == product
                        and r.status in ("succeeded", *ACTIVE_STATUSES)]
            version = max([self._model_version(product) - 1, *versions]) + 1
            rec = JobRecord(id=rsv.job_id, product=product, model_id=new_id(),
                            version=version, views=views, source=source, config=config,
                            train_config=train_config,
                            iterations=int(train_config.get("iterations", 0)))
            self._records[rec.id] = rec
            self._pending.append(rec.id)
            self.store.save(rec)
        self._wake.set()
        return rec

    # --- queries -------------------------------------------------------------------------
    def get(self, job_id: str) -> JobRecord:
        with self._lock:
            rec = self._records.get(job_id)
            if rec is None:
                raise NotFound(f"no job with id {job_id!r}", kind="job-not-found")
            return JobRecord.from_dict(rec.to_dict())

    def list(self, status: Optional[str] = None, product: Optional[str] = None) -> list[JobRecord]:
        with self._lock:
            recs = [JobRecord.from_dict(r.to_dict()) for r in self._records.values()
                    if (status is None or r.status == status)
                    and (product is None or r.product == product)]
        return sorted(recs, key=lambda r: (r.created, r.id), reverse=True)

    def status_of(self, job_id: str) -> Optional[str]:
        """The job's status, ``None`` when there is no such record."""
        with self._lock:
            rec = self._records.get(job_id)
            return rec.status if rec is not None else None

    def counts(self) -> dict[str, int]:
        with self._lock:
            out = {s: 0 for s in JOB_STATUSES}
            for r in self._records.values():
                out[r.status] = out.get(r.status, 0) + 1
            return out

    def cancel(self, job_id: str) -> tuple[JobRecord, bool]:
        """Cancel a job; returns the record and whether the job is already over."""
        with self._lock:
            rec = self._records.get(job_id)
            if rec is None:
                raise NotFound(f"no job with id {job_id!r}", kind="job-not-found")
            if rec.status not in ACTIVE_STATUSES:
                raise Conflict(f"job {job_id} is already {rec.status}", kind="job-finished")
            if job_id in self._pending:
                self._pending.remove(job_id)
                self._set_final(rec, "cancelled", None)
                self._cleanup_upload(job_id)
                return JobRecord.from_dict(rec.to_dict()), True
            run = self._running[job_id]
            run.flag.value = True
            if run.cancel_at is None:
                run.cancel_at = time.monotonic()
            rec.cancel_requested = True
            rec.stage = "cancelling"
            self.store.save(rec)
        self._wake.set()
        return JobRecord.from_dict(rec.to_dict()), False

    # --- the monitor thread --------------------------------------------------------------
    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                with self._lock:
                    conns = {run.conn: jid for jid, run in self._running.items()
                             if not run.closed}
                if conns:
                    ready = wait_connections(list(conns), timeout=0.2)
                else:
                    self._wake.wait(0.2)
                    self._wake.clear()
                    ready = []
                with self._lock:
                    for conn in ready:
                        jid = conns[conn]
                        if jid in self._running:
                            self._drain(jid, self._running[jid])
                    self._reap()
                    self._schedule()
                    self._flush()
            except Exception:  # noqa: BLE001 - the monitor must survive anything
                log.exception("job monitor error")
                time.sleep(0.5)

    def _drain(self, jid: str, run: _Run) -> None:
        while not run.closed:
            try:
                if not run.conn.poll():
                    return
                msg = run.conn.recv()
            except Exception:  # noqa: BLE001
                # EOF: the worker closed its end or died; anything else: a garbled message
                # from a worker killed mid-write
                run.closed = True
                return
            self._handle(jid, run, msg)

    def _handle(self, jid: str, run: _Run, msg) -> None:
        if isinstance(msg, worker.Done):
            run.done = msg
            run.done_at = time.monotonic()
        else:
            self._mark(jid, urgent=apply_message(self._records[jid], msg))

    def _reap(self) -> None:
        now = time.monotonic()
        limit = self.settings.job_timeout_s
        for jid, run in list(self._running.items()):
            p = run.process
            alive = p.is_alive()
            if alive and limit and run.cancel_at is None and now - run.started_at > limit:
                log.warning("job %s ran past %g s: stopping it", jid, limit)
                run.flag.value = True
                run.cancel_at = now
                run.timed_out = True
            if alive and run.terminated_at is None and (
                    (run.cancel_at is not None and now - run.cancel_at > self.settings.cancel_grace_s)
                    or (run.done_at is not None and now - run.done_at > 10.0)):
                log.warning("terminating training worker of job %s (pid %s)", jid, p.pid)
                p.terminate()
                run.terminated_at = now
            elif alive and run.terminated_at is not None and now - run.terminated_at > 5.0:
                p.kill()
            if alive:
                continue
            self._drain(jid, run)
            p.join(0)
            self._finish(jid, run)
            self._close(run)
            del self._running[jid]

    def _finish(self, jid: str, run: _Run) -> None:
        rec = self._records[jid]
        done = run.done or worker.Done("unknown")
        status = done.status
        if run.timed_out and status != "succeeded":
            self._set_final(rec, "failed", f"timed out: the job ran longer than "
                                           f"{self.settings.job_timeout_s:g} s")
        elif status == "succeeded":
            try:
                self._on_model(rec.model_id)
            except Exception as exc:  # noqa: BLE001
                log.exception("model %s of job %s did not load", rec.model_id, jid)
                self._set_final(rec, "failed", f"the trained model could not be loaded: {exc}")
            else:
                if json_number(done.summary.holdout_psnr) is not None:
                    rec.holdout_psnr = json_number(done.summary.holdout_psnr)
                if done.summary.gaussians is not None:
                    rec.gaussians = done.summary.gaussians
                rec.iteration = rec.iterations
                self._set_final(rec, "succeeded", None)
        elif status == "cancelled" or (rec.cancel_requested and status != "failed"):
            self._set_final(rec, "cancelled", None)
        elif status == "failed":
            self._set_final(rec, "failed", done.error or "training failed")
        else:
            code = run.process.exitcode
            self._set_final(rec, "failed", f"the training worker exited unexpectedly "
                                           f"(exit code {code}) before reporting a result")
        self._cleanup_upload(jid)

    def _set_final(self, rec: JobRecord, status: str, error: Optional[str]) -> None:
        set_final(rec, status, error)
        self.store.save(rec)
        self._dirty.pop(rec.id, None)

    def _close(self, run: _Run) -> None:
        try:
            run.conn.close()
        except OSError:
            pass
        try:
            run.process.close()
        except ValueError:
            pass

    def _schedule(self) -> None:
        while self._pending and len(self._running) < self.settings.train_workers:
            jid = self._pending.popleft()
            rec = self._records[jid]
            try:
                self._start_worker(rec)
            except Exception as exc:  # noqa: BLE001
                log.exception("could not start the worker of job %s", jid)
                self._set_final(rec, "failed", f"could not start a training worker: {exc}")
                self._cleanup_upload(jid)

    def _start_worker(self, rec: JobRecord) -> None:
        spec = {"job_id": rec.id, "parent_pid": os.getpid(),
                "data_dir": str(self.store.upload_dir(rec.id) / "data"),
                "model_path": str(self.settings.model_dir / rec.model_id),
                "config": rec.train_config, "device": self.settings.device,
                "threads": self.settings.train_threads,
                "metadata": {"product": rec.product, "version": rec.version,
                             "model_id": rec.model_id, "job_id": rec.id}}
        reader, writer = self._ctx.Pipe(duplex=False)
        flag = self._ctx.RawValue(ctypes.c_bool, False)
        proc = self._ctx.Process(target=worker.train_job, args=(spec, writer, flag),
                                 name=f"splatpose-train-{rec.id}", daemon=True)
        proc.start()
        writer.close()
        self._running[rec.id] = _Run(proc, reader, flag)
        rec.status, rec.stage, rec.started = "running", "starting", utc_now()
        rec.attempts += 1
        rec.worker = f"{socket.gethostname()}:{proc.pid}"
        self.store.save(rec)

    def _mark(self, jid: str, urgent: bool = False) -> None:
        self._dirty[jid] = 0.0 if urgent else self._dirty.get(jid, time.monotonic())
        if urgent:
            self._flush()

    def _flush(self) -> None:
        now = time.monotonic()
        for jid in list(self._dirty):
            if now - self._written.get(jid, 0.0) >= 1.0 or self._dirty[jid] == 0.0:
                self.store.save(self._records[jid])
                self._written[jid] = now
                del self._dirty[jid]

    def _cleanup_upload(self, jid: str) -> None:
        if not self.settings.keep_uploads:
            shutil.rmtree(self.store.upload_dir(jid), ignore_errors=True)
