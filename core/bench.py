"""Command-line benchmarks: ``splatpose bench <name>``.

``raster``: the rasterizer's speed on a compact object-centred scene (``core.raster``).
``mad``: train and evaluate every class of a MAD-layout root (``core.bench_mad``).
Further benchmarks add a function and an entry in ``BENCHMARKS``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import statistics
import subprocess
import sys
import time

import torch

RASTER_SIZES = (64, 128, 200, 400)
RASTER_COUNTS = (2_000, 10_000, 30_000, 100_000)


def _ints(text: str) -> list[int]:
    return [int(float(t)) for t in text.replace(",", " ").split()]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("benchmark", choices=sorted(BENCHMARKS), help="which benchmark")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--runs", type=int, default=5,
                        help="timed runs per case, after one warm-up (median reported)")
    parser.add_argument("--bench-threads", dest="bench_threads", type=int, default=2,
                        help="torch threads while timing (default 2)")
    g = parser.add_argument_group("raster")
    g.add_argument("--sizes", type=_ints, default=list(RASTER_SIZES),
                   help="square image sizes in pixels, e.g. '64,128' (default 64,128,200,400)")
    g.add_argument("--counts", type=_ints, default=list(RASTER_COUNTS),
                   help="numbers of Gaussians, e.g. '2000,10000' (default 2k,10k,30k,100k)")
    g.add_argument("--backend", default="torch", help="rasterizer backend (default torch)")
    g.add_argument("--device", default="cpu", help="device (default cpu)")
    g.add_argument("--omp-passive", action="store_true",
                   help="run the cases with OMP_WAIT_POLICY=PASSIVE (OpenMP threads sleep "
                        "instead of spinning while they wait: far faster when other processes "
                        "compete for the cores; needs the default subprocess per case)")
    g.add_argument("--in-process", action="store_true",
                   help="run every case in this process (faster; later cases reuse memory the "
                        "allocator kept). By default each case runs in a fresh subprocess. "
                        "peak_rss_mb: on Linux the peak resident memory of the process during "
                        "the case alone (VmHWM reset through /proc/self/clear_refs before it; "
                        "'baseline_rss_mb' is the resident memory before, interpreter and "
                        "torch included); elsewhere the subprocess's whole peak, or in-process "
                        "the growth of the peak during the case")


    from .bench_mad import add_mad_arguments
    add_mad_arguments(parser)


def run(args: argparse.Namespace) -> int:
    return BENCHMARKS[args.benchmark](args)


# --- raster ------------------------------------------------------------------------------
def raster_scene(n: int, seed: int = 0):
    """A compact object near the origin, as a trained model of it with ``n`` Gaussians would
    look: 70% of the Gaussians on a bumpy unit sphere, 30% inside; standard deviations
    around ``0.012 sqrt(10k / n)`` (the same coverage, a few layers deep, whatever ``n``:
    about 1 px at 400 px from distance 4 for 30k, 1.6 px for 10k), somewhat anisotropic,
    opacities spread over (0, 1) with many nearly opaque."""
    from .gaussians import GaussianCloud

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
    from .camera import Camera

    eye = torch.tensor([1.0, -1.5, -3.5])
    eye = eye / eye.norm() * 4.0
    return Camera.look_at(eye, [0.0, 0.0, 0.0], [0.0, -1.0, 0.0], math.radians(40), size, size)


def _status_mb(field: str) -> float | None:
    """``VmHWM`` (peak) or ``VmRSS`` (current) resident memory from /proc, in MB."""
    try:
        with open("/proc/self/status") as f:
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
    hwm = _status_mb("VmHWM")
    if hwm is not None:
        return hwm
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / 1024.0 if sys.platform != "darwin" else rss / 2**20


def _time_case(size: int, count: int, runs: int, backend: str, device: str) -> dict:
    from .raster import render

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
    rss0 = _status_mb("VmRSS") if reset else _peak_rss_mb()
    case = {"width": size, "height": size, "gaussians": count,
            "forward_ms": median_ms(forward), "forward_backward_ms": median_ms(forward_backward)}
    case["peak_rss_mb"] = round(_peak_rss_mb(), 1)
    case["_rss_before_mb"] = round(rss0, 1)
    case["_reset"] = reset
    return case


def _case_in_subprocess(size, count, runs, backend, device, threads, omp_passive) -> dict:
    code = ("import json, sys, torch; torch.set_num_threads(%d); from core.bench import "
            "_time_case; print(json.dumps(_time_case(%d, %d, %d, %r, %r)))"
            % (threads, size, count, runs, backend, device))
    env = dict(os.environ)
    if omp_passive:
        env["OMP_WAIT_POLICY"] = "PASSIVE"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env)
    if proc.returncode != 0:
        raise RuntimeError(f"raster case {size}px x {count} failed:\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def bench_raster(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.bench_threads)
    cases, baseline = [], None
    for size in args.sizes:
        for count in args.counts:
            if args.in_process:
                case = _time_case(size, count, args.runs, args.backend, args.device)
                if not case["_reset"]:  # a monotone process peak: report the growth
                    case["peak_rss_mb"] = round(max(0.0, case["peak_rss_mb"]
                                                    - case["_rss_before_mb"]), 1)
            else:
                case = _case_in_subprocess(size, count, args.runs, args.backend, args.device,
                                           args.bench_threads, args.omp_passive)
            before = case.pop("_rss_before_mb")
            reset = case.pop("_reset")
            baseline = before if baseline is None else min(baseline, before)
            cases.append(case)
            if not args.json:
                print(f"{size:>5}x{size:<5} {count:>8}  forward {case['forward_ms']:>9.2f} ms"
                      f"  forward+backward {case['forward_backward_ms']:>9.2f} ms"
                      f"  peak RSS {case['peak_rss_mb']:>8.1f} MB", flush=True)
    result = {"cases": cases, "threads": args.bench_threads, "runs": args.runs,
              "backend": args.backend, "device": args.device,
              "peak_rss": ("peak resident memory of the process during the case (Linux "
                           "VmHWM, reset before the case), baseline included"
                           if reset else "growth of the process's peak RSS during the case"
                           if args.in_process else "peak RSS of a fresh process per case"),
              "baseline_rss_mb": baseline,
              "omp_wait_policy": ("PASSIVE" if args.omp_passive and not args.in_process
                                  else os.environ.get("OMP_WAIT_POLICY", "default")),
              "load_average_1min": round(os.getloadavg()[0], 2)}
    if args.json:
        print(json.dumps(result))
    return 0


def bench_mad(args: argparse.Namespace) -> int:
    from .bench_mad import bench_mad as run_mad
    return run_mad(args)


BENCHMARKS = {"raster": bench_raster, "mad": bench_mad}
