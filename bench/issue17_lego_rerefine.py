# ruff: noqa: E501  (a measurement script of a closing note)
"""Lego's pose errors with and without the second refinement after an exposure drift: each
test view located as detection locates it, and, where that re-refined, located again
without it. Prints the means of both.

    python bench/issue17_lego_rerefine.py MODEL NERF_DIR [LIMIT]
"""
import sys

import numpy as np
import torch

from core.anomaly.detect import Detector
from core.evaluation.evaluate import subset
from core.geometry.se3 import pose_errors
from core.io import load_nerf_test

torch.set_num_threads(2)
det = Detector.load(sys.argv[1])
items = subset(load_nerf_test(sys.argv[2], det.working_size), int(sys.argv[3]) if len(sys.argv) > 3 else 40)
without, with_, again = [], [], 0
for it in items:
    work = det.working_image(it.image)
    pose, c, stages, _ = det.locate_photo(work)
    truth = it.camera.cam_to_world
    with_.append(pose_errors(pose.cam_to_world, truth))
    if "rerefine" in stages:
        again += 1
        first, _ = det.estimate_pose(det.isolate(work)[0])
        without.append(pose_errors(first.cam_to_world, truth))
    else:
        without.append(with_[-1])
    print(f"{it.name}: drift {c.exposure.drift:.3f}, re-refined {'rerefine' in stages}, translation {without[-1][1]:.4f} -> {with_[-1][1]:.4f}", flush=True)
w, o = np.array(with_), np.array(without)
print(f"{again} of {len(items)} re-refined; mean translation / rotation without the second refinement "
      f"{o[:, 1].mean():.5f} / {o[:, 0].mean():.5f} rad, with it {w[:, 1].mean():.5f} / {w[:, 0].mean():.5f} rad")
