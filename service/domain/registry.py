"""The model store: product model directories under ``model_dir``, and their detectors.

A model is a directory written by :meth:`core.io.model_dir.ProductModel.save` (atomically), named
by its id. The registry reads every ``model.json`` at start-up; a model's detector
(:class:`core.anomaly.Detector`) is loaded once, on first use or by the preload at start-up,
and kept. Any directory with a ``model.json`` counts, so a model written by
``splatpose train`` can be copied in; its product then defaults to the directory name.

Threshold changes (``PATCH /models/{id}``) are kept in ``model.json`` under ``overrides``
(``image_threshold``, ``pixel_threshold``, ``sensitivity``), apart from the
``calibration`` that training wrote, and are applied to the detector with
``Detector.set_thresholds(**overrides)`` each time it is loaded.

Concurrency: the registry's own state sits behind a lock; each model has a load lock (one
load however many first requests arrive at once) and a :class:`ModelGate` that detections
share and a threshold change takes alone (``serialize_per_model``: one detection at a time).
"""

from __future__ import annotations

import json
import logging
import re
import shutil
import threading
import uuid
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from core.io.jsonio import json_number, write_json_atomic

from .errors import BadInput, NotFound, UnusableModel

log = logging.getLogger("splatpose.registry")
ID_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
OVERRIDE_KEYS = ("image_threshold", "pixel_threshold", "sensitivity")


class ModelGate:
    """Detections on one model share it (at most ``readers`` at once; ``None``: no limit);
    a threshold change takes it alone, so it never lands in the middle of a detection."""

    def __init__(self, readers: int | None = None):
        self.readers = readers
        self._active = 0
        self._writing = False
        self._cond = threading.Condition()

    @contextmanager
    def shared(self):
        with self._cond:
            self._cond.wait_for(lambda: not self._writing and (
                self.readers is None or self._active < self.readers))
            self._active += 1
        try:
            yield
        finally:
            with self._cond:
                self._active -= 1
                self._cond.notify_all()

    @contextmanager
    def exclusive(self):
        with self._cond:
            self._cond.wait_for(lambda: not self._writing)
            self._writing = True  # no new detection starts from here on
            self._cond.wait_for(lambda: self._active == 0)
        try:
            yield
        finally:
            with self._cond:
                self._writing = False
                self._cond.notify_all()


@dataclass
class ModelEntry:
    id: str
    path: Path
    metadata: dict
    error: Optional[str] = None
    detector: Any = None
    load_error: Optional[str] = None
    load_lock: threading.Lock = field(default_factory=threading.Lock)
    gate: ModelGate = field(default_factory=ModelGate)

    @property
    def product(self) -> str:
        return str(self.metadata.get("product") or self.id)

    @property
    def version(self) -> int:
        try:
            return int(self.metadata.get("version") or 1)
        except (TypeError, ValueError):
            return 1

    @property
    def created(self) -> str:
        return str(self.metadata.get("created") or "")

    @property
    def overrides(self) -> dict:
        o = self.metadata.get("overrides")
        return {k: o[k] for k in OVERRIDE_KEYS if isinstance(o, dict) and o.get(k) is not None}


