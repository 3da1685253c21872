"""The model store: product model directories under ``model_dir``, and their detectors.

A model is a directory written by :meth:`core.io.model_dir.ProductModel.save` (atomically), named
by its id. The registry reads every ``model.json`` at start-up; a model's detector
(:class:`core.anomaly.Detector`) is loaded on first use (or by the preload at start-up) and
kept, at most ``max_models`` detectors and ``max_mb`` MiB of their tensors at once: beyond
either bound the least recently used detector is dropped (a detection already running
keeps its own reference). Any directory with a ``model.json`` counts, so a model written by
``splatpose train`` can be copied in; its product then defaults to the directory name.

The store may be shared by several replicas (a shared file system path). A replica sees
the others' changes without a restart: a model it does not know is read from the store
when asked for; before a model is used, its ``model.json`` is checked (``stat``, at most
every :data:`CHECK_S` seconds): gone means deleted (404 at once), changed means re-read (a
threshold ``PATCH`` elsewhere is in force here from the next detection on); and
:meth:`ModelRegistry.refresh` (every ``store_poll_s`` in the service) updates the listing.

Threshold changes (``PATCH /models/{id}``) are kept in ``model.json`` under ``overrides``
(``image_threshold``, ``pixel_threshold``, ``sensitivity``), apart from the
``calibration`` that training wrote, and are applied to the detector with
``Detector.set_thresholds(**overrides)`` each time it is loaded.

Concurrency: the registry's own state sits behind a lock; each model has a load lock (one
load however many first requests arrive at once) and a :class:`ModelGate` that detections
share and a threshold change takes alone (``serialize_per_model``: one detection at a time).
"""

from __future__ import annotations

import fcntl
import json
import logging
import re
import shutil
import threading
import time
import uuid
from collections import OrderedDict
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from core.anomaly.calibrate import RECOMMENDED_LINE_PHOTOS
from core.io.jsonio import json_number, write_json_atomic

from .errors import BadInput, Conflict, NotFound, UnusableModel

log = logging.getLogger("splatpose.registry")
ID_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
OVERRIDE_KEYS = ("image_threshold", "pixel_threshold", "sensitivity")
CHECK_S = 0.25  # a model's model.json is stat'ed at most this often before it is used
LOCK_FILE = ".model.lock"  # in a model's folder: flock'ed while its calibration changes


@contextmanager
def _file_lock(path: Path):
    """An exclusive ``flock`` on ``path`` (created when missing; the folder must exist):
    processes sharing the store change a model's ``model.json`` one at a time."""
    try:
        fd = open(path, "a")
    except FileNotFoundError:
        raise _not_found(path.parent.name) from None
    with fd:
        fcntl.flock(fd, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)


def _signature(path: Path) -> tuple[int, int] | None:
    """``(mtime_ns, size)`` of ``path/model.json``; ``None`` when it is gone."""
    try:
        st = (path / "model.json").stat()
    except OSError:
        return None
    return st.st_mtime_ns, st.st_size


