"""The MAD-style benchmark (``splatpose bench mad DATA_ROOT``): train and evaluate every
class of a MAD-layout root; the table per class and its mean, with the no-pose baseline."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from pathlib import Path

from ..anomaly.detect import Detector
from ..io.layouts import load_test_items, load_train_views
from ..io.model_dir import ProductModel
from ..training import TrainConfig, build_model
from .evaluate import evaluate_detection, subset

METRICS = ("image_auroc", "pixel_auroc", "aupro")


def mad_classes(root: Path) -> list[Path]:
    classes = sorted(d for d in root.iterdir()
                     if d.is_dir() and (d / "transforms.json").is_file() and (d / "test").is_dir())
    if not classes:
        raise ValueError(f"{root}: no MAD-layout class folders (transforms.json + test/)")
    return classes


def bench_mad(root: Path, models: Path, config: TrainConfig, *, limit: int | None = None,
              reuse: bool = False, log: Callable[[str], None] | None = None,
              log_images: bool = True) -> dict:
    """Train (or with ``reuse`` load) a model of every class under ``root`` into
    ``models/<class>`` and evaluate it, with the no-pose baseline; ``{"classes": rows,
    "mean": ...}``."""
    log = log or (lambda msg: None)
    rows = []
    for cls in mad_classes(root):
        out = models / cls.name
        t0 = time.perf_counter()
        if reuse and (out / "model.json").is_file():
            log(f"{cls.name}: reusing {out}")
            model = ProductModel.load(out)
        else:
            log(f"{cls.name}: training")
            model = build_model(load_train_views(cls, config.size), config)
            model.save(out)
        train_s = model.metadata["training"]["seconds"]
        det = Detector(model)
        items = subset(load_test_items(cls, det.working_size), limit)
        full = evaluate_detection(det, items, log if log_images else None)
        base = evaluate_detection(det, items, None, baseline=True)
        rows.append({"class": cls.name, **{k: full[k] for k in METRICS},
                     "image_f1_at_threshold": full.get("image_f1_at_threshold"),
                     "seconds_per_image_median": full["seconds_per_image_median"],
                     "train_seconds": train_s,
                     "holdout_psnr": model.metadata["training"]["holdout_psnr"],
                     "baseline": {k: base[k] for k in METRICS}, "per_type": full["per_type"],
                     "wall_seconds": round(time.perf_counter() - t0, 1)})
        log(f"{cls.name}: " + ", ".join(f"{k} {rows[-1][k]:.3f}" for k in METRICS))
    mean = {k: statistics.fmean(r[k] for r in rows) for k in METRICS}
    mean["seconds_per_image_median"] = statistics.median(r["seconds_per_image_median"] for r in rows)
    mean["baseline"] = {k: statistics.fmean(r["baseline"][k] for r in rows) for k in METRICS}
    return {"classes": rows, "mean": mean}


def markdown_table(rows: list[dict], mean: dict) -> str:
    head = ("| class | image AUROC | pixel AUROC | AUPRO | no-pose image AUROC | "
            "no-pose pixel AUROC | no-pose AUPRO | s/image | train s |")
    lines = [head, "|" + "---|" * 9]
    for r in rows:
        b = r["baseline"]
        lines.append(f"| {r['class']} | {r['image_auroc']:.3f} | {r['pixel_auroc']:.3f} | "
                     f"{r['aupro']:.3f} | {b['image_auroc']:.3f} | {b['pixel_auroc']:.3f} | "
                     f"{b['aupro']:.3f} | {r['seconds_per_image_median']:.2f} | "
                     f"{r['train_seconds']:.0f} |")
    b = mean["baseline"]
    lines.append(f"| **mean** | {mean['image_auroc']:.3f} | {mean['pixel_auroc']:.3f} | "
                 f"{mean['aupro']:.3f} | {b['image_auroc']:.3f} | {b['pixel_auroc']:.3f} | "
                 f"{b['aupro']:.3f} | {mean['seconds_per_image_median']:.2f} | |")
    return "\n".join(lines)
