# ruff: noqa: E501  (a measurement script of a closing note)
"""The image threshold with the normals' log-normal tail fitted on every calibration normal as
an independent draw (before) or on one draw per held-out view (a view and its shifted copies
score nearly alike; ``tail_count="views"``), compared on evaluations already run. Each
model's stored calibration is derived again (``core.anomaly.calibrate.image_operating_point``)
and each evaluation's per-image scores are labelled again at that threshold; nothing is
detected again.

    python bench/issue12_tail_count.py GROUP:MODEL:RESULT[:LINE] [...]

RESULT: a file whose first line is ``bench/issue12_rgb_shift.py``'s JSON for MODEL (its
``per_image`` scores and labels). LINE (optional): ``bench/issue12_line_normals.py``'s JSON
for MODEL, more good photos of the class at random poses, which only measure false alarms
(those whose pose was found; they set no threshold). Prints one row per class and variant,
then the means per group.
"""
import collections
import json
import sys

import numpy as np
from relabel import relabelled_rates

from core.anomaly.calibrate import image_operating_point, strip_examples

VARIANTS = {"every normal": {"tail_count": None}, "one per view": {"tail_count": "views"}}

rows = collections.defaultdict(lambda: collections.defaultdict(list))
print("| group | class | tail counted | threshold | tail bound | F1 | false alarms | recall | predicted false alarms | false alarms, line photos | false alarms, both |")
print("|---|---|---|---|---|---|---|---|---|---|---|")
for arg in sys.argv[1:]:
    group, model, result, *line = arg.split(":")
    line = [r["score"] for r in json.load(open(line[0])) if r["verdict"] != "uncertain"] if line else []
    with open(f"{model}/model.json") as f:
        cal = strip_examples(json.load(f)["calibration"])
    with open(result) as f:
        per_image = json.loads(f.readline())["per_image"]
    for name, change in VARIANTS.items():
        c = image_operating_point({**cal, **change})
        r = relabelled_rates(per_image, c["image_threshold"])
        v = {"f1": r["image_f1_at_threshold"], "false_alarm": r["false_alarm_rate"], "recall": r["recall"],
             "line": float(np.mean(np.asarray(line) > c["image_threshold"])) if line else float("nan")}
        goods = [sc for n, sc, lab in per_image if "/good/" in n and lab != "uncertain"] + line
        v["both"] = float(np.mean(np.asarray(goods) > c["image_threshold"]))
        rows[group][name].append(v)
        bound = c.get("tail_bound")
        print(f"| {group} | {model.rstrip('/').split('/')[-1]} | {name} | {c['image_threshold']:.3f} | "
              f"{'' if bound is None else f'{bound:.3f}'} | {v['f1']:.3f} | {v['false_alarm']:.0%} | "
              f"{v['recall']:.1%} | {c['predicted_false_alarm_rate']:.1%} | {v['line']:.1%} of {len(line)} | {v['both']:.1%} of {len(goods)} |")
for group, by in rows.items():
    for name, vs in by.items():
        m = {k: float(np.mean([v[k] for v in vs])) for k in ("f1", "false_alarm", "recall", "line", "both")}
        print(f"| **{group}, mean of {len(vs)}** | | {name} | | | {m['f1']:.3f} | {m['false_alarm']:.1%} | {m['recall']:.1%} | | {m['line']:.1%} | {m['both']:.1%} |")