def detector_mb(det) -> float:
    """MiB of the tensors a loaded detector holds: its cloud, the views' images and the
    retrieval descriptors (the bulk of its memory)."""
    model = det.model
    tensors = list(model.cloud.tensors().values())
    tensors += [v.image for v in [*model.train_views, *model.holdout_views]]
    tensors += [t for t in model.extras.values() if hasattr(t, "element_size")]
    return sum(t.element_size() * t.nelement() for t in tensors) / 2 ** 20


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
    signature: tuple[int, int] | None = None  # of model.json when it was read
    checked_at: float = 0.0  # time.monotonic() of the last check against the store
    loaded_mb: float = 0.0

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
    def __init__(self, root: Path, device: str = "cpu", serialize_per_model: bool = False,
                 max_models: int = 0, max_mb: float = 0.0):
        self.root = Path(root)
        self.device = device
        self.serialize_per_model = serialize_per_model
        self.max_models = max_models  # 0: no bound
        self.max_mb = max_mb  # 0: no bound
        self._lock = threading.RLock()
        self._entries: dict[str, ModelEntry] = {}
        self._loaded: OrderedDict[str, ModelEntry] = OrderedDict()  # least recent first
        self.evictions = 0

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
            self._loaded.clear()
        return len(found)

    def refresh(self) -> dict[str, int]:
        """Bring the registry in line with the store (other replicas write to it): new
        model directories are added, vanished ones dropped, changed ``model.json`` files
        re-read. Returns the counts of each."""
        seen = {d.name for d in self.root.iterdir() if d.is_dir() and ID_PATTERN.match(d.name)
                and not d.name.startswith(".")} if self.root.is_dir() else set()
        with self._lock:
            known = set(self._entries)
        added = removed = changed = 0
        for mid in sorted(seen - known):
            if (self.root / mid / "model.json").exists():
                self._adopt(mid)
                added += 1
        for mid in sorted(known):
            with self._lock:
                entry = self._entries.get(mid)
            if entry is None:
                continue
            state = self._check(entry, force=True)
            removed += state == "gone"
            changed += state == "changed"
        return {"added": added, "removed": removed, "changed": changed}

    def _adopt(self, model_id: str) -> ModelEntry | None:
        """Read a model another process wrote into the store (``None`` when it is not
        there); a model already known is returned as it is."""
        if not ID_PATTERN.match(model_id) or not (self.root / model_id / "model.json").exists():
            return None
        entry = self._read(self.root / model_id)
        with self._lock:
            return self._entries.setdefault(model_id, entry)

    def _check(self, entry: ModelEntry, force: bool = False) -> str:
        """Compare ``entry`` with the store: ``"same"``, ``"changed"`` (re-read; its detector
        is dropped and loaded again on its next use) or ``"gone"`` (dropped from the
        registry)."""
        now = time.monotonic()
        if not force and now - entry.checked_at < CHECK_S:
            return "same"
        entry.checked_at = now
        sig = _signature(entry.path)
        if sig == entry.signature:
            return "same"
        if sig is None:
            with self._lock:
                if self._entries.get(entry.id) is entry:
                    del self._entries[entry.id]
                self._loaded.pop(entry.id, None)
            entry.detector = None
            log.info("model %s left the store (deleted elsewhere)", entry.id)
            return "gone"
        fresh = self._read(entry.path)
        # no lock and no gate: this may run on the event loop. The detector is dropped and
        # loaded again (from the new model.json) on its next use, 0.04 s from a warm cache;
        # a detection already running keeps the detector it started with.
        entry.metadata, entry.error, entry.signature = fresh.metadata, fresh.error, fresh.signature
        entry.load_error = None
        self._unload(entry)
        log.info("model %s changed in the store: re-read", entry.id)
        return "changed"

    def _read(self, d: Path) -> ModelEntry:
        sig = _signature(d)
        try:
            meta = json.loads((d / "model.json").read_text())
            if not isinstance(meta, dict):
                raise ValueError("model.json is not a JSON object")
            for name in ("cloud.ply", "views.json"):
                if not (d / name).is_file():
                    raise ValueError(f"{name} is missing")
            return ModelEntry(d.name, d, meta, gate=self._gate(), signature=sig,
                              checked_at=time.monotonic())
        except (OSError, ValueError) as exc:
            log.warning("model %s is unusable: %s", d.name, exc)
            return ModelEntry(d.name, d, {}, error=f"unreadable model directory: {exc}",
                              gate=self._gate(), signature=sig, checked_at=time.monotonic())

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
        """The model ``model_id``, checked against the store (it may have been created,
        changed or deleted by another replica)."""
        with self._lock:
            entry = self._entries.get(model_id)
        if entry is None:
            entry = self._adopt(model_id)
        if entry is None or self._check(entry) == "gone":
            raise _not_found(model_id)
        return entry

    def resolve(self, ref: str) -> ModelEntry:
        """A model id, or a product name (its newest usable version)."""
        try:
            return self.get(ref)
        except NotFound:
            pass
        with self._lock:
            usable = [e for e in self._entries.values() if e.product == ref and not e.error]
        for e in sorted(usable, key=lambda e: (e.version, e.created), reverse=True):
            if self._check(e) != "gone":
                return e
        raise NotFound(f"no model or product named {ref!r}", kind="model-not-found")

    def next_version(self, product: str) -> int:
        with self._lock:
            return 1 + max((e.version for e in self._entries.values() if e.product == product),
                           default=0)

    def count(self) -> int:
        with self._lock:
            return len(self._entries)

    def loaded_count(self) -> int:
        with self._lock:
            return len(self._loaded)

    def loaded_ids(self) -> list[str]:
        """Ids of the models whose detectors are in memory, least recently used first."""
        with self._lock:
            return list(self._loaded)

    def loaded_mb(self) -> float:
        with self._lock:
            return sum(e.loaded_mb for e in self._loaded.values())

    def quarantine(self, model_id: str, dest: Path, reason: str) -> Path:
        """Take a model out of the store: its directory moves under ``dest``."""
        with self._lock:
            entry = self._entries.pop(model_id, None)
            self._loaded.pop(model_id, None)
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
            self._loaded.pop(model_id, None)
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
        det = entry.detector
        if det is not None:
            with self._lock:
                if entry.id in self._loaded:
                    self._loaded.move_to_end(entry.id)
            return det
        with entry.load_lock:
            det = entry.detector
            if det is None:
                if entry.load_error:
                    raise UnusableModel(f"model {entry.id} cannot be used: "
                                        f"{entry.load_error}")
                det = self._load(entry)
                if entry.overrides:
                    det.set_thresholds(**entry.overrides)
                entry.detector = det
                entry.loaded_mb = detector_mb(det)
                self._admit(entry)
        return det

    def _admit(self, entry: ModelEntry) -> None:
        """Count ``entry``'s detector as the most recently used; drop the least recently
        used others while a bound is exceeded."""
        with self._lock:
            if self._entries.get(entry.id) is not entry:
                return
            self._loaded[entry.id] = entry
            self._loaded.move_to_end(entry.id)
            while len(self._loaded) > 1 and (
                    (self.max_models and len(self._loaded) > self.max_models)
                    or (self.max_mb and sum(e.loaded_mb for e in self._loaded.values())
                        > self.max_mb)):
                _, old = self._loaded.popitem(last=False)
                old.detector = None
                self.evictions += 1
                log.info("model %s unloaded (least recently used; %d in memory)", old.id,
                         len(self._loaded))

    def _unload(self, entry: ModelEntry) -> None:
        with self._lock:
            self._loaded.pop(entry.id, None)
        entry.detector = None

    def preload(self, entry: ModelEntry | None = None) -> None:
        """Load the detector of ``entry``, or of every usable model up to the memory
        bounds (errors are logged, not raised)."""
        entries = [entry] if entry is not None else self.list()
        if entry is None and self.max_models:
            entries = entries[:self.max_models]
        for e in entries:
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
                fresh = cleared or det is None
                if fresh:  # from calibration, then the overrides
                    det = self._load(entry)
                try:
                    if overrides:
                        det.set_thresholds(**overrides)
                except ValueError as exc:
                    self._unload(entry)  # reloaded with the stored overrides next time
                    raise BadInput(f"thresholds not accepted: {exc}",
                                   kind="invalid-thresholds") from exc
                entry.detector = det
                if fresh:
                    entry.loaded_mb = detector_mb(det)
                    self._admit(entry)
            meta = dict(entry.metadata)
            meta["overrides"] = overrides
            self._check_registered(entry)
            self._write_metadata(entry, meta)
            if entry.detector is not None:
                entry.detector.model.metadata["overrides"] = dict(overrides)

    # --- background plate ------------------------------------------------------------------
    def set_background(self, entry: ModelEntry, data: bytes | None) -> None:
        """Store the station plate (image bytes; ``None`` removes it) with the model, in
        force for its next detection here and, through ``model.json``, on every replica."""
        from core.io import decode_image
        from core.io.model_dir import ProductModel

        det = self.detector(entry)
        plate = None
        if data is not None:
            try:
                plate = det.working_image(decode_image(data, source="background plate"))
            except ValueError as exc:
                raise BadInput(f"background plate not accepted: {exc}",
                               kind="invalid-image") from exc
        if plate is None and "background" not in entry.metadata:
            raise NotFound(f"model {entry.id} has no background plate",
                           kind="background-not-found")
        with entry.gate.exclusive(), entry.load_lock:
            self._check_registered(entry)
            ProductModel.save_background(entry.path, plate)
            meta = dict(entry.metadata)
            if plate is None:
                meta.pop("background", None)
            else:
                meta["background"] = {"file": "background.png", "width": plate.shape[-1],
                                      "height": plate.shape[-2]}
            self._write_metadata(entry, meta)
            if entry.detector is not None:
                entry.detector.set_background(plate)
                entry.detector.model.metadata = dict(meta)

    # --- good photos from the line -------------------------------------------------------------
    def update_calibration(self, entry: ModelEntry, change) -> dict:
        """Replace the model's calibration by ``change(calibration)`` (a pure function of the
        stored one, e.g. :func:`core.anomaly.calibrate.with_good_scores`), persist it and
        apply it to the loaded detector, overrides kept. The calibration is read from
        ``model.json`` under an exclusive file lock, so that replicas writing the same model
        at once do not lose each other's change. Returns the new calibration."""
        with entry.gate.exclusive(), entry.load_lock, _file_lock(entry.path / LOCK_FILE):
            self._check_registered(entry)
            try:
                meta = json.loads((entry.path / "model.json").read_text())
            except FileNotFoundError:
                raise _not_found(entry.id) from None
            except (OSError, ValueError) as exc:
                raise UnusableModel(f"model {entry.id}: model.json unreadable: {exc}") from exc
            try:
                cal = change(dict(meta.get("calibration") or {}))
            except ValueError as exc:
                raise Conflict(f"model {entry.id}: {exc}", kind="not-calibrated") from exc
            meta["calibration"] = cal
            self._write_metadata(entry, meta)
            det = entry.detector
            if det is not None:
                det.apply_calibration(dict(cal))  # a copy: overrides must not write into it
                if entry.overrides:
                    det.set_thresholds(**entry.overrides)
            return cal

    def _write_metadata(self, entry: ModelEntry, meta: dict) -> None:
        """Persist ``meta`` as the model's ``model.json`` (never re-creating the folder of a
        model deleted meanwhile) and take it as the entry's; our own write is no change."""
        try:
            write_json_atomic(entry.path / "model.json", meta, create_parent=False)
        except FileNotFoundError:
            raise _not_found(entry.id) from None
        entry.metadata = meta
        entry.signature = _signature(entry.path)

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
                "statistic": cal.get("statistic"), "expected_recall": cal.get("expected_recall"),
                "good_photos": len(cal.get("line_scores") or []),
                "good_photos_recommended": RECOMMENDED_LINE_PHOTOS,
                "calibration_false_alarm_rate": json_number(cal.get("false_alarm_rate")),
                "predicted_false_alarm_rate": json_number(cal.get("predicted_false_alarm_rate"))}


def effective_thresholds(det) -> tuple[float | None, float | None]:
    """The (image, pixel) thresholds a detector decides with; ``None`` when uncalibrated."""
    return det.effective_thresholds() if det.calibrated else (None, None)


def _not_found(model_id: str) -> NotFound:
    return NotFound(f"no model with id {model_id!r}", kind="model-not-found")
