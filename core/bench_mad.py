"""``splatpose bench mad DATA_ROOT``: train and evaluate every class of a MAD-layout root
and print the MAD-style table (per class and mean), with the no-pose baseline beside it."""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

from .datasets import load_test_items, load_train_views
from .detect import Detector
from .evaluate import evaluate_detection, subset
from .model import ProductModel
from .pipeline import build_model
from .train import TrainConfig

METRICS = ("image_auroc", "pixel_auroc", "aupro")


def mad_classes(root: Path) -> list[Path]:
    classes = sorted(d for d in root.iterdir()
                     if d.is_dir() and (d / "transforms.json").is_file() and (d / "test").is_dir())
    if not classes:
        raise ValueError(f"{root}: no MAD-layout class folders (transforms.json + test/)")
    return classes


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def bench_mad(args: argparse.Namespace) -> int:
    if not args.data_root:
        raise SystemExit("bench mad needs DATA_ROOT, a folder of MAD-layout classes")
    root = Path(args.data_root)
    models = Path(args.models_dir) if args.models_dir else root.parent / f"{root.name}-models"
    config = TrainConfig.preset(args.preset, iterations=args.iterations)
    rows = []
    for cls in mad_classes(root):
        out = models / cls.name
        t0 = time.perf_counter()
        if args.reuse and (out / "model.json").is_file():
            _log(f"{cls.name}: reusing {out}")
            model = ProductModel.load(out)
        else:
            _log(f"{cls.name}: training")
            model = build_model(load_train_views(cls, config.size), config)
            model.save(out)
        train_s = model.metadata["training"]["seconds"]
        det = Detector(model)
        items = subset(load_test_items(cls, det.working_size), args.limit)
        full = evaluate_detection(det, items, None if args.quiet else _log)
        base = evaluate_detection(det, items, None, baseline=True)
        rows.append({"class": cls.name, **{k: full[k] for k in METRICS},
                     "image_f1_at_threshold": full.get("image_f1_at_threshold"),
                     "seconds_per_image_median": full["seconds_per_image_median"],
                     "train_seconds": train_s,
                     "holdout_psnr": model.metadata["training"]["holdout_psnr"],
                     "baseline": {k: base[k] for k in METRICS}, "per_type": full["per_type"],
                     "wall_seconds": round(time.perf_counter() - t0, 1)})
        _log(f"{cls.name}: " + ", ".join(f"{k} {rows[-1][k]:.3f}" for k in METRICS))
    mean = {k: statistics.fmean(r[k] for r in rows) for k in METRICS}
    mean["seconds_per_image_median"] = statistics.median(r["seconds_per_image_median"] for r in rows)
    mean["baseline"] = {k: statistics.fmean(r["baseline"][k] for r in rows) for k in METRICS}
    result = {"preset": args.preset, "classes": rows, "mean": mean}
    print(markdown_table(rows, mean))
    print(json.dumps(result))
    return 0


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


def add_mad_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("mad")
    g.add_argument("data_root", nargs="?", help="mad: a folder of MAD-layout classes")
    g.add_argument("--preset", default="cpu", choices=["cpu", "paper"], help="mad: training preset")
    g.add_argument("--iterations", type=int, help="mad: override the preset's iterations")
    g.add_argument("--limit", type=int, help="mad: test images per class (evenly spaced)")
    g.add_argument("--models-dir", help="mad: where to write models (default DATA_ROOT-models)")
    g.add_argument("--reuse", action="store_true", help="mad: reuse models already trained there")
    g.add_argument("--quiet", action="store_true", help="mad: no per-image lines")
