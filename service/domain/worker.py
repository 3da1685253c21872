"""The training worker: runs in its own process (multiprocessing *spawn* context), so the
service's event loop and its detections never wait on training.

The parent (:class:`service.jobs.JobManager`) passes a plain-dict job spec, the sending end
of a one-way pipe and a shared boolean. The worker reads the staged dataset, calls
:func:`core.training.build_model`, saves the model directory atomically and reports back
through the pipe: :class:`Stage` and :class:`Progress` messages, then exactly one
:class:`Done` (``succeeded``, ``failed`` or ``cancelled``). Cancellation: the parent sets the shared
boolean; ``build_model`` polls it through ``should_stop`` and raises
:class:`core.training.TrainingCancelled`. The boolean is a lock-free ``RawValue`` and each job
has its own pipe, so terminating a stuck worker cannot leave a lock or a queue shared with
other jobs in a broken state.
"""

from __future__ import annotations

import os
import signal
import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import Optional


@dataclass(frozen=True)
class Stage:
    """The worker entered a stage: loading, training, calibrating, saving."""

    stage: str


@dataclass(frozen=True)
class Progress:
    """Training progress (at most ~10 a second)."""

    iteration: int
    iterations: int
    loss: float
    holdout_psnr: Optional[float]
    gaussians: int
    elapsed_s: float
    eta_s: float


@dataclass(frozen=True)
class Summary:
    """What a succeeded job reports of its model."""

    gaussians: Optional[int] = None
    holdout_psnr: Optional[float] = None


@dataclass(frozen=True)
class Done:
    """The job's end: ``status`` is succeeded, failed or cancelled."""

    status: str
    error: Optional[str] = None
    summary: Summary = field(default_factory=Summary)


PARENT_POLL_S = 0.5  # how often the worker checks that its parent is alive


def _die_with_parent(parent_pid: int) -> None:
    """Exit at once (no model written) when the server that started this worker is gone:
    a thread polls the parent's pid, which changes when the parent dies (``kill -9``
    included) and the worker is re-parented."""
    def watch() -> None:
        while True:
            if os.getppid() != parent_pid:
                os._exit(70)  # the parent is gone: nobody will read the result
            time.sleep(PARENT_POLL_S)

    if os.getppid() != parent_pid:
        os._exit(70)
    threading.Thread(target=watch, name="splatpose-parent-watch", daemon=True).start()


def train_job(spec: dict, conn, cancel_flag) -> None:
    """Entry point of the worker process (module level so that *spawn* can import it)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when to stop
    _die_with_parent(int(spec["parent_pid"]))

    def send(msg) -> None:
        try:
            conn.send(msg)
        except (BrokenPipeError, OSError):  # the parent is gone: nothing to report to
            pass

    def should_stop() -> bool:
        return bool(cancel_flag.value)

    try:
        status, error, summary = _run(spec, send, should_stop)
    except BaseException as exc:  # noqa: BLE001 - reported to the parent, never swallowed
        traceback.print_exc()
        status, error, summary = "failed", f"{type(exc).__name__}: {exc}", Summary()
    send(Done(status, error, summary))
    try:
        conn.close()
    except OSError:
        pass


def _run(spec: dict, send, should_stop):
    import torch

    from core.io import load_train_views
    from core.io.layouts import capture_similarity, seed_points
    from core.training import TrainConfig, TrainingCancelled, TrainProgress, build_model

    torch.set_num_threads(int(spec.get("threads") or 1))
    config = TrainConfig.from_dict(spec["config"])

    send(Stage("loading"))
    views = load_train_views(spec["data_dir"], config.size, masks=config.mode != "scene")
    points = seed_points(spec["data_dir"])
    frame = capture_similarity(spec["data_dir"])
    if should_stop():
        return "cancelled", "cancelled before training started", Summary()

    send(Stage("training"))
    last = [0.0]

    def as_message(p: TrainProgress) -> Progress:
        return Progress(p.iteration, p.iterations, p.loss, p.holdout_psnr, p.gaussians,
                        p.elapsed_s, p.eta_s)

    def progress(p: TrainProgress) -> None:
        if p.iteration >= p.iterations:  # what follows: final evaluation and calibration
            send(as_message(p))
            send(Stage("calibrating"))
            return
        now = time.monotonic()
        if now - last[0] < 0.1:
            return  # at most ~10 messages a second
        last[0] = now
        send(as_message(p))

    try:
        model = build_model(views, config, progress=progress, should_stop=should_stop,
                            device=spec.get("device", "cpu"), points=points)
    except TrainingCancelled as exc:
        return "cancelled", str(exc), Summary()
    if should_stop():
        return "cancelled", "cancelled before the model was saved", Summary()

    send(Stage("saving"))
    if should_stop():  # the stage message may have found the job cancelled or failed
        return "cancelled", "cancelled before the model was saved", Summary()
    if os.getppid() != int(spec["parent_pid"]):  # never write a model nobody waits for
        return "failed", "the service that started the job is gone", Summary()
    model.metadata.update(spec["metadata"])
    if frame is not None:
        model.metadata["capture_frame"] = frame.to_dict()
    model.save(spec["model_path"])
    t = model.metadata.get("training", {})
    return "succeeded", None, Summary(t.get("gaussians"), t.get("holdout_psnr"))
