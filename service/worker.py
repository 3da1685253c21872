"""The training worker: runs in its own process (multiprocessing *spawn* context), so the
service's event loop and its detections never wait on training.

The parent (:class:`service.jobs.JobManager`) passes a plain-dict job spec, the sending end
of a one-way pipe and a shared boolean. The worker reads the staged dataset, calls
:func:`core.pipeline.build_model`, saves the model directory atomically and reports back
through the pipe: ``stage`` and ``progress`` messages, then exactly one ``done`` message
(``succeeded``, ``failed`` or ``cancelled``). Cancellation: the parent sets the shared
boolean; ``build_model`` polls it through ``should_stop`` and raises
:class:`core.train.TrainingCancelled`. The boolean is a lock-free ``RawValue`` and each job
has its own pipe, so terminating a stuck worker cannot leave a lock or a queue shared with
other jobs in a broken state.
"""

from __future__ import annotations

import signal
import time
import traceback


def train_job(spec: dict, conn, cancel_flag) -> None:
    """Entry point of the worker process (module level so that *spawn* can import it)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when to stop

    def send(msg: dict) -> None:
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
        status, error, summary = "failed", f"{type(exc).__name__}: {exc}", {}
    send({"t": "done", "status": status, "error": error, "summary": summary})
    try:
        conn.close()
    except OSError:
        pass


def _run(spec: dict, send, should_stop):
    import torch

    from core.datasets import load_train_views
    from core.pipeline import build_model
    from core.train import TrainConfig, TrainingCancelled, TrainProgress

    torch.set_num_threads(int(spec.get("threads") or 1))
    config = TrainConfig.from_dict(spec["config"])

    send({"t": "stage", "stage": "loading"})
    views = load_train_views(spec["data_dir"], config.size)
    if should_stop():
        return "cancelled", "cancelled before training started", {}

    send({"t": "stage", "stage": "training"})
    last = [0.0]

    def progress(p: TrainProgress) -> None:
        if p.iteration >= p.iterations:  # what follows: final evaluation and calibration
            send({"t": "progress", "iteration": p.iteration, "iterations": p.iterations,
                  "loss": p.loss, "holdout_psnr": p.holdout_psnr, "gaussians": p.gaussians,
                  "elapsed_s": p.elapsed_s, "eta_s": p.eta_s})
            send({"t": "stage", "stage": "calibrating"})
            return
        now = time.monotonic()
        if now - last[0] < 0.1:
            return  # at most ~10 messages a second
        last[0] = now
        send({"t": "progress", "iteration": p.iteration, "iterations": p.iterations,
              "loss": p.loss, "holdout_psnr": p.holdout_psnr, "gaussians": p.gaussians,
              "elapsed_s": p.elapsed_s, "eta_s": p.eta_s})

    try:
        model = build_model(views, config, progress=progress, should_stop=should_stop,
                            device=spec.get("device", "cpu"))
    except TrainingCancelled as exc:
        return "cancelled", str(exc), {}
    if should_stop():
        return "cancelled", "cancelled before the model was saved", {}

    send({"t": "stage", "stage": "saving"})
    model.metadata.update(spec["metadata"])
    model.save(spec["model_path"])
    t = model.metadata.get("training", {})
    return "succeeded", None, {"gaussians": t.get("gaussians"),
                               "holdout_psnr": t.get("holdout_psnr")}
