"""Helpers of the service's tests: settings over a temporary store, the app's client, and
checks of problem documents."""

from __future__ import annotations

import base64
import io
import json
import os
import socket
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import cv2
import httpx
import numpy as np
from fastapi.testclient import TestClient

from service.main import create_app
from service.settings import Settings

TRAIN = {"size": "32", "iterations": "30", "max_gaussians": "1000"}


def settings(root: Path, **kw) -> Settings:
    base = dict(model_dir=root / "models", job_dir=root / "jobs", preload=False,
                train_threads=1, cancel_grace_s=20.0)
    base.update(kw)
    return Settings(**base)


def client(root: Path, **kw) -> TestClient:
    return TestClient(create_app(settings(root, **kw)))


def is_problem(r: httpx.Response, status: int) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json"), r.headers
    assert r.headers.get("x-request-id")
    body = r.json()
    assert body["status"] == status and body["detail"] and body["title"], body
    assert body["request_id"] == r.headers["x-request-id"]
    return body


def image_parts(cls: Path, names: list[str] | None = None) -> list:
    paths = sorted((cls / "train" / "good").glob("*.png"))
    return [("images", (p.name, p.read_bytes(), "image/png")) for p in paths
            if names is None or p.name in names]


def transforms_part(meta: dict | bytes) -> tuple:
    raw = meta if isinstance(meta, bytes) else json.dumps(meta).encode()
    return ("transforms", ("transforms.json", raw, "application/json"))


def upload(c: TestClient, cls: Path, product: str | None = "gear", views: int | None = None,
           transforms_as_text: bool = False, **extra):
    """POST /models with the class's training images and poses (the first ``views``)."""
    data = {**TRAIN, **({"product": product} if product else {}), **extra}
    meta = json.loads((cls / "transforms.json").read_text())
    meta["frames"] = meta["frames"][:views]
    names = [Path(f["file_path"]).name for f in meta["frames"]]
    files = image_parts(cls, names)
    if transforms_as_text:
        data["transforms"] = json.dumps(meta)
    else:
        files.append(transforms_part(meta))
    return c.post("/models", files=files, data=data)


def wait_job(c: TestClient, job_id: str, timeout: float = 120.0, until=None) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = c.get(f"/jobs/{job_id}").json()
        if (until or (lambda j: j["status"] not in ("pending", "running")))(job):
            return job
        time.sleep(0.2)
    raise AssertionError(f"job {job_id} did not finish: {job}")


def zip_bytes(folder: Path, top: str | None = None) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                zf.write(p, f"{top or folder.name}/{p.relative_to(folder).as_posix()}")
    return buf.getvalue()


def png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def decode_png(b64: str) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(base64.b64decode(b64), np.uint8), cv2.IMREAD_UNCHANGED)




def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve(root: Path, env: dict | None = None, timeout: float = 90
          ) -> tuple[subprocess.Popen, str]:
    """``splatpose serve`` over ``root/models`` and ``root/jobs`` on a free loopback port,
    once ready; ``env``: more environment (``SPLATPOSE_*`` settings)."""
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "cli.main", "serve", "--port", str(port),
                             "--model-dir", str(root / "models"), "--job-dir",
                             str(root / "jobs"), "--log-level", "warning"],
                            env={**os.environ, "SPLATPOSE_TRAIN_THREADS": "1", **(env or {})})
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"the server exited with {proc.returncode}")
        try:
            if httpx.get(f"{url}/v2/health/ready", timeout=1).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            pass
        time.sleep(0.3)
    proc.kill()
    raise AssertionError("the server did not become ready")
