"""A bounded load test of a running service on loopback (``splatpose bench load``): N
clients post one image to ``POST /models/{id}/detect`` for a fixed time, round after
round; per round it reports detections per second, p50/p95 latency of the answered
requests, the count of each status code and the server's resident memory at the start
and end of the round (from ``/proc/<pid>/status``)."""

from __future__ import annotations

import ipaddress
import statistics
import threading
import time
from collections import Counter
from urllib.parse import urlparse

import httpx

from core.evaluation.bench_raster import status_mb


def rss_mb(pid: int) -> float | None:
    """Resident memory of process ``pid`` in MB (Linux), else ``None``."""
    return status_mb("VmRSS", pid)


def check_loopback(url: str) -> None:
    """Load goes to this machine only: ``ValueError`` for any other host."""
    host = urlparse(url).hostname or ""
    try:
        ok = host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        ok = False
    if not ok:
        raise ValueError(f"{url}: the load test only targets loopback addresses")


def load_round(url: str, model_id: str, image: bytes, *, clients: int, seconds: float,
               pid: int | None = None, timeout: float = 120.0) -> dict:
    """One round: ``clients`` threads post ``image`` for ``seconds`` (requests already
    sent are awaited, at most ``timeout``)."""
    check_loopback(url)
    codes: Counter = Counter()
    latencies: list[float] = []
    lock = threading.Lock()
    stop_at = time.monotonic() + seconds

    def client() -> None:
        with httpx.Client(base_url=url, timeout=timeout) as http:
            while time.monotonic() < stop_at:
                t0 = time.perf_counter()
                try:
                    r = http.post(f"/models/{model_id}/detect",
                                  files={"image": ("q.png", image, "image/png")},
                                  params={"include_map": "false"})
                    code = str(r.status_code)
                except httpx.HTTPError as exc:
                    code = type(exc).__name__
                dt = time.perf_counter() - t0
                with lock:
                    codes[code] += 1
                    if code == "200":
                        latencies.append(dt)

    rss_start = rss_mb(pid) if pid else None
    t0 = time.perf_counter()
    threads = [threading.Thread(target=client, daemon=True) for _ in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    lat = sorted(latencies)
    return {"clients": clients, "seconds": round(wall, 1),
            "detections_per_second": round(len(lat) / wall, 3),
            "p50_s": round(statistics.median(lat), 3) if lat else None,
            "p95_s": round(lat[min(len(lat) - 1, int(0.95 * len(lat)))], 3) if lat else None,
            "status_counts": dict(sorted(codes.items())),
            "rss_start_mb": None if rss_start is None else round(rss_start, 1),
            "rss_end_mb": None if pid is None else round(rss_mb(pid) or 0.0, 1)}


def peak_mb(pid: int) -> float | None:
    """The peak resident memory of ``pid`` since its mark was last reset (Linux VmHWM)."""
    return status_mb("VmHWM", pid)


def reset_peak(pid: int) -> bool:
    """Reset the kernel's peak-RSS mark of ``pid`` (``5`` to /proc/PID/clear_refs)."""
    try:
        with open(f"/proc/{pid}/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def request_peaks(url: str, pid: int, requests: dict[str, dict]) -> dict[str, dict]:
    """For each named request (``httpx.Client.request`` keyword arguments), the server's
    status code and its peak RSS while answering it (the mark reset before each)."""
    check_loopback(url)
    out = {}
    with httpx.Client(base_url=url, timeout=600) as http:
        for name, kwargs in requests.items():
            time.sleep(0.5)  # let the previous request's memory settle
            reset_peak(pid)
            start = rss_mb(pid)
            r = http.request(**kwargs)
            time.sleep(0.5)  # work that outlives the answer (a staged upload's cleanup)
            out[name] = {"status": r.status_code, "rss_before_mb": round(start or 0, 1),
                         "peak_mb": round(peak_mb(pid) or 0, 1)}
    return out
