# ruff: noqa: E501  (a measurement script of a closing note)
"""What the line's own good photos do to the verdicts: the first K of a class's extra good
photos (``bench/issue12_line_normals.py``, random poses) join the normals of the image
threshold, as ``POST /models/{id}/good-photos`` adds them (``with_good_scores``); the false
alarms are counted on the photos left over and the class's good test images, the recall on
its defective test images. Nothing is detected again: the scores do not depend on the
threshold.

    python bench/issue12_line_split.py K[/FROM] GROUP:MODEL:RESULT:LINE [...]

RESULT: ``bench/issue12_rgb_shift.py``'s JSON for MODEL (first line). K=0: the held-out
views alone (today's default). FROM (default K): the false alarms are counted on the photos
from the FROM-th on, so that several K can be compared on the same photos.
"""
import collections
import json
import sys

import numpy as np
from relabel import relabelled_rates

from core.anomaly.calibrate import image_operating_point, strip_examples, with_good_scores

k, start = (int(x) for x in (sys.argv[1] + "/" + sys.argv[1].split("/")[0]).split("/")[:2])
assert start >= k, "the photos that set the threshold cannot count its false alarms"
rows = collections.defaultdict(list)
print(f"| group | class | threshold, {k} line photos | F1 | false alarms, test | recall | false alarms, test and line photos from the {start}th |")
print("|---|---|---|---|---|---|---|")
for arg in sys.argv[2:]:
    group, model, result, line = arg.split(":")
    line = [r["score"] for r in json.load(open(line)) if r["verdict"] != "uncertain"]
    with open(f"{model}/model.json") as f:
        cal = image_operating_point({**strip_examples(json.load(f)["calibration"]), "tail_count": "views"})
    if k:
        cal = with_good_scores(cal, line[:k])
    t = cal["image_threshold"]
    with open(result) as f:
        per_image = json.loads(f.readline())["per_image"]
    r = relabelled_rates(per_image, t)
    goods = [s for n, s, lab in per_image if "/good/" in n and lab != "uncertain"] + line[start:]
    v = {"f1": r["image_f1_at_threshold"], "fa": r["false_alarm_rate"], "recall": r["recall"],
         "both": float(np.mean(np.asarray(goods) > t)), "n": len(goods)}
    rows[group].append(v)
    print(f"| {group} | {model.rstrip('/').split('/')[-1]} | {t:.3f} | {v['f1']:.3f} | {v['fa']:.0%} | {v['recall']:.1%} | {v['both']:.1%} of {v['n']} |")
for group, vs in rows.items():
    m = {key: float(np.mean([v[key] for v in vs])) for key in ("f1", "fa", "recall", "both")}
    print(f"| **{group}, mean of {len(vs)}** | | | {m['f1']:.3f} | {m['fa']:.1%} | {m['recall']:.1%} | {m['both']:.1%} |")
