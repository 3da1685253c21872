"""``splatpose demo``: the whole service in a few minutes, through its HTTP API.

1. generates a product (a procedural brick creature, :mod:`core.synth`) with defect-free
   training views and test images with 3D defects;
2. uploads it as a zip to ``POST /models`` and follows the training job;
3. inspects a good and a defective test image (poses unknown to the service) and prints
   the answers, with the error of the estimated pose against the true one.

It talks to the service at ``--url``; when nothing answers there it starts one
(``splatpose serve``, in a child process, over a temporary store) and stops it at the end;
the temporary folder is removed unless ``--workdir`` names one to keep.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path
from urllib.parse import urlparse

from ..main import UserError, positive_int


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--url", default="http://127.0.0.1:8000", help="the service")
    p.add_argument("--no-start", action="store_true",
                   help="fail instead of starting a service when none answers at --url")
    p.add_argument("--class-index", type=int, default=4,
                   help="which synthetic creature (default 4: its missing brick covers 60 px at 96 px)")
    p.add_argument("--size", type=positive_int, default=96, help="image size (pixels)")
    p.add_argument("--views", type=positive_int, default=105, help="about this many training views")
    p.add_argument("--iterations", type=positive_int, default=1500, help="training iterations")
    p.add_argument("--defect", default="Missing", choices=["Burrs", "Missing", "Stains"])
    p.add_argument("--workdir", help="keep the generated data here (default: a temp dir)")
    p.add_argument("--timeout", type=float, default=1800, help="give up after (seconds)")


def run(args: argparse.Namespace) -> int:
    import httpx

    server = None
    work = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="splatpose-demo-"))
    url = args.url.rstrip("/")
    try:
        if not _answers(url):
            if args.no_start:
                raise UserError(f"no service answers at {url}")
            server, url = start_server(url, work)
        with httpx.Client(base_url=url, timeout=600) as http:
            wait_ready(http, args.timeout)
            code = _demo(http, args, work)
        if server is None:
            print(f"the API is described at {url}/docs")
        else:
            print("the demo's service has been stopped; `splatpose serve` runs one "
                  "(API description at /docs)")
        return code
    finally:
        if server is not None:
            server.terminate()
            try:
                server.wait(30)
            except subprocess.TimeoutExpired:
                server.kill()
        if not args.workdir:  # a temporary folder of our own
            shutil.rmtree(work, ignore_errors=True)


def _answers(url: str) -> bool:
    import httpx

    try:
        return httpx.get(f"{url}/v2/health/live", timeout=2).status_code == 200
    except httpx.HTTPError:
        return False


def start_server(url: str, work: Path):
    """``splatpose serve`` in a child process over ``work``'s stores, at ``url``'s host and
    port (a free port when that one is taken); returns the process and its URL."""
    parsed = urlparse(url)
    host = parsed.hostname or "127.0.0.1"
    port = parsed.port or 8000
    if not _port_free(host, port):  # something else holds the port: take a free one
        with socket.socket() as s:
            s.bind((host, 0))
            port = s.getsockname()[1]
    cmd = [sys.executable, "-m", "cli.main", "serve", "--host", host, "--port", str(port),
           "--model-dir", str(work / "models"), "--job-dir", str(work / "jobs"),
           "--log-level", "warning"]
    print(f"starting the service: {' '.join(cmd[2:])}")
    proc = subprocess.Popen(cmd, env={**os.environ})
    return proc, f"http://{host}:{port}"


def _port_free(host: str, port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def wait_ready(http, timeout: float) -> None:
    """Poll ``/v2/health/ready`` until it answers 200 (``UserError`` after ``timeout``)."""
    import httpx

    deadline = time.monotonic() + min(timeout, 120)
    while True:
        try:
            if http.get("/v2/health/ready").status_code == 200:
                return
        except httpx.HTTPError:
            pass
        if time.monotonic() > deadline:
            raise UserError("the service did not become ready in time")
        time.sleep(0.5)


def _zip(folder: Path) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                zf.write(p, f"{folder.name}/{p.relative_to(folder).as_posix()}")
    return buf.getvalue()


def _demo(http, args: argparse.Namespace, work: Path) -> int:
    import torch

    from core.geometry import Camera, pose_errors
    from core.synth import SynthConfig, class_name, generate_class

    t0 = time.monotonic()
    config = SynthConfig.cpu(size=args.size, train_views=args.views, test_per_type=1,
                             types=(args.defect,))
    root = work / "data" / class_name(args.class_index)
    if not (root / "transforms.json").is_file():
        print(f"generating a product: {args.size} px, about {args.views} views ...")
        root = generate_class(work / "data", args.class_index, seed=0, config=config,
                              overwrite=True)
    print(f"product data in {root}")

    product = f"demo-{root.name.lower()}"
    r = http.post("/models", files={"archive": (f"{root.name}.zip", _zip(root),
                                                "application/zip")},
                  data={"product": product, "size": str(args.size),
                        "iterations": str(args.iterations)})
    if r.status_code == 409:  # a demo job for this product is already running: follow it
        job_id = r.json()["job_id"]
    elif r.status_code != 202:
        print(f"POST /models: {r.status_code} {r.text}", file=sys.stderr)
        return 1
    else:
        job_id = r.json()["id"]
    print(f"POST /models -> {r.status_code}, job {job_id} ({r.headers.get('location')})")

    last = (None, -1.0)
    while True:
        job = http.get(f"/jobs/{job_id}").json()
        psnr = f", held-out PSNR {job['holdout_psnr']:.1f} dB" if job["holdout_psnr"] else ""
        eta = f", ETA {job['eta_s']:.0f} s" if job.get("eta_s") and job["status"] == "running" else ""
        if job["stage"] != last[0] or job["progress"] >= last[1] + 0.1:
            print(f"  job {job['status']}: {job['stage']} {100 * job['progress']:.0f}% "
                  f"(iteration {job['iteration']}/{job['iterations']}{psnr}{eta})", flush=True)
            last = (job["stage"], job["progress"])
        if job["status"] not in ("pending", "running"):
            break
        if time.monotonic() - t0 > args.timeout:
            print("timed out", file=sys.stderr)
            return 1
        time.sleep(1.0)
    if job["status"] != "succeeded":
        print(f"training {job['status']}: {job.get('error')}", file=sys.stderr)
        return 1
    model = http.get(f"/models/{job['model_id']}").json()
    th = model["thresholds"]
    print(f"model {model['id']}: {model['product']} v{model['version']}, "
          f"{model['gaussians']} Gaussians, held-out PSNR {model['training_psnr']:.1f} dB, "
          f"image threshold {th['image_threshold']:.4g}")

    verdicts = []
    truth = json.loads((root / "test_poses.json").read_text())
    poses = {f["file_path"]: f["transform_matrix"] for f in truth["frames"]}
    for name in ("test/good/0.png", f"test/{args.defect}/0.png"):
        data = (root / name).read_bytes()
        r = http.post(f"/models/{model['id']}/detect", files={"image": (Path(name).name, data,
                                                                        "image/png")},
                      params={"include_map": "false"})
        if r.status_code != 200:
            print(f"detect {name}: {r.status_code} {r.text}", file=sys.stderr)
            return 1
        d = r.json()
        true_c2w = Camera.from_nerf(torch.tensor(poses[name]), truth["camera_angle_x"],
                                    args.size, args.size).cam_to_world
        rot, trans = pose_errors(torch.tensor(d["pose"]["cam_to_world"]), true_c2w)
        expected = "defect-free" if "/good/" in name else f"defect: {args.defect}"
        print(f"\n{name} ({expected})")
        print(f"  label {d['label']}, score {d['score']:.4g} (normalised "
              f"{d['normalized_score']:.3f}), {100 * d['anomalous_fraction']:.1f}% of the "
              f"pixels in the mask")
        print(f"  pose: camera at {_fmt(d['pose']['translation'])}, quaternion (wxyz) "
              f"{_fmt(d['pose']['quaternion_wxyz'])}; error {math.degrees(rot):.1f} deg, "
              f"{trans:.3f} units")
        print("  time: " + ", ".join(f"{k} {1000 * v:.0f} ms" for k, v in d["timings"].items()))
        verdicts.append((name, "normal" if "/good/" in name else "anomalous", d["label"]))
    ok, lines = verdict_check(verdicts)
    print()
    for line in lines:
        print(line)
    print(f"\ndone in {time.monotonic() - t0:.0f} s")
    return 0 if ok else 1


def verdict_check(verdicts: list[tuple[str, str, str]]) -> tuple[bool, list[str]]:
    """The demo's self-check: ``(image, expected label, label)`` each; all must match."""
    lines, ok = [], True
    for name, want, got in verdicts:
        if got == want:
            lines.append(f"verdict OK: {name} is {got}")
        else:
            ok = False
            lines.append(f"verdict WRONG: {name} should be {want} but the service said {got}")
    lines.append("the demo's verdicts are right" if ok else
                 "the demo's verdicts are WRONG: the model does not tell these parts apart")
    return ok, lines


def _fmt(values) -> str:
    return "[" + ", ".join(f"{v:.3f}" for v in values) + "]"
