"""``splatpose calibrate MODEL_DIR [--good DIR | --add-good DIR]``: derive the thresholds
again from the model's held-out defect-free views with the current detector (e.g. after a
change of detection settings), and from good photos taken on the line, when there are some;
or only add good line photos to the calibration the model has (``--add-good``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from core.anomaly import Detector, calibrate
from core.anomaly.calibrate import add_good_photos, line_photo_advice, recall_summary
from core.anomaly.detect import NORMAL_ERROR
from core.evaluation.report import calibration_report
from core.io import ProductModel
from core.io.images import list_images, png_bytes, read_image
from core.io.jsonio import json_text

from ..main import existing_path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", type=existing_path, help="model directory")
    p.add_argument("--statistic", default="pseudo", choices=["pseudo", "robust"],
                   help="pseudo (default): highest F1 against synthetic 3D defects on the "
                        "cloud, at most 5%% false alarms on the held-out views; robust: "
                        "median + 6 robust sigmas of the held-out scores")
    p.add_argument("--margin", type=float, default=0.1,
                   help="robust: relative margin of the pixel threshold")
    good = p.add_mutually_exclusive_group()
    good.add_argument("--good", type=existing_path, metavar="DIR",
                   help="a folder of defect-free photos from the line (any pose, the views' "
                        "aspect): each is scored as detection scores it, and they join the "
                        "held-out views for the image threshold. About 10 held-out views "
                        "bound the false-alarm rate only to about 1 in 10; some 40 photos of "
                        "the poses the line sees set it for those (at some cost in recall "
                        "where they score higher than the held-out views)")
    good.add_argument("--add-good", type=existing_path, metavar="DIR",
                      help="keep the model's calibration and only add these good line photos "
                           "to the normals of its image threshold (a few seconds per photo; "
                           "photos added before stay, the newest 1000 are kept). "
                           "calibration.png stays the held-out calibration's report")


def _good_photos(folder: Path) -> list:
    files = list_images(Path(folder))
    if not files:
        raise SystemExit(f"error: {folder}: no images (.png, .jpg) in the folder")
    good = []
    for f in files:
        try:
            good.append(read_image(f))
        except ValueError as e:
            raise SystemExit(f"error: {f}: {e}") from None
    return good


def run(args: argparse.Namespace) -> int:
    model = ProductModel.load(args.model)
    # read the photos first: a bad folder is refused before minutes of calibration
    folder = args.add_good if args.add_good is not None else args.good
    photos = _good_photos(folder) if folder is not None else None
    if args.add_good is not None:
        det = Detector(model)
        try:
            cal = add_good_photos(det, photos)
        except ValueError as e:
            raise SystemExit(f"error: {args.model}: {e}") from None
        det.model.save_metadata(args.model)
    else:
        model.metadata.pop("calibration", None)  # derived anew (a stale field file cannot matter)
        det = Detector(model)
        views = det.model.holdout_views or det.model.train_views
        cal = calibrate(det, views, statistic=args.statistic, margin=args.margin)
        if photos is not None:  # the report keeps the calibration's examples
            cal = {**add_good_photos(det, photos),
                   "examples": cal.get("examples", [])}
        det.model.save_extra(args.model, NORMAL_ERROR)  # the field the thresholds go with
        det.model.save_metadata(args.model)
        if "pseudo_defects" in cal:
            (Path(args.model) / "calibration.png").write_bytes(
                png_bytes(calibration_report(cal)))
    if "expected_recall" in cal:
        for line in recall_summary(cal["expected_recall"]):
            print(f"expected recall: {line}", file=sys.stderr)
    print(json_text({k: cal.get(k) for k in ("statistic", "image_threshold", "pixel_threshold",
                                             "uncertain_below", "views", "normals",
                                             "line_photos", "false_alarm_rate",
                                             "predicted_false_alarm_rate",
                                             "expected_recall")}))
    if args.add_good is not None:
        print(f"{len(cal.get('line_scores') or [])} good line photos in the image threshold "
              f"(of {cal.get('line_photos', 0)} sent; a photo whose pose was not found "
              f"is left out)", file=sys.stderr)
    advice = line_photo_advice(cal)
    if advice:
        print(advice, file=sys.stderr)
    return 0
