"""The rasterizer's speed and memory on a compact object-centred scene
(``splatpose bench raster``)."""

from __future__ import annotations

import json
import math
import os
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable

import torch

from ..geometry.camera import Camera
from ..splat.cloud import GaussianCloud
from ..splat.raster import render

RASTER_SIZES = (64, 128, 200, 400)
RASTER_COUNTS = (2_000, 10_000, 30_000, 100_000)


def raster_scene(n: int, seed: int = 0):
    """A compact object near the origin, as a trained model of it with ``n`` Gaussians would
    look: 70% of the Gaussians on a bumpy unit sphere, 30% inside; standard deviations
    around ``0.012 sqrt(10k / n)`` (the same coverage, a few layers deep, whatever ``n``:
    about 1 px at 400 px from distance 4 for 30k, 1.6 px for 10k), somewhat anisotropic,
    opacities spread over (0, 1) with many nearly opaque."""
    g = torch.Generator().manual_seed(seed)
    n_surf = int(0.7 * n)
    d = torch.randn(n_surf, 3, generator=g)
    surf = d / d.norm(dim=1, keepdim=True) * (1 + 0.05 * torch.randn(n_surf, 1, generator=g))
    inner = (torch.rand(n - n_surf, 3, generator=g) - 0.5) * 1.2
    means = torch.cat([surf, inner])
    log_scales = math.log(0.012 * math.sqrt(1e4 / n)) + 0.3 * torch.randn(n, 3, generator=g)
    quats = torch.randn(n, 4, generator=g)
    logits = 0.5 + 1.5 * torch.randn(n, generator=g)
    colors = torch.randn(n, 3, generator=g)
    return GaussianCloud(means, log_scales, quats, logits, colors)


def raster_camera(size: int):
    eye = torch.tensor([1.0, -1.5, -3.5])
    eye = eye / eye.norm() * 4.0
    return Camera.look_at(eye, [0.0, 0.0, 0.0], [0.0, -1.0, 0.0], math.radians(40), size, size)


def status_mb(field: str, pid: int | str = "self") -> float | None:
    """``VmHWM`` (peak) or ``VmRSS`` (current) resident memory of a process from /proc, in
    MB; ``None`` where there is no /proc."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def _reset_peak_rss() -> bool:
    """Reset the kernel's peak-RSS mark (Linux: ``5`` to /proc/self/clear_refs)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _peak_rss_mb() -> float:
    hwm = status_mb("VmHWM")
    if hwm is not None:
        return hwm
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / 1024.0 if sys.platform != "darwin" else rss / 2**20


def time_case(size: int, count: int, runs: int, backend: str, device: str) -> dict:
    cam = raster_camera(size).to(device)
    cloud = raster_scene(count).to(device)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)

    def forward():
        with torch.no_grad():
            render(cloud, cam, backend=backend)

    grad_cloud = cloud.map(lambda t: t.clone().requires_grad_())

    def forward_backward():
        out = render(grad_cloud, cam, backend=backend)
        (out.image - 0.5).abs().mean().backward()
        for t in grad_cloud.tensors().values():
            t.grad = None

    def median_ms(fn):
        fn()  # warm-up
        sync()
        times = []
        for _ in range(max(1, runs)):
            t0 = time.perf_counter()
            fn()
            sync()
            times.append(time.perf_counter() - t0)
        return round(1000 * statistics.median(times), 2)

    # the peak over this case alone where Linux lets the mark be reset, else the process's
    reset = _reset_peak_rss()
    rss0 = status_mb("VmRSS") if reset else _peak_rss_mb()
    case = {"width": size, "height": size, "gaussians": count,
            "forward_ms": median_ms(forward), "forward_backward_ms": median_ms(forward_backward)}
    case["peak_rss_mb"] = round(_peak_rss_mb(), 1)
    case["_rss_before_mb"] = round(rss0, 1)
    case["_reset"] = reset
    return case


def _case_in_subprocess(size, count, runs, backend, device, threads, omp_passive) -> dict:
    code = (f"import json, sys, torch; torch.set_num_threads({threads}); "
            f"from core.evaluation.bench_raster import time_case; "
            f"print(json.dumps(time_case({size}, {count}, {runs}, {backend!r}, {device!r})))")
    env = dict(os.environ)
    if omp_passive:
        env["OMP_WAIT_POLICY"] = "PASSIVE"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env)
    if proc.returncode != 0:
        raise RuntimeError(f"raster case {size}px x {count} failed:\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def bench_raster(sizes: list[int], counts: list[int], *, runs: int = 5, backend: str = "torch",
                 device: str = "cpu", threads: int = 2, in_process: bool = False,
                 omp_passive: bool = False, log: Callable[[str], None] | None = None) -> dict:
    """Median forward and forward+backward times and the peak RSS of each (size, count)
    case, each in a fresh subprocess unless ``in_process``."""
    torch.set_num_threads(threads)
    cases, baseline, reset = [], None, False
    for size in sizes:
        for count in counts:
            if in_process:
                case = time_case(size, count, runs, backend, device)
                if not case["_reset"]:  # a monotone process peak: report the growth
                    case["peak_rss_mb"] = round(max(0.0, case["peak_rss_mb"]
                                                    - case["_rss_before_mb"]), 1)
            else:
                case = _case_in_subprocess(size, count, runs, backend, device, threads,
                                           omp_passive)
            before = case.pop("_rss_before_mb")
            reset = case.pop("_reset")
            baseline = before if baseline is None else min(baseline, before)
            cases.append(case)
            if log:
                log(f"{size:>5}x{size:<5} {count:>8}  forward {case['forward_ms']:>9.2f} ms"
                    f"  forward+backward {case['forward_backward_ms']:>9.2f} ms"
                    f"  peak RSS {case['peak_rss_mb']:>8.1f} MB")
    return {"cases": cases, "threads": threads, "runs": runs, "backend": backend,
            "device": device,
            "peak_rss": ("peak resident memory of the process during the case (Linux "
                         "VmHWM, reset before the case), baseline included"
                         if reset else "growth of the process's peak RSS during the case"
                         if in_process else "peak RSS of a fresh process per case"),
            "baseline_rss_mb": baseline,
            "omp_wait_policy": ("PASSIVE" if omp_passive and not in_process
                                else os.environ.get("OMP_WAIT_POLICY", "default")),
            "load_average_1min": round(os.getloadavg()[0], 2)}
