"""``splatpose serve``: run the inspection service (uvicorn, one process; training jobs run
in worker processes of their own).

Every setting has a default; ``SPLATPOSE_*`` environment variables override them, and the
options below override both.
"""

from __future__ import annotations

import argparse
import logging


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", help="bind address (SPLATPOSE_HOST, default 127.0.0.1)")
    p.add_argument("--port", type=int, help="port (SPLATPOSE_PORT, default 8000)")
    p.add_argument("--model-dir", help="model store (SPLATPOSE_MODEL_DIR, "
                                       "default splatpose-data/models)")
    p.add_argument("--job-dir", help="job records and uploads (SPLATPOSE_JOB_DIR, "
                                     "default splatpose-data/jobs)")
    p.add_argument("--device", help="torch device (SPLATPOSE_DEVICE, default cpu)")
    p.add_argument("--log-level", help="SPLATPOSE_LOG_LEVEL, default info")


def settings_from(args: argparse.Namespace):
    from service.settings import Settings

    overrides = {"host": args.host, "port": args.port, "model_dir": args.model_dir,
                 "job_dir": args.job_dir, "device": args.device, "log_level": args.log_level}
    return Settings(**{k: v for k, v in overrides.items() if v is not None})


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from service.main import create_app

    settings = settings_from(args)
    logging.basicConfig(level=settings.log_level.upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not settings.auth_enabled and not _loopback(settings.host):
        logging.getLogger("splatpose.service").warning(
            "serving on %s without API keys: anyone who reaches this port can create, "
            "change and delete models; set SPLATPOSE_MANAGE_KEYS (and SPLATPOSE_DETECT_KEYS)",
            settings.host)
    _bound_malloc_arenas()
    app = create_app(settings)
    uvicorn.run(app, host=settings.host, port=settings.port,
                log_level=settings.log_level.lower(), timeout_graceful_shutdown=20)
    return 0


def _loopback(host: str) -> bool:
    import ipaddress

    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _bound_malloc_arenas(arenas: int = 2) -> None:
    """glibc gives each thread that allocates its own malloc arena, and freed memory stays
    in them: with detections on worker threads the server's resident memory crept up run
    after run. Two arenas (``M_ARENA_MAX``) keep it flat; elsewhere this does nothing."""
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
        if libc is not None and hasattr(libc, "mallopt"):
            libc.mallopt(-8, arenas)  # M_ARENA_MAX
    except OSError:
        pass
