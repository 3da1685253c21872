# ruff: noqa: E501  (a measurement script of a closing note)
"""What the second refinement after an exposure drift does to the pose. For each query under
each condition: the drift the exposure fit finds at the first pose, and the pose errors of
the first refinement and of a second one on the exposure-corrected photo (what detection does
when the drift is above ``DetectConfig.rerefine_drift``), with the loss of each on the
corrected photo, and the errors of a second refinement at the working size only (the
last two levels). Writes one record per query.

    python bench/issue17_rerefine_drift.py MODEL DATA nerf-val|nerf-test|mad LIMIT OUT.json plain,bright0.8,... [polish]

(the working-size-only refinement runs only with ``polish``). The first pose's loss is also
given on the photo before the correction: the share of it the correction explains.

Conditions: ``plain``, ``bright0.8`` / ``bright1.2`` (values times 0.8 / 1.2, clipped),
``gamma0.8`` / ``gamma1.2`` (values to the power 0.8 / 1.2).
"""
import json
import sys
from dataclasses import replace

import torch

from core.anomaly.detect import Detector
from core.evaluation.evaluate import subset
from core.geometry.se3 import pose_errors
from core.io import load_nerf_test
from core.io.layouts import load_test_items
from core.pose import refine
from core.splat.loss import photometric_loss
from core.splat.raster import render

CONDITIONS = {"plain": lambda x: x, "bright0.8": lambda x: (x * 0.8).clamp(0, 1),
              "bright1.2": lambda x: (x * 1.2).clamp(0, 1),
              "gamma0.8": lambda x: x.clamp(0, 1) ** 0.8,
              "gamma1.2": lambda x: x.clamp(0, 1) ** 1.2}

torch.set_num_threads(2)
model, data, kind, limit, out = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5]
det = Detector.load(model)
if kind.startswith("nerf-"):
    items = subset(load_nerf_test(data, det.working_size, split=kind[5:]), limit)
else:
    items = subset(load_test_items(data, det.working_size), limit)
# the variant: the second refinement at the working size only (the last two levels)
rc = det.config.refine
polish_cfg = replace(rc, levels=rc.levels[-2:], iterations=rc.iterations[-2:], jacobians=rc.jacobians[-2:],
                     blur_sigma=rc.blur_sigma[-2:], outlier_from_level=0 if rc.outlier_from_level is not None else None)
rows = []
for name in sys.argv[6].split(","):
    for it in items:
        query, alpha, _ = det.isolate(det.working_image(CONDITIONS[name](it.image)))
        first, _ = det.estimate_pose(query)
        c = det.compare(query, first, alpha, None)
        start = det.model.train_views[0].camera.with_pose(first.world_to_cam)
        second = refine(det.cloud, [start], c.query, det.config.refine, det.background)
        polish = refine(det.cloud, [start], c.query, polish_cfg, det.background) if "polish" in sys.argv[7:] else second
        truth = it.camera.cam_to_world
        r2, t2 = pose_errors(polish.cam_to_world, truth)
        (r0, t0), (r1, t1) = pose_errors(first.cam_to_world, truth), pose_errors(second.cam_to_world, truth)
        # the first pose's loss on the corrected photo, as the refinement states its own (unclamped)
        shown = render(det.cloud, det.pose_camera(first), det.background).image
        l0 = float(photometric_loss(shown, c.query))
        # ... and on the photo before the correction: how much of the loss the correction explains
        lu = float(photometric_loss(shown, query))
        rows.append(dict(cond=name, name=it.name, drift=c.exposure.drift, r0=r0, t0=t0, r1=r1, t1=t1, lu=lu, l0=l0, l1=second.loss, r2=r2, t2=t2))
        print(f"{name} {it.name}: drift {c.exposure.drift:.3f}, rotation {r0:.4f} -> {r1:.4f}, translation {t0:.4f} -> {t1:.4f}, first pose's loss uncorrected {lu:.5f} corrected {l0:.5f} ({1 - l0 / lu:.1%} explained), second {second.loss:.5f}; at the working size only {r2:.4f} / {t2:.4f}", flush=True)
json.dump(rows, open(out, "w"))
