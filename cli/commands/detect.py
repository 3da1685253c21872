"""``splatpose detect MODEL_DIR IMAGE``: one image through the whole detection. The JSON has
the field names of the HTTP API's answer."""

from __future__ import annotations

import argparse

from core.anomaly import DetectionResult, Detector
from core.io import read_image
from core.io.jsonio import json_text

from ..main import existing_path, output_file


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", type=existing_path, help="model directory")
    p.add_argument("image", type=existing_path, help="PNG or JPEG")
    p.add_argument("--json", action="store_true", help="one line of JSON")
    p.add_argument("--background", type=existing_path, metavar="PLATE",
                   help="a photo of the empty station from the same camera: the "
                        "part is what differs from it (instead of the model's own)")
    p.add_argument("--overlay", type=output_file, help="write a heatmap-over-image PNG here")


def result_summary(res: DetectionResult) -> dict:
    """The result with the API's field names (``POST /detect``), without the images."""
    return {"score": res.score, "normalized_score": res.normalized_score, "label": res.label,
            "reason": res.reason, "pose_agreement": res.pose_agreement,
            "anomalous_fraction": float(res.mask.float().mean()),
            "pose": {"cam_to_world": res.cam_to_world.tolist(),
                     "quaternion_wxyz": res.quaternion_wxyz.tolist(),
                     "translation": res.translation.tolist(),
                     "loss": res.pose.loss, "renders": res.pose.renders,
                     "converged": res.pose.converged},
            "background": res.background,
            "exposure": res.exposure.to_dict() if res.exposure is not None else None,
            "timings": res.timings}


def run(args: argparse.Namespace) -> int:
    det = Detector.load(args.model)
    if args.background:
        det.set_background(read_image(args.background))
    image = read_image(args.image)
    res = det.detect(image)
    if args.overlay:
        from core.evaluation import save_overlay

        save_overlay(args.overlay, image, res,
                     threshold=det.effective_thresholds()[0] if det.calibrated else None)
    print(json_text(result_summary(res), indent=None if args.json else 2))
    return 0
