"""Durable JSON files: the one atomic writer (temp file, fsync, rename) every layer uses."""

from __future__ import annotations

import json
import math
import os
import tempfile
from datetime import datetime, timezone
from pathlib import Path


def write_json_atomic(path: str | Path, obj, create_parent: bool = True) -> None:
    """Write ``obj`` as JSON to ``path`` so that a crash leaves the old file or the new one
    (``FileNotFoundError`` when the folder is missing and ``create_parent`` is off). The
    file gets the mode a plain ``open`` would give (0666 less the umask), so that other
    processes sharing a store can read it."""
    path = Path(path)
    if create_parent:
        path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, shared_mode())
        with os.fdopen(fd, "w") as f:
            json.dump(obj, f, indent=2)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def _umask() -> int:
    """The process's umask, read without changing it where Linux tells (``os.umask`` sets
    it for every thread while it reads)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def shared_mode(directory: bool = False) -> int:
    """The mode ``open``/``mkdir`` would give: 0666 (0777 for a directory) less the umask."""
    return (0o777 if directory else 0o666) & ~_umask()


def utc_now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def json_number(value, digits: int | None = None) -> float | None:
    """``value`` as a finite float (rounded to ``digits``), else ``None``: JSON has no NaN
    or infinity."""
    try:
        f = float(value)
    except (TypeError, ValueError):
        return None
    if not math.isfinite(f):
        return None
    return round(f, digits) if digits is not None else f


def finite_json(obj):
    """``obj`` (dicts, lists, tuples, scalars) with every NaN or infinite float as ``None``:
    strict JSON, which has neither, for what the command line prints."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_json(v) for v in obj]
    return obj


def json_text(obj, indent: int | None = None) -> str:
    """``obj`` as strict JSON text (:func:`finite_json`: an undefined figure is ``null``)."""
    return json.dumps(finite_json(obj), indent=indent, allow_nan=False)


def parse_json(raw: bytes | str):
    """JSON text (UTF-8 bytes or a string) -> Python objects; ``ValueError`` with a readable
    message for anything that is not (bad encoding, bad syntax, nesting too deep)."""
    try:
        return json.loads(raw)
    except UnicodeDecodeError as e:
        raise ValueError(f"not UTF-8 text ({e.reason} at byte {e.start})") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"not valid JSON ({e.msg} at line {e.lineno} column {e.colno})") from None
    except RecursionError:
        raise ValueError("not usable JSON (nested too deeply)") from None
