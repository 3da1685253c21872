# ruff: noqa: E501  (a measurement script of a closing note)
"""eval-pose of one model under coarse-search / refinement variants, one after another on the
same queries. A variant is ``name:key=value,...`` with keys ``k`` (retrieval candidates
confirmed, CoarseConfig.top_k), ``h`` (hypotheses), ``pnp`` (CoarseConfig.pnp, 0 or 1), ``fin`` (RefineConfig.finalists),
``screen`` (RefineConfig.screen_iterations), ``tfin`` (RefineConfig.turn_finalists), ``ofl`` (RefineConfig.outlier_from_level),
``levels``, ``its``, ``blur``, ``jac`` (RefineConfig's per-level tuples, ``/``-separated), ``tol``
(RefineConfig.tolerance), ``mindec`` (RefineConfig.min_decrease), ``othr`` / ``ow`` (RefineConfig.outlier_threshold / outlier_width), ``rob`` (RefineConfig.robust_scale), ``robl``
(RefineConfig.robust_from_level), ``turn`` (DetectConfig.turn_when_uncertain, 0 or 1: turns about the
part's long axis where the pose agreement is below the calibrated uncertain level), ``sides``
(DetectConfig.sides_when_doubtful, 0 or 1: the pose's other sides below the second-look level). ``SPLIT=val`` in the
environment takes a NeRF scene's val split instead of its test split (choices on val,
figures on test). ``T`` in the environment: torch threads (default 2; 1 for two jobs side by side).

    python bench/issue17_pose_variants.py MODEL CLASS LIMIT [default] [wide:k=16,h=8] [ofl1:ofl=1]
"""
import json
import os
import sys
from dataclasses import replace

import torch

from core.anomaly import Detector
from core.anomaly.detect import DetectConfig
from core.evaluation import evaluate_pose
from core.evaluation.evaluate import subset
from core.io.layouts import load_nerf_test, load_test_items

torch.set_num_threads(int(os.environ.get("T", "2")))
model, data, limit = sys.argv[1], sys.argv[2], int(sys.argv[3])
base = DetectConfig()
coarse_keys = {"k": "top_k", "h": "hypotheses", "pnp": "pnp"}
refine_keys = {"ow": "outlier_width", "rep": "repeat_unconverged", "fin": "finalists", "tfin": "turn_finalists", "screen": "screen_iterations", "ofl": "outlier_from_level",
               "robl": "robust_from_level"}
tuple_keys = {"levels": ("levels", int), "its": ("iterations", int),
              "blur": ("blur_sigma", float), "jac": ("jacobians", str)}
float_keys = {"othr": "outlier_threshold", "tol": "tolerance", "mindec": "min_decrease", "rob": "robust_scale"}
split = os.environ.get("SPLIT")
for spec in sys.argv[4:] or ["default"]:
    name, _, body = spec.partition(":")
    kv = dict(p.split("=") for p in body.split(",") if p)
    coarse = replace(base.coarse, **{coarse_keys[k]: int(v) for k, v in kv.items()
                                     if k in coarse_keys})
    refine_cfg = replace(base.refine, **{refine_keys[k]: int(v) for k, v in kv.items()
                                         if k in refine_keys},
                         **{tuple_keys[k][0]: tuple(map(tuple_keys[k][1], v.split("/")))
                            for k, v in kv.items() if k in tuple_keys},
                         **{float_keys[k]: float(v) for k, v in kv.items() if k in float_keys})
    det = Detector.load(model, config=replace(base, coarse=coarse, refine=refine_cfg,
                                              turn_when_uncertain=bool(int(kv.get("turn", 1))),
                                              sides_when_doubtful=bool(int(kv.get("sides", 1)))))
    items = subset(load_nerf_test(data, det.working_size, split) if split
                   else load_test_items(data, det.working_size), limit)
    r = evaluate_pose(det, items)
    print(name, json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()}), flush=True)
