"""``splatpose eval MODEL MAD_CLASS``: MAD-style detection metrics of a model."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from core.anomaly import Detector
from core.evaluation import evaluate_detection, save_overlay, subset
from core.io import load_test_items, read_image
from core.io.jsonio import json_text

from ..main import existing_path, positive_int


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", type=existing_path, help="model directory")
    p.add_argument("dataset", type=existing_path, help="a MAD-Sim-layout class folder, or a capture "
                   "(its every 8th view, good)")
    p.add_argument("--limit", type=positive_int, help="evaluate only N images (evenly spaced)")
    p.add_argument("--overlays", help="write heatmap-over-image PNGs of a few results here")
    p.add_argument("--json", action="store_true")
    p.add_argument("--background", type=existing_path, metavar="PLATE",
                   help="a photo of the empty station from the same camera: the "
                        "part is what differs from it (instead of the model's own)")
    p.add_argument("--quiet", action="store_true")


def run(args: argparse.Namespace) -> int:
    det = Detector.load(args.model)
    if args.background:
        det.set_background(read_image(args.background))
    items = subset(load_test_items(args.dataset, det.working_size,
                                   masks=det.mode != "scene"), args.limit)
    keep = None
    threshold = det.effective_thresholds()[0] if det.calibrated else None
    if args.overlays:
        out = Path(args.overlays)
        out.mkdir(parents=True, exist_ok=True)
        shown: dict[str, int] = {}

        def keep(item, res):
            if shown.get(item.defect_type, 0) < 3:
                shown[item.defect_type] = shown.get(item.defect_type, 0) + 1
                save_overlay(out / (item.name.replace("/", "_")), item.image, res,
                             truth=item.mask[0], threshold=threshold)
    result = {"class": Path(args.dataset).name,
              **evaluate_detection(det, items, None if args.quiet else log, keep)}
    print(json_text(result, indent=None if args.json else 2))
    return 0
