# ruff: noqa: B023, E501, E701, E702, E741  (a one-off measurement script of a closing note)
import glob
import json
import sys

import numpy as np

rows = []
for p in sorted(glob.glob(f"{sys.argv[1] if len(sys.argv) > 1 else '/tmp/report'}/eval-0*.json")):
    d = json.load(open(p)); a = d["after"]; b = d["before"]
    name = p.split("eval-")[1][:-5]
    rows.append((name, d))
print("| class | image AUROC | pixel AUROC | AUPRO | F1 before -> after | false alarms before -> after | recall before -> after | uncertain | s/image | train s |")
print("|---|---|---|---|---|---|---|---|---|---|")
keys = []
for name, d in rows:
    a, b = d["after"], d["before"]
    print(f"| {name} | {a['image_auroc']:.3f} | {a['pixel_auroc']:.3f} | {a['aupro']:.3f} | {b['image_f1_at_threshold']:.3f} -> {a['image_f1_at_threshold']:.3f} | {100*b['false_alarm_rate']:.0f} % -> {100*a['false_alarm_rate']:.0f} % | {100*b['recall']:.0f} % -> {100*a['recall']:.0f} % | {100*a['uncertain_rate']:.1f} % | {a['seconds_per_image_median']:.2f} | {d['training']['seconds']:.0f} |")
def m(f): return np.mean([f(d) for _, d in rows])
print(f"| **mean** | {m(lambda d: d['after']['image_auroc']):.3f} | {m(lambda d: d['after']['pixel_auroc']):.3f} | {m(lambda d: d['after']['aupro']):.3f} | {m(lambda d: d['before']['image_f1_at_threshold']):.3f} -> {m(lambda d: d['after']['image_f1_at_threshold']):.3f} | {100*m(lambda d: d['before']['false_alarm_rate']):.0f} % -> {100*m(lambda d: d['after']['false_alarm_rate']):.0f} % | {100*m(lambda d: d['before']['recall']):.0f} % -> {100*m(lambda d: d['after']['recall']):.0f} % | {100*m(lambda d: d['after']['uncertain_rate']):.1f} % | {m(lambda d: d['after']['seconds_per_image_median']):.2f} | |")
print()
print("| defect type | image AUROC | pixel AUROC | AUPRO | recall before -> after | F1 before -> after |")
print("|---|---|---|---|---|---|")
for t in ("Burrs", "Missing", "Stains"):
    f = lambda k, d: d["after"]["per_type"][t][k]
    print(f"| {t} | {m(lambda d: f('image_auroc', d)):.3f} | {m(lambda d: f('pixel_auroc', d)):.3f} | {m(lambda d: f('aupro', d)):.3f} | {100*m(lambda d: d['before_per_type'][t]['recall']):.0f} % -> {100*m(lambda d: f('recall', d)):.0f} % | {m(lambda d: d['before_per_type'][t]['image_f1_at_threshold']):.3f} -> {m(lambda d: f('image_f1_at_threshold', d)):.3f} |")
