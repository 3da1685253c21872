"""``splatpose eval-pose MODEL DATASET``: pose accuracy on test views with known poses."""

from __future__ import annotations

import argparse

from core.anomaly import DetectConfig, Detector
from core.evaluation import evaluate_pose, subset
from core.io import detect_layout, load_nerf_test, load_test_items
from core.io.jsonio import json_text
from core.pose import RefineConfig

from ..main import existing_path, positive_int
from .eval import log


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", type=existing_path, help="model directory")
    p.add_argument("dataset", type=existing_path,
                   help="NeRF-synthetic scene, a generated MAD-like class, or a capture "
                   "(its every 8th view)")
    p.add_argument("--split", default="test", help="NeRF split with known poses")
    p.add_argument("--limit", type=positive_int,
                   help="evaluate only N queries (evenly spaced)")
    p.add_argument("--method", default="lm", choices=["lm", "paper"], help="refinement")
    p.add_argument("--json", action="store_true")
    p.add_argument("--quiet", action="store_true", help="no per-query lines on stderr")


def run(args: argparse.Namespace) -> int:
    det = Detector.load(args.model, config=DetectConfig(refine=RefineConfig(method=args.method)))
    size = det.working_size
    layout = detect_layout(args.dataset)
    if layout == "nerf":
        items = load_nerf_test(args.dataset, size, args.split)
    else:  # MAD's test poses, or a capture's held-out views
        items = load_test_items(args.dataset, size, masks=det.mode != "scene")
    result = evaluate_pose(det, subset(items, args.limit), None if args.quiet else log)
    result["method"] = args.method
    print(json_text(result, indent=None if args.json else 2))
    return 0
