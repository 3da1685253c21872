"""The model store under a memory bound (``splatpose bench store``): ``products`` copies of
one model (hard links) in a store, a registry that keeps at most ``max_loaded`` detectors,
every product loaded once in turn and detections spread over all of them (each a load
when there are more products than the bound: the worst case), then detections over as
many products as fit (every one a hit). Reports this process's resident memory along the
way, the memory per loaded model, the load time and the detection rate."""

from __future__ import annotations

import os
import shutil
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from core.evaluation.bench_raster import status_mb
from core.io.images import decode_image

from .domain.registry import ModelRegistry


def _linked_copies(model: Path, root: Path, n: int) -> list[str]:
    ids = [f"p{i:04d}" for i in range(n)]
    for mid in ids:
        shutil.copytree(model, root / mid, copy_function=os.link)
    return ids


def bench_store(model: str | Path, image: bytes, *, products: int = 200, max_loaded: int = 20,
                detections: int = 40, threads: int | None = None,
                log: Callable[[str], None] | None = None) -> dict:
    import torch

    if threads:
        torch.set_num_threads(threads)
    work = Path(tempfile.mkdtemp(prefix="splatpose-store-"))
    try:
        ids = _linked_copies(Path(model), work, products)
        reg = ModelRegistry(work, max_models=max_loaded)
        reg.scan()
        query = decode_image(image)
        rss = {"start": status_mb("VmRSS")}
        loads, peak = [], rss["start"] or 0.0
        for k, mid in enumerate(ids):  # every product once: loads and evictions
            t0 = time.perf_counter()
            reg.detector(reg.get(mid))
            loads.append(time.perf_counter() - t0)
            now = status_mb("VmRSS") or 0.0
            peak = max(peak, now)
            if k == 0:
                rss["one_loaded"] = now
            if k == max_loaded - 1:
                rss["bound_reached"] = now
            if log and (k + 1) % 20 == 0:
                log(f"loaded {k + 1}/{products}: {reg.loaded_count()} in memory, RSS {now:.0f} MB")
        rss["after_all_loaded"] = status_mb("VmRSS")
        cold = []
        stride = max(1, products // max(detections, 1))
        for k in range(detections):  # spread over the products: each detection loads
            entry = reg.get(ids[(k * stride) % products])
            t0 = time.perf_counter()
            det = reg.detector(entry)
            det.detect(query)
            cold.append(time.perf_counter() - t0)
            peak = max(peak, status_mb("VmRSS") or 0.0)
        hot = []
        for k in range(detections):  # over the loaded ones only: every detection a hit
            entry = reg.get(reg.loaded_ids()[k % reg.loaded_count()])
            t0 = time.perf_counter()
            reg.detector(entry).detect(query)
            hot.append(time.perf_counter() - t0)
        rss["end"] = status_mb("VmRSS")
        rss["peak"] = max(peak, status_mb("VmHWM") or 0.0)
        per_model = None
        if rss.get("bound_reached") and rss.get("one_loaded") and max_loaded > 1:
            per_model = (rss["bound_reached"] - rss["one_loaded"]) / (max_loaded - 1)
        cores = threads or torch.get_num_threads()
        hot_s = statistics.median(hot) if hot else float("nan")
        return {"products": products, "max_loaded": max_loaded, "loaded_at_end": reg.loaded_count(),
                "evictions": reg.evictions, "rss_mb": rss, "rss_per_loaded_model_mb": per_model,
                "tensor_mb_per_model": reg.loaded_mb() / max(reg.loaded_count(), 1),
                "load_s_median": statistics.median(loads), "detect_cold_s_median":
                statistics.median(cold) if cold else None, "detect_hot_s_median": hot_s,
                "threads": cores, "detections_per_s_per_core": 1.0 / hot_s / cores}
    finally:
        shutil.rmtree(work, ignore_errors=True)
