"""``splatpose bench raster|mad``: the benchmarks of :mod:`core.evaluation`.

``raster``: the rasterizer's speed and memory on a compact object-centred scene.
``mad``: train and evaluate every class of a MAD-layout root; the MAD-style table.
``load``: clients hammering ``POST /detect`` of a service on loopback, round after round.
``store``: a store of many products under a memory bound (:mod:`service.storebench`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from core.evaluation.bench_mad import bench_mad, markdown_table
from core.evaluation.bench_raster import RASTER_COUNTS, RASTER_SIZES, bench_raster
from core.io.jsonio import json_text
from core.training import TrainConfig

from ..main import UserError, positive_int
from .eval import log


def _ints(text: str) -> list[int]:
    try:
        values = [int(float(t)) for t in text.replace(",", " ").split()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers like '64,128', got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected positive numbers, got {text!r}")
    return values


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("benchmark", choices=["raster", "mad", "load", "store"],
                        help="which benchmark")
    parser.add_argument("--json", action="store_true", help="raster: print one JSON object")
    g = parser.add_argument_group("raster")
    g.add_argument("--runs", type=positive_int, default=5,
                   help="timed runs per case, after one warm-up (median reported)")
    g.add_argument("--bench-threads", dest="bench_threads", type=positive_int, default=2,
                   help="torch threads while timing (default 2)")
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
    m = parser.add_argument_group("mad")
    m.add_argument("data_root", nargs="?", help="mad: a folder of MAD-layout classes")
    m.add_argument("--preset", default="cpu", choices=["cpu", "paper"], help="mad: training preset")
    m.add_argument("--iterations", type=positive_int, help="mad: override the preset's iterations")
    m.add_argument("--limit", type=positive_int, help="mad: test images per class (evenly spaced)")
    m.add_argument("--models-dir", help="mad: where to write models (default DATA_ROOT-models)")
    m.add_argument("--reuse", action="store_true", help="mad: reuse models already trained there")
    m.add_argument("--quiet", action="store_true", help="mad: no per-image lines")
    ld = parser.add_argument_group("load")
    ld.add_argument("--model-dir", dest="load_model", help="load: a model directory; a service "
                    "is started on a free loopback port over a temporary copy of it")
    ld.add_argument("--image", help="load: the PNG every client sends")
    ld.add_argument("--clients", type=positive_int, default=32, help="load: concurrent clients")
    ld.add_argument("--seconds", type=positive_int, default=60, help="load: length of a round")
    ld.add_argument("--rounds", type=positive_int, default=3, help="load: rounds, one after another")
    ld.add_argument("--url", help="load: an already running service (loopback) instead")
    ld.add_argument("--model-id", help="load: with --url, the model to detect with")
    ld.add_argument("--pid", type=positive_int, help="load: with --url, the server's pid (for RSS)")
    st = parser.add_argument_group("store (also --model-dir, --image)")
    st.add_argument("--products", type=positive_int, default=200,
                    help="store: copies of the model in the store")
    st.add_argument("--max-loaded", type=positive_int, default=20,
                    help="store: most detectors in memory")
    st.add_argument("--detections", type=positive_int, default=40,
                    help="store: detections spread over all products, then as many on the "
                         "loaded ones")


def run(args: argparse.Namespace) -> int:
    if args.benchmark == "raster":
        result = bench_raster(args.sizes, args.counts, runs=args.runs, backend=args.backend,
                              device=args.device, threads=args.bench_threads,
                              in_process=args.in_process, omp_passive=args.omp_passive,
                              log=None if args.json else lambda s: print(s, flush=True))
        if args.json:
            print(json_text(result))
        return 0
    if args.benchmark == "load":
        return _load(args)
    if args.benchmark == "store":
        from service.storebench import bench_store

        if not args.load_model or not args.image:
            raise UserError("bench store needs --model-dir MODEL and --image PNG")
        result = bench_store(args.load_model, Path(args.image).read_bytes(),
                             products=args.products, max_loaded=args.max_loaded,
                             detections=args.detections, threads=args.bench_threads, log=log)
        print(json_text(result))
        return 0
    if not args.data_root:
        raise UserError("bench mad needs DATA_ROOT, a folder of MAD-layout classes")
    root = Path(args.data_root)
    models = Path(args.models_dir) if args.models_dir else root.parent / f"{root.name}-models"
    config = TrainConfig.preset(args.preset, iterations=args.iterations)
    result = bench_mad(root, models, config, limit=args.limit, reuse=args.reuse, log=log,
                       log_images=not args.quiet)
    print(markdown_table(result["classes"], result["mean"]))
    print(json_text({"preset": args.preset, **result}))
    return 0


def _load(args: argparse.Namespace) -> int:
    import shutil
    import tempfile

    from service.loadtest import load_round

    if not args.image:
        raise UserError("bench load needs --image PNG")
    image = Path(args.image).read_bytes()
    if args.url:
        if not args.model_id:
            raise UserError("bench load --url needs --model-id")
        url, model_id, pid, server, work = args.url.rstrip("/"), args.model_id, args.pid, None, None
    else:
        if not args.load_model:
            raise UserError("bench load needs --model-dir (or --url with --model-id)")
        from .demo import start_server, wait_ready

        work = Path(tempfile.mkdtemp(prefix="splatpose-load-"))
        model_id = Path(args.load_model).resolve().name
        shutil.copytree(args.load_model, work / "models" / model_id)
        server, url = start_server("http://127.0.0.1:0", work)
        pid = server.pid
    try:
        if server is not None:
            import httpx

            with httpx.Client(base_url=url, timeout=30) as http:
                wait_ready(http, 120)
        rounds = []
        for k in range(args.rounds):
            r = load_round(url, model_id, image, clients=args.clients, seconds=args.seconds,
                           pid=pid)
            rounds.append(r)
            log(f"round {k + 1}/{args.rounds}: {json_text(r)}")
        print(json_text({"url": url, "model": model_id, "rounds": rounds}))
    finally:
        if server is not None:
            server.terminate()
            server.wait(30)
        if work is not None:
            shutil.rmtree(work, ignore_errors=True)
    return 0
