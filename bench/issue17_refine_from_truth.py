# ruff: noqa: E501  (a measurement script of a closing note)
"""Where the refinement leaves a right pose: each query's pose is refined from its *true*
camera (no coarse stage), and the cost of each level (as the refinement computes it: blurred,
Cauchy after the screening, blob masks from ``outlier_from_level``) is printed at the truth
and at the pose the refinement ended at, with the working-size photometric loss and the pose
agreement (``core.anomaly.detect.pose_agreement``) of both.

    python bench/issue17_refine_from_truth.py MODEL CLASS_DIR NAME,NAME,... [ofl=N] [width=N]

NAME: a substring of the test image's name (``Missing/1``); ``ofl=N`` refines with
``RefineConfig.outlier_from_level = N``, ``width=N`` with
``RefineConfig.outlier_width = N`` (odd), ``ss=N`` with ``RefineConfig.supersample = N``.
The level costs are those of renders supersampled as the refinement makes them. OMP_NUM_THREADS sets the torch threads (2 when unset).
"""
import os
import sys
from dataclasses import replace

import torch

import core.pose.lm as lm
from core.anomaly import Detector
from core.anomaly.agreement import pose_agreement
from core.evaluation.evaluate import pose_errors
from core.io.layouts import load_test_items
from core.pose import PoseResult
from core.pose.refine import refine
from core.splat import photometric_loss, render

torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", 2)))
det = Detector.load(sys.argv[1])
cfg = det.config.refine
for arg in sys.argv[4:]:
    key, _, value = arg.partition("=")
    if key == "ofl":
        cfg = replace(cfg, outlier_from_level=int(value))
    elif key == "ss":
        cfg = replace(cfg, supersample=int(value))
    elif key == "width":
        cfg = replace(cfg, outlier_width=int(value))
names = sys.argv[3].split(",")
items = [it for it in load_test_items(sys.argv[2], det.working_size) if any(n in it.name for n in names)]
for it in items:
    q = det.working_image(it.image)
    truth = it.camera.scaled(*det.working_size).to(det.device)
    start = det.model.train_views[0].camera.with_pose(truth.world_to_cam)
    found = refine(det.cloud, [start], q, cfg, det.background)
    rot, trans = pose_errors(found.cam_to_world, it.camera.cam_to_world)
    at_truth = PoseResult(truth.world_to_cam, 0.0, 0, True)
    agree = [pose_agreement(c.query, c.rendered) for c in (det.compare(q, at_truth), det.compare(q, found))]
    loss = [float(photometric_loss(render(det.cloud, det.pose_camera(p), det.background).image, q))
            for p in (at_truth, found)]
    print(f"{it.name}: refined from the truth to rot {rot:.3f} rad, trans {trans:.3f}; "
          f"agreement truth {agree[0]:.3f} / found {agree[1]:.3f}; photometric loss "
          f"{loss[0]:.4f} / {loss[1]:.4f}")
    for li, (side, _, sigma, _) in enumerate(lm.levels_for(cfg, max(det.working_size))):
        level = lm.Level(det.cloud, start, q, side, sigma, det.background, truth.world_to_cam,
                         cfg.supersample)
        costs = []
        for pose in (truth.world_to_cam, found.world_to_cam):
            r, _ = level.evaluate(pose)
            if cfg.outlier_from_level is not None and li >= cfg.outlier_from_level:
                level.mask_outliers(r, cfg.outlier_threshold, cfg.outlier_width)
                r = level.evaluate(pose)[0]
                level.weight = None
            costs.append(lm.robust_cost(r, cfg.robust_scale if li >= cfg.robust_from_level else None))
        print(f"  level {li} ({side} px, blur {sigma}): cost truth {costs[0]:.5f} / found {costs[1]:.5f}")
