"""``splatpose train DATASET_DIR --out MODEL_DIR``: fit a product model from posed views."""

from __future__ import annotations

import argparse
import sys

from core.anomaly.calibrate import line_photo_advice, recall_summary
from core.io import load_train_views, read_image
from core.io.jsonio import json_text
from core.io.layouts import capture_similarity, seed_points
from core.training import TrainConfig, TrainProgress, build_model

from ..main import existing_path, non_negative_int, positive_int


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset", type=existing_path,
                   help="a dataset folder: MAD-Sim class, NeRF-synthetic scene, or a capture "
                        "(nerfstudio transforms.json, COLMAP sparse model, NeuS)")
    p.add_argument("--out", required=True, help="model directory to write")
    p.add_argument("--preset", default="cpu", choices=["cpu", "paper"])
    p.add_argument("--size", type=positive_int, help="working resolution in pixels")
    p.add_argument("--iterations", type=positive_int)
    p.add_argument("--max-gaussians", type=positive_int)
    p.add_argument("--seed", type=non_negative_int)
    p.add_argument("--holdout-every", type=non_negative_int, metavar="N",
                   help="hold out views 0, N, 2N, ... for the held-out PSNR and the "
                        "calibration (default 10; 0 or 1: none, the training views calibrate). "
                        "On a capture grid keep N from dividing the views per ring (5 with 15 "
                        "azimuths takes whole columns out of training)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--no-calibrate", action="store_true",
                   help="skip the retrieval index and threshold calibration (no detection)")
    p.add_argument("--json", action="store_true", help="print the model metadata as JSON")
    p.add_argument("--mode", choices=["object", "scene"], default=None,
                   help="object (default): the part alone, told from its background by masks, "
                        "a plate or a uniform border; scene: everything in view is the product "
                        "(a fixed large part, the camera moved around it)")
    p.add_argument("--points", type=existing_path,
                   help="a .ply or a COLMAP model folder whose points seed the Gaussians (a "
                        "COLMAP capture's own points3D are used without it)")
    p.add_argument("--background", type=existing_path, metavar="PLATE",
                   help="a photo of the empty station from the same camera: the "
                        "part is what differs from it (kept with the model for detection)")


def progress_bar(p: TrainProgress) -> None:
    if p.stage != "train":
        sys.stderr.write(f"{p.stage}: running detection on the held-out views...\n")
        return
    width = 30
    done = int(width * p.fraction)
    psnr = f"{p.holdout_psnr:5.2f} dB" if p.holdout_psnr is not None else "   -    "
    sys.stderr.write(f"\r[{'#' * done}{'.' * (width - done)}] {p.iteration}/{p.iterations} "
                     f"loss {p.loss:.4f} psnr {psnr} gaussians {p.gaussians} "
                     f"{p.elapsed_s:5.0f}s eta {p.eta_s:4.0f}s")
    if p.iteration == p.iterations:
        sys.stderr.write("\n")
    sys.stderr.flush()


def run(args: argparse.Namespace) -> int:
    config = TrainConfig.preset(args.preset, size=args.size, iterations=args.iterations,
                                max_gaussians=args.max_gaussians, seed=args.seed,
                                mode=args.mode, holdout_every=args.holdout_every)
    views = load_train_views(args.dataset, config.size, masks=config.mode != "scene")
    plate = read_image(args.background) if args.background else None
    model = build_model(views, config, progress=progress_bar, device=args.device,
                        calibrate_model=not args.no_calibrate, background=plate,
                        points=seed_points(args.dataset, args.points))
    frame = capture_similarity(args.dataset)
    if frame is not None:
        model.metadata["capture_frame"] = frame.to_dict()
    model.save(args.out)
    meta = model.metadata
    if args.json:
        print(json_text(meta, indent=2))
    else:
        t = meta["training"]
        for w in t.get("warnings", []):
            sys.stderr.write(f"warning: {w}\n")
        cal = meta.get("calibration") or {}
        if cal.get("expected_recall"):
            print(f"threshold {cal['image_threshold']:.4g}; expected recall of synthetic "
                  f"defects on the product's cloud:")
            for line in recall_summary(cal["expected_recall"]):
                print(f"  {line}")
            if cal.get("predicted_false_alarm_rate") is not None:
                print(f"expected false alarms on good parts: "
                      f"{100 * cal['predicted_false_alarm_rate']:.1f}% (by the held-out "
                      f"views' score tail)")
            advice = line_photo_advice(cal)
            if advice:
                print(advice)
        print(f"wrote {args.out}: {t['gaussians']} Gaussians, held-out PSNR "
              f"{t['holdout_psnr']:.2f} dB, SSIM {t['holdout_ssim']:.4f}, {t['seconds']:.0f} s")
    return 0
