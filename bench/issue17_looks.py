# ruff: noqa: E501  (a measurement script of a closing note)
"""Every pose the detector compares for a query (first pose, re-refined, each look), with its
rotation error to the truth, agreement, uncovered part and drawn-on-background pixel counts;
and the pose refined from the true camera, unmasked and with the coarse levels masked.
    python bench/issue17_looks.py MODEL CLASS TYPE[,TYPE...]
"""
import sys
from dataclasses import replace

import torch

from core.anomaly import Detector
from core.anomaly import detect as D
from core.anomaly.agreement import pose_agreement
from core.geometry.se3 import pose_errors
from core.io.layouts import load_test_items
from core.pose import refine
from core.pose.silhouette import foreground

det = Detector.load(sys.argv[1])
seen = []
orig = D.Detector.compare
def compare(self, query, pose, query_alpha=None, raw=None):
    c = orig(self, query, pose, query_alpha, raw)
    seen.append((pose, c))
    return c
D.Detector.compare = compare
def counts(c):
    qfg = foreground(c.query)
    return int((qfg & (c.alpha < 0.5)).sum()), int((~qfg & (c.alpha >= 0.5)).sum())
types = sys.argv[3].split(",")
for it in load_test_items(sys.argv[2], det.working_size):
    if it.defect_type not in types:
        continue
    seen.clear()
    work = det.working_image(it.image)
    pose, c, timings, _ = det.locate_photo(work)
    truth = torch.linalg.inv(it.camera.cam_to_world.double())
    def err(p, truth=truth):
        return pose_errors(torch.linalg.inv(p.world_to_cam.double()), torch.linalg.inv(truth))[0]
    stages = [k for k in timings if k in ("rerefine", "masked", "turn", "sides")]
    line = [f"{it.name:18s} final {err(pose):.3f} a {pose_agreement(c.query, c.rendered):.3f} u/d {counts(c)} stages {stages} |"]
    for p, cc in seen:
        line.append(f"{err(p):.3f} a {pose_agreement(cc.query, cc.rendered):.3f} u/d {counts(cc)}")
    query, alpha, _ = det.isolate(work)
    start = det.model.train_views[0].camera.with_pose(truth.to(pose.world_to_cam))
    ft = refine(det.cloud, [start], query, det.config.refine, det.background)
    ct = orig(det, query, ft, alpha)
    line.append(f"|| from truth {err(ft):.3f} a {pose_agreement(ct.query, ct.rendered):.3f} u/d {counts(ct)}")
    fm = refine(det.cloud, [start], query, replace(det.config.refine, coarse_outliers=True), det.background)
    cm = orig(det, query, fm, alpha)
    line.append(f"masked {err(fm):.3f} a {pose_agreement(cm.query, cm.rendered):.3f} u/d {counts(cm)}")
    print(" ".join(line), flush=True)
