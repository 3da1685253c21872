"""``splatpose detect MODEL_DIR IMAGE``: one image through the whole detection."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..detect import Detector


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", help="model directory")
    p.add_argument("image", help="PNG or JPEG")
    p.add_argument("--json", action="store_true")
    p.add_argument("--overlay", help="write a heatmap-over-image PNG here")


def result_summary(res) -> dict:
    return {"score": res.score, "normalized_score": res.normalized_score, "label": res.label,
            "mask_pixels": int(res.mask.sum()),
            "pose": {"cam_to_world": res.cam_to_world.tolist(),
                     "quaternion_wxyz": res.quaternion_wxyz.tolist(),
                     "translation": res.translation.tolist(),
                     "loss": res.pose.loss, "renders": res.pose.renders,
                     "converged": res.pose.converged},
            "timings_s": res.timings}


def run(args: argparse.Namespace) -> int:
    det = Detector.load(args.model)
    res = det.detect_bytes(Path(args.image).read_bytes())
    if args.overlay:
        from ..datasets import read_image
        from ..overlay import save_overlay
        save_overlay(args.overlay, read_image(args.image), res)
    print(json.dumps(result_summary(res), indent=None if args.json else 2))
    return 0
