# ruff: noqa: B023, E501, E701, E702, E741  (a one-off measurement script of a closing note)
"""eval-pose of one model under coarse-search variants, interleaved per query set."""
import json
import sys

import torch

from core.anomaly import Detector
from core.anomaly.detect import DetectConfig
from core.evaluation import evaluate_pose
from core.evaluation.evaluate import subset
from core.io.layouts import load_test_items
from core.pose import CoarseConfig

torch.set_num_threads(2)
model, data, limit = sys.argv[1], sys.argv[2], int(sys.argv[3])
variants = {"default": CoarseConfig()}
for v in sys.argv[4:]:
    k, h = (int(x) for x in v.split("x"))
    variants[v] = CoarseConfig(top_k=k, hypotheses=h)
out = {}
for name, cc in variants.items():
    det = Detector.load(model, config=DetectConfig(coarse=cc))
    items = subset(load_test_items(data, det.working_size), limit)
    r = evaluate_pose(det, items)
    out[name] = r
    print(name, json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()}), flush=True)
