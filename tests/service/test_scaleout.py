"""The scaled-out form, for real: Debian's ``redis-server`` on a loopback port, a Celery
training worker process (``splatpose worker``) and two API replicas (``splatpose serve``
with ``SPLATPOSE_JOB_ENGINE=celery``) over one shared store."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from service.domain.registry import CHECK_S
from tests.service.helpers import TRAIN, free_port, serve, zip_bytes

REDIS = shutil.which("redis-server")
pytestmark = pytest.mark.skipif(REDIS is None, reason="redis-server is not installed "
                                                      "(Debian: apt-get install redis-server)")
LOST_S = 4.0  # SPLATPOSE_WORKER_LOST_S of this test


@pytest.fixture()
def redis_url(tmp_path):
    port = free_port()
    proc = subprocess.Popen([REDIS, "--port", str(port), "--bind", "127.0.0.1", "--save", "",
                             "--appendonly", "no", "--dir", str(tmp_path)],
                            stdout=subprocess.DEVNULL)
    import redis

    client = redis.Redis(port=port)
    deadline = time.monotonic() + 20
    while True:
        try:
            client.ping()
            break
        except redis.ConnectionError:
            if time.monotonic() > deadline:
                proc.kill()
                raise
            time.sleep(0.1)
    yield f"redis://127.0.0.1:{port}/0"
    proc.terminate()
    proc.wait(10)


def _env(root: Path, url: str) -> dict:
    return {"SPLATPOSE_JOB_ENGINE": "celery", "SPLATPOSE_BROKER_URL": url,
            "SPLATPOSE_WORKER_LOST_S": str(LOST_S), "SPLATPOSE_HEARTBEAT_S": "0.5",
            "SPLATPOSE_STORE_POLL_S": "0.5", "SPLATPOSE_TRAIN_THREADS": "1",
            "SPLATPOSE_MODEL_DIR": str(root / "models"), "SPLATPOSE_JOB_DIR": str(root / "jobs")}


def _worker(root: Path, url: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "cli.main", "worker", "--log-level",
                             "warning"], env={**os.environ, **_env(root, url)})


def _until(fn, timeout: float, what: str, every: float = 0.2):
    deadline = time.monotonic() + timeout
    while True:
        value = fn()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(every)


def _post_training(http: httpx.Client, cls: Path, product: str, **params) -> dict:
    r = http.post("/models", files={"archive": ("a.zip", zip_bytes(cls), "application/zip")},
                  data={**TRAIN, "product": product, **params})
    assert r.status_code == 202, r.text
    return r.json()


def test_two_replicas_one_worker_over_redis(tmp_path, redis_url, synth_class):
    root = tmp_path / "shared"
    env = _env(root, redis_url)
    worker = _worker(root, redis_url)
    a_proc, a_url = serve(root, env)
    b_proc, b_url = serve(root, env)
    procs = [worker, a_proc, b_proc]
    a = b = None
    image = (synth_class / "test" / "good" / "0.png").read_bytes()
    try:
        a = httpx.Client(base_url=a_url, timeout=120)
        b = httpx.Client(base_url=b_url, timeout=120)
        # a model trained through replica A detects through replica B; the job outlives
        # replica A, killed right after it queued it
        job = _post_training(a, synth_class, "gear")
        a_proc.send_signal(signal.SIGKILL)
        a_proc.wait(10)
        done = _until(lambda: (j := b.get(f"/jobs/{job['id']}").json())["status"]
                      not in ("pending", "running") and j, 240, "the job on B")
        assert done["status"] == "succeeded", done
        assert done["attempts"] == 1 and done["worker"]
        mid = done["model_id"]
        assert b.get(f"/models/{mid}").status_code == 200
        r = b.post(f"/models/{mid}/detect", files={"image": ("q.png", image)})
        assert r.status_code == 200, r.text
        assert mid in b.get("/v2/health/ready").json()["loaded_models"]
        a_proc, a_url = serve(root, env)  # replica A again: nothing of it was needed
        procs.append(a_proc)
        a.close()
        a = httpx.Client(base_url=a_url, timeout=120)

        # a PATCH through B changes A's verdicts
        first = a.post(f"/models/{mid}/detect", files={"image": ("q.png", image)}).json()
        assert b.patch(f"/models/{mid}", json={"image_threshold": 1e9}).status_code == 200
        time.sleep(CHECK_S)  # the stated time: A checks the store at most this often
        high = a.post(f"/models/{mid}/detect", files={"image": ("q.png", image)}).json()
        assert high["image_threshold"] == pytest.approx(1e9)
        assert high["label"] in ("normal", "uncertain") and high["normalized_score"] < 0.01
        assert b.patch(f"/models/{mid}", json={"image_threshold": 1e-6}).status_code == 200
        time.sleep(CHECK_S)
        low = a.post(f"/models/{mid}/detect", files={"image": ("q.png", image)}).json()
        # the score is now far above the threshold: how far in spreads depends on the model
        assert low["label"] in ("anomalous", "uncertain")
        assert low["normalized_score"] > max(0.9, first["normalized_score"])
        assert low["score"] == pytest.approx(first["score"], rel=1e-5)

        # cancel through A reaches the job running on the worker
        doomed = _post_training(b, synth_class, "gear-doomed", iterations="20000")
        _until(lambda: a.get(f"/jobs/{doomed['id']}").json()["iteration"] > 0, 120,
               "the doomed job to make progress")
        r = a.post(f"/jobs/{doomed['id']}/cancel")
        assert r.status_code == 202 and r.json()["cancel_requested"], r.text
        ended = _until(lambda: (j := b.get(f"/jobs/{doomed['id']}").json())["status"]
                       != "running" and j, 30, "the cancel to reach the worker")
        assert ended["status"] == "cancelled", ended
        assert b.post(f"/jobs/{doomed['id']}/cancel").status_code == 409

        # kill -9 of the worker during a job: the job fails visibly, never stays running
        slow = _post_training(b, synth_class, "gear-slow", iterations="20000")
        _until(lambda: a.get(f"/jobs/{slow['id']}").json()["iteration"] > 0, 120,
               "the slow job to make progress")
        worker.send_signal(signal.SIGKILL)
        worker.wait(10)
        t0 = time.monotonic()
        failed = _until(lambda: (j := b.get(f"/jobs/{slow['id']}").json())["status"]
                        != "running" and j, LOST_S + 10, "the lost job to end")
        assert failed["status"] == "failed" and "stopped answering" in failed["error"]
        assert time.monotonic() - t0 <= LOST_S + 10
        assert a.get(f"/jobs/{slow['id']}").json()["status"] == "failed"  # on every replica

        # deleting a model through A: B answers 404 within the stated time (0.25 s)
        assert a.delete(f"/models/{mid}").status_code == 204
        t0 = time.monotonic()
        _until(lambda: b.get(f"/models/{mid}").status_code == 404, 2.0, "B's 404",
               every=0.05)
        assert time.monotonic() - t0 < 2.0
        r = b.post(f"/models/{mid}/detect", files={"image": ("q.png", image)})
        assert r.status_code == 404
        assert b.post(f"/v2/models/{mid}/infer", json={"inputs": []}).status_code in (400, 404)
    finally:
        for http in (a, b):
            if http is not None:
                http.close()
        for p in procs:
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
