"""A real server process killed with SIGKILL during a training job: its workers die with
it, no model appears later, and after a restart the earlier model answers the same."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import httpx
import pytest

from tests.service.helpers import serve, zip_bytes

pytestmark = pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs Linux /proc")


def children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(d.name))
    return out


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def wait_status(http: httpx.Client, job_id: str, want, timeout: float = 180) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = http.get(f"/jobs/{job_id}").json()
        if want(job):
            return job
        time.sleep(0.3)
    raise AssertionError(f"job {job_id}: {job}")


def test_kill_9_leaves_no_orphan_and_no_late_model(tmp_path, synth_class):
    data = zip_bytes(synth_class)
    image = (synth_class / "test" / "good" / "0.png").read_bytes()
    proc, url = serve(tmp_path)
    try:
        with httpx.Client(base_url=url, timeout=120) as http:
            r = http.post("/models", files={"archive": ("a.zip", data, "application/zip")},
                          data={"product": "first", "size": "32", "iterations": "30",
                                "max_gaussians": "1000"})
            assert r.status_code == 202, r.text
            first = wait_status(http, r.json()["id"], lambda j: j["status"] != "running"
                                and j["status"] != "pending")
            assert first["status"] == "succeeded", first
            before = http.post(f"/models/{first['model_id']}/detect",
                               files={"image": ("q.png", image, "image/png")}).json()
            r = http.post("/models", files={"archive": ("a.zip", data, "application/zip")},
                          data={"product": "second", "size": "32", "iterations": "20000",
                                "max_gaussians": "1000"})
            assert r.status_code == 202, r.text
            second = r.json()
            wait_status(http, second["id"], lambda j: j["iteration"] > 0)
        workers = children(proc.pid)
        assert workers, "no worker process found"
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(alive(p) for p in workers):
            time.sleep(0.2)
        assert not [p for p in workers if alive(p)], "orphans outlived the server"
        time.sleep(2)
        assert not (tmp_path / "models" / second["model_id"]).exists()
    finally:
        if proc.poll() is None:
            proc.kill()
    proc, url = serve(tmp_path)
    try:
        with httpx.Client(base_url=url, timeout=120) as http:
            assert http.get(f"/jobs/{second['id']}").json()["status"] == "failed"
            models = [m["id"] for m in http.get("/models").json()["models"]]
            assert models == [first["model_id"]]
            after = http.post(f"/models/{first['model_id']}/detect",
                              files={"image": ("q.png", image, "image/png")}).json()
            assert after["score"] == before["score"] and after["label"] == before["label"]
    finally:
        proc.terminate()
        proc.wait(30)


def test_a_model_of_a_failed_job_is_quarantined_at_start(tmp_path):
    """The start-up rule: a model directory whose job did not succeed is moved aside."""
    import json

    from service.domain.jobs import JobManager, JobRecord, JobStore
    from service.domain.registry import ModelRegistry
    from service.main import reconcile
    from tests.service.helpers import settings

    s = settings(tmp_path)
    store = JobStore(s.job_dir)
    store.prepare()
    store.save(JobRecord(id="j1", product="p", model_id="m1", version=1, views=4,
                         source="archive", config={}, train_config={}, status="failed"))
    for mid, meta in (("m1", {"job_id": "j1"}), ("hand", {})):
        d = s.model_dir / mid
        d.mkdir(parents=True)
        (d / "model.json").write_text(json.dumps(meta))
        (d / "cloud.ply").write_bytes(b"")
        (d / "views.json").write_text("[]")
    registry = ModelRegistry(s.model_dir)
    registry.scan()
    manager = JobManager(s, store, on_model=lambda m: None, next_model_version=lambda p: 1)
    manager.start()
    try:
        assert reconcile(registry, manager, s) == 1
    finally:
        manager.stop()
    assert [e.id for e in registry.list()] == ["hand"]
    assert not (s.model_dir / "m1").exists()
    assert any((s.job_dir / "quarantine").iterdir())