class ModelRegistry:
    def __init__(self, root: Path, device: str = "cpu", serialize_per_model: bool = False):
        self.root = Path(root)
        self.device = device
        self.serialize_per_model = serialize_per_model
        self._lock = threading.RLock()
        self._entries: dict[str, ModelEntry] = {}

    # --- the store -----------------------------------------------------------------------
    def scan(self, cleanup: bool = True) -> int:
        """Read every model directory; with ``cleanup``, remove the temporary directories an
        interrupted atomic save leaves (names starting with a dot)."""
        self.root.mkdir(parents=True, exist_ok=True)
        found: dict[str, ModelEntry] = {}
        for d in sorted(self.root.iterdir()):
            if not d.is_dir():
                continue
            if d.name.startswith("."):
                if cleanup:
                    shutil.rmtree(d, ignore_errors=True)
                continue
            if ID_PATTERN.match(d.name) and (d / "model.json").exists():
                found[d.name] = self._read(d)
        with self._lock:
            self._entries = found
        return len(found)

    def _read(self, d: Path) -> ModelEntry:
        try:
            meta = json.loads((d / "model.json").read_text())
            if not isinstance(meta, dict):
                raise ValueError("model.json is not a JSON object")
            for name in ("cloud.ply", "views.json"):
                if not (d / name).is_file():
                    raise ValueError(f"{name} is missing")
            return ModelEntry(d.name, d, meta, gate=self._gate())
        except (OSError, ValueError) as exc:
            log.warning("model %s is unusable: %s", d.name, exc)
            return ModelEntry(d.name, d, {}, error=f"unreadable model directory: {exc}",
                              gate=self._gate())

    def _gate(self) -> ModelGate:
        return ModelGate(1 if self.serialize_per_model else None)

    def add(self, model_id: str) -> ModelEntry:
        d = self.root / model_id
        entry = self._read(d)
        if entry.error:
            raise ValueError(entry.error)
        with self._lock:
            self._entries[model_id] = entry
        return entry

    def list(self, product: Optional[str] = None) -> list[ModelEntry]:
        with self._lock:
            entries = list(self._entries.values())
        if product is not None:
            entries = [e for e in entries if e.product == product]
        return sorted(entries, key=lambda e: (e.product, e.version, e.id))

    def get(self, model_id: str) -> ModelEntry:
        with self._lock:
            entry = self._entries.get(model_id)
        if entry is None:
            raise _not_found(model_id)
        return entry

    def resolve(self, ref: str) -> ModelEntry:
        """A model id, or a product name (its newest usable version)."""
        with self._lock:
            entry = self._entries.get(ref)
            if entry is not None:
                return entry
            usable = [e for e in self._entries.values() if e.product == ref and not e.error]
        if not usable:
            raise NotFound(f"no model or product named {ref!r}", kind="model-not-found")
        return max(usable, key=lambda e: (e.version, e.created))

    def next_version(self, product: str) -> int:
        with self._lock:
            return 1 + max((e.version for e in self._entries.values() if e.product == product),
                           default=0)

    def count(self) -> int:
        with self._lock:
            return len(self._entries)

    def loaded_count(self) -> int:
        with self._lock:
            return sum(1 for e in self._entries.values() if e.detector is not None)

    def quarantine(self, model_id: str, dest: Path, reason: str) -> Path:
        """Take a model out of the store: its directory moves under ``dest``."""
        with self._lock:
            entry = self._entries.pop(model_id, None)
        if entry is None:
            raise _not_found(model_id)
        dest.mkdir(parents=True, exist_ok=True)
        target = dest / f"{model_id}-{uuid.uuid4().hex[:8]}"
        shutil.move(str(entry.path), target)
        log.warning("model %s quarantined to %s: %s", model_id, target, reason)
        return target

    def delete(self, model_id: str) -> None:
        with self._lock:
            entry = self._entries.pop(model_id, None)
        if entry is None:
            raise _not_found(model_id)
        trash = self.root / f".deleted-{model_id}-{uuid.uuid4().hex[:8]}"
        try:
            entry.path.rename(trash)  # gone from the store at once, even if rmtree is slow
        except OSError:
            trash = entry.path
        shutil.rmtree(trash, ignore_errors=True)

    # --- detectors -----------------------------------------------------------------------
    def detector(self, entry: ModelEntry):
        """The entry's detector, loaded on first use (once, however many callers)."""
        if entry.error:
            raise UnusableModel(f"model {entry.id} cannot be used: {entry.error}")
        if entry.detector is not None:
            return entry.detector
        with entry.load_lock:
            if entry.detector is None:
                if entry.load_error:
                    raise UnusableModel(f"model {entry.id} cannot be used: "
                                        f"{entry.load_error}")
                det = self._load(entry)
                if entry.overrides:
                    det.set_thresholds(**entry.overrides)
                entry.detector = det
        return entry.detector

    def preload(self, entry: ModelEntry | None = None) -> None:
        """Load the detector of ``entry``, or of every usable model (errors are logged,
        not raised)."""
        for e in [entry] if entry is not None else self.list():
            if e.error:
                continue
            try:
                self.detector(e)
            except UnusableModel as exc:
                log.warning("preload of %s: %s", e.id, exc)
            except Exception:  # noqa: BLE001
                log.exception("preload of %s failed", e.id)

    # --- thresholds ----------------------------------------------------------------------
    def update_thresholds(self, entry: ModelEntry, changes: dict) -> None:
        """Merge ``changes`` (a value, or ``None`` to go back to calibration) into the
        model's overrides, apply them to its detector and persist ``model.json``."""
        overrides = dict(entry.overrides)
        for k, v in changes.items():
            if v is None:
                overrides.pop(k, None)
            else:
                overrides[k] = float(v)
        cleared = any(v is None for v in changes.values())
        with entry.gate.exclusive(), entry.load_lock:
            self._check_registered(entry)
            if not entry.error:
                det = entry.detector
                if cleared or det is None:  # fresh from calibration, then the overrides
                    det = self._load(entry)
                try:
                    if overrides:
                        det.set_thresholds(**overrides)
                except ValueError as exc:
                    entry.detector = None  # reloaded with the stored overrides next time
                    raise BadInput(f"thresholds not accepted: {exc}",
                                   kind="invalid-thresholds") from exc
                entry.detector = det
            meta = dict(entry.metadata)
            meta["overrides"] = overrides
            self._check_registered(entry)
            try:  # never re-create the folder of a model deleted meanwhile
                write_json_atomic(entry.path / "model.json", meta, create_parent=False)
            except FileNotFoundError:
                raise _not_found(entry.id) from None
            entry.metadata = meta
            if entry.detector is not None:
                entry.detector.model.metadata["overrides"] = dict(overrides)

    def _check_registered(self, entry: ModelEntry) -> None:
        with self._lock:
            if self._entries.get(entry.id) is not entry:
                raise _not_found(entry.id)

    def _load(self, entry: ModelEntry):
        from core.anomaly import Detector

        try:
            return Detector.load(entry.path, device=self.device)
        except (OSError, ValueError, KeyError) as exc:
            entry.load_error = f"{type(exc).__name__}: {exc}"
            log.warning("model %s: detector did not load: %s", entry.id, exc)
            raise UnusableModel(f"model {entry.id} cannot be used: {entry.load_error}") from exc

    def thresholds(self, entry: ModelEntry) -> dict:
        """Thresholds in force (the detector's, after sensitivity, when it is loaded; else
        the stored calibration with the overrides) and the calibrated ones."""
        cal = entry.metadata.get("calibration") or {}
        o = entry.overrides
        image = o.get("image_threshold", cal.get("image_threshold"))
        pixel = o.get("pixel_threshold", cal.get("pixel_threshold"))
        sensitivity = o.get("sensitivity", cal.get("sensitivity"))
        det = entry.detector
        if det is not None:
            image, pixel = effective_thresholds(det)
            sensitivity = det.sensitivity
        return {"image_threshold": json_number(image),
                "pixel_threshold": json_number(pixel),
                "sensitivity": json_number(sensitivity),
                "calibrated_image_threshold": json_number(cal.get("image_threshold")),
                "calibrated_pixel_threshold": json_number(cal.get("pixel_threshold")),
                "overridden": bool(o), "uncertain_below": json_number(cal.get("uncertain_below")),
                "statistic": cal.get("statistic"), "expected_recall": cal.get("expected_recall")}


def effective_thresholds(det) -> tuple[float | None, float | None]:
    """The (image, pixel) thresholds a detector decides with; ``None`` when uncalibrated."""
    return det.effective_thresholds() if det.calibrated else (None, None)


def _not_found(model_id: str) -> NotFound:
    return NotFound(f"no model with id {model_id!r}", kind="model-not-found")
