"""Issue 13: detection of a generated class under changed conditions, one model.

    python bench/issue13_conditions.py MODEL CLASS [--plate PLATE] [--conditions c1,c2] [--limit N]

Conditions (applied to every test image, background included, before detection):
``plain``, ``bright0.8`` / ``bright1.2`` (all values times 0.8 / 1.2, clipped),
``gamma0.8`` / ``gamma1.2`` (values to the power 0.8 / 1.2). With ``--plate`` the
detector isolates each query with that station plate (a class generated with
``--background texture``). Prints one JSON line per condition: image / pixel AUROC, F1,
false-alarm rate, recall and uncertain rate at the calibrated threshold, seconds per image.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace

from core.anomaly import Detector
from core.evaluation import evaluate_detection, subset
from core.io import load_test_items, read_image

CONDITIONS = {
    "plain": lambda x: x,
    "bright0.8": lambda x: (x * 0.8).clamp(0, 1),
    "bright1.2": lambda x: (x * 1.2).clamp(0, 1),
    "gamma0.8": lambda x: x.clamp(0, 1) ** 0.8,
    "gamma1.2": lambda x: x.clamp(0, 1) ** 1.2,
}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("model")
    ap.add_argument("dataset")
    ap.add_argument("--plate")
    ap.add_argument("--conditions", default=",".join(CONDITIONS))
    ap.add_argument("--limit", type=int)
    args = ap.parse_args()
    det = Detector.load(args.model)
    if args.plate:
        det.set_background(read_image(args.plate))
    items = subset(load_test_items(args.dataset, det.working_size), args.limit)
    for name in args.conditions.split(","):
        change = CONDITIONS[name]
        changed = [replace(it, image=change(it.image)) for it in items]
        backgrounds: dict[str, int] = {}

        def keep(item, res, counts=backgrounds):
            counts[res.background] = counts.get(res.background, 0) + 1

        t0 = time.perf_counter()
        r = evaluate_detection(det, changed, keep=keep)
        row = {"condition": name, "plate": bool(args.plate), "images": r["images"],
               **{k: r.get(k) for k in ("image_auroc", "pixel_auroc", "aupro",
                                        "image_f1_at_threshold", "false_alarm_rate",
                                        "recall", "uncertain_rate",
                                        "seconds_per_image_median")},
               "per_type_image_auroc": {t: v["image_auroc"] for t, v in r["per_type"].items()},
               "backgrounds": backgrounds, "seconds": round(time.perf_counter() - t0, 1)}
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
