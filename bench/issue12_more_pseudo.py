# ruff: noqa: E501  (a measurement script of a closing note)
"""More pseudo-defects per held-out view in the calibration, compared on evaluations already
run: each model is calibrated again (a copy under OUT_ROOT) with ``defects_per_kind`` rounds
of pseudo-defects. The normals, and so the term weights, the normal-error field and every test
image's score, are the same as in the stored calibration (checked: the normals' scores must
agree), so each evaluation's per-image scores are labelled again at the new threshold.

    python bench/issue12_more_pseudo.py ROUNDS OUT_ROOT GROUP:MODEL:RESULT [...]

RESULT: a file whose first line is ``bench/issue12_rgb_shift.py``'s JSON for MODEL (its
``per_image`` scores and labels). Prints one row per class (stored calibration's threshold
derived again -> with ROUNDS rounds), then the means per group; one JSON line per class to
OUT_ROOT/rows.jsonl.
"""
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import torch
from relabel import relabelled_rates

from core.anomaly import Detector, calibrate
from core.anomaly.calibrate import PREDICTED_FALSE_ALARM, image_operating_point, strip_examples
from core.anomaly.detect import NORMAL_ERROR, DetectConfig
from core.io import ProductModel

torch.set_num_threads(1)
rounds, root = int(sys.argv[1]), Path(sys.argv[2])
root.mkdir(parents=True, exist_ok=True)
KEYS = ("image_f1_at_threshold", "false_alarm_rate", "recall")
groups: dict[str, list] = {}
print("| group | class | threshold | tail bound / cap | pseudo-defects | F1 | false alarms | recall |")
print("|---|---|---|---|---|---|---|---|")
for arg in sys.argv[3:]:
    group, model_dir, result = arg.split(":")
    name = Path(model_dir).name
    with open(f"{model_dir}/model.json") as f:
        old = strip_examples(json.load(f)["calibration"])
    # today's rule on the stored scores (calibrations from before the tail bound lack its target)
    old = image_operating_point({**old, "predicted_false_alarm_target": PREDICTED_FALSE_ALARM})
    with open(result) as f:
        per_image = json.loads(f.readline())["per_image"]
    out = root / f"{group}-{name}-r{rounds}"
    shutil.rmtree(out, ignore_errors=True)
    shutil.copytree(model_dir, out)
    model = ProductModel.load(out)
    model.metadata.pop("calibration", None)
    det = Detector(model, config=DetectConfig(rgb_shift=int(old.get("rgb_shift", 0)),
                                              feature_distance=old.get("feature_distance", "l2")))
    new = strip_examples(calibrate(det, model.holdout_views or model.train_views,
                                   defects_per_kind=rounds))
    det.model.save_extra(out, NORMAL_ERROR)
    det.model.save_metadata(out)
    drift = float(np.max(np.abs(np.asarray(new["scores"]) - np.asarray(old["scores"]))))
    row = {"group": group, "class": name, "normal_score_drift": drift}
    for tag, cal in (("before", old), ("after", new)):
        r = relabelled_rates(per_image, cal["image_threshold"])
        row[tag] = {"threshold": cal["image_threshold"], "tail_bound": cal.get("tail_bound"),
                    "cap": cal.get("robust_threshold"), "pseudo": len(cal.get("pseudo_defects") or []),
                    **{k: r[k] for k in KEYS}}
    groups.setdefault(group, []).append(row)
    with open(root / "rows.jsonl", "a") as f:
        f.write(json.dumps(row) + "\n")
    b, a = row["before"], row["after"]
    print(f"| {group} | {name} | {b['threshold']:.3f} -> {a['threshold']:.3f} | "
          f"{a['tail_bound'] or float('nan'):.3f} / {a['cap'] or float('nan'):.3f} | {b['pseudo']} -> {a['pseudo']} | "
          f"{b[KEYS[0]]:.3f} -> {a[KEYS[0]]:.3f} | {b[KEYS[1]]:.0%} -> {a[KEYS[1]]:.0%} | "
          f"{b[KEYS[2]]:.1%} -> {a[KEYS[2]]:.1%} |" + (f" (normal scores drift {drift:.2g})" if drift > 1e-3 else ""),
          flush=True)
for group, rows in groups.items():
    m = {t: {k: float(np.mean([r[t][k] for r in rows])) for k in KEYS} for t in ("before", "after")}
    print(f"| {group} | **mean of {len(rows)}** | | | | {m['before'][KEYS[0]]:.3f} -> {m['after'][KEYS[0]]:.3f} | "
          f"{m['before'][KEYS[1]]:.1%} -> {m['after'][KEYS[1]]:.1%} | {m['before'][KEYS[2]]:.1%} -> {m['after'][KEYS[2]]:.1%} |")
