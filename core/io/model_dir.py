"""A trained product model on disk and in memory.

Layout of a model directory::

    cloud.ply        the Gaussian cloud, standard 3DGS layout (opens in splat viewers)
    views.json       [{name, split: train|holdout, camera: Camera.to_dict()}]
    views/NAME.png   the views at the working resolution (coarse pose search uses them)
    model.json       metadata: config, versions, held-out PSNR/SSIM, training time,
                     Gaussian count, and whatever later stages add (thresholds, ...)
    extras/*.pt      tensors later stages attach (e.g. retrieval descriptors)
    calibration.png  the calibration report for people (scores, thresholds, examples)
    background.png   optional: the station's background plate (an empty-station photo
                     from the line's camera), used to isolate the part in every query

Writes are atomic: everything goes to a temporary sibling directory that is renamed over
the target, so a crash leaves either the old model or the new one, never half of one.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

from ..geometry.camera import Camera
from ..splat.cloud import GaussianCloud
from .images import read_image, write_png
from .jsonio import shared_mode, write_json_atomic
from .views import View

FORMAT_VERSION = 1
BACKGROUND = "background.png"


@dataclass
class ProductModel:
    cloud: GaussianCloud
    train_views: list[View]
    holdout_views: list[View]
    metadata: dict = field(default_factory=dict)
    extras: dict[str, Tensor] = field(default_factory=dict)
    files: dict[str, bytes] = field(default_factory=dict)  # written beside model.json (reports)
    background: Tensor | None = None  # [3, H, W] the station's background plate

    @property
    def views(self) -> list[View]:
        return self.train_views + self.holdout_views

    # --- disk --------------------------------------------------------------------------
    def save(self, directory: str | Path) -> Path:
        directory = Path(directory)
        directory.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", dir=directory.parent))
        tmp.chmod(shared_mode(directory=True))  # mkdtemp's 0700: readable by the store's users
        try:
            self._write(tmp)
            old = None
            if directory.exists():
                old = directory.with_name(f".{directory.name}.old-{os.getpid()}")
                os.replace(directory, old)
            os.replace(tmp, directory)
            if old is not None:
                shutil.rmtree(old, ignore_errors=True)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return directory

    def _write(self, d: Path) -> None:
        self.cloud.save_ply(d / "cloud.ply")
        (d / "views").mkdir()
        entries = []
        for split, views in (("train", self.train_views), ("holdout", self.holdout_views)):
            for v in views:
                name = _safe_name(v.name, entries)
                write_png(d / "views" / f"{name}.png", v.image)
                entries.append({"name": name, "split": split, "camera": v.camera.to_dict()})
        write_json_atomic(d / "views.json", entries)
        for name, data in self.files.items():
            (d / name).write_bytes(data)
        if self.background is not None:
            write_png(d / BACKGROUND, self.background)
        if self.extras:
            (d / "extras").mkdir()
            for key, t in self.extras.items():
                torch.save(t.detach().cpu(), d / "extras" / f"{key}.pt")
        meta = dict(self.metadata)
        meta["format_version"] = FORMAT_VERSION
        write_json_atomic(d / "model.json", meta)

    def save_metadata(self, directory: str | Path) -> None:
        """Rewrite only ``model.json`` (atomically), e.g. after a threshold change."""
        meta = dict(self.metadata)
        meta["format_version"] = FORMAT_VERSION
        write_json_atomic(Path(directory) / "model.json", meta)

    def save_extra(self, directory: str | Path, key: str) -> None:
        """Rewrite (or, when the model has none, remove) only ``extras/KEY.pt``, atomically,
        e.g. after a calibration that changed it; call before :meth:`save_metadata`."""
        path = Path(directory) / "extras" / f"{key}.pt"
        if key not in self.extras:
            path.unlink(missing_ok=True)
            return
        path.parent.mkdir(exist_ok=True)
        tmp = path.with_name(f".{os.getpid()}.tmp.{path.name}")
        try:
            torch.save(self.extras[key].detach().cpu(), tmp)
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)

    @staticmethod
    def save_background(directory: str | Path, plate: Tensor | None) -> None:
        """Store (or with ``None`` remove) the background plate ``[3, H, W]`` of the model
        in ``directory``, atomically."""
        path = Path(directory) / BACKGROUND
        if plate is None:
            path.unlink(missing_ok=True)
            return
        tmp = path.with_name(f".{os.getpid()}.tmp.{BACKGROUND}")  # the suffix picks PNG
        try:
            write_png(tmp, plate)
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)

    @staticmethod
    def load(directory: str | Path) -> ProductModel:
        d = Path(directory)
        try:
            meta = json.loads((d / "model.json").read_text())
            entries = json.loads((d / "views.json").read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"{d}: not a readable model directory ({exc})") from exc
        cloud = GaussianCloud.load_ply(d / "cloud.ply")
        train, held = [], []
        for e in entries:
            path = d / "views" / f"{e['name']}.png"
            img = read_image(path)
            view = View(img, Camera.from_dict(e["camera"]), e["name"])
            (held if e["split"] == "holdout" else train).append(view)
        extras = {p.stem: torch.load(p, weights_only=True) for p in sorted((d / "extras").glob("*.pt"))}
        plate = read_image(d / BACKGROUND) if (d / BACKGROUND).is_file() else None
        return ProductModel(cloud, train, held, meta, extras, background=plate)


def software_versions() -> dict:
    import kornia

    from .. import __version__
    return {"splatpose": __version__, "torch": torch.__version__, "kornia": kornia.__version__,
            "numpy": np.__version__, "opencv": cv2.__version__, "python": platform.python_version()}


def _safe_name(name: str, taken: list[dict]) -> str:
    base = "".join(c if c.isalnum() or c in "-_" else "_" for c in Path(name).stem) or "view"
    names = {e["name"] for e in taken}
    out, k = base, 1
    while out in names:
        out, k = f"{base}_{k}", k + 1
    return out

