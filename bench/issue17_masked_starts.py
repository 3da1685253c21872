# ruff: noqa: E501  (a measurement script of a closing note)
"""Which coarse hypotheses of a query lead the masked refinement (``coarse_outliers``) to the
truth: per named query, each hypothesis's rotation error to the true camera, and where the
masked refinement from that hypothesis alone ends (rotation error, pose agreement, its own
cost), and the pick of the masked search as it was before ``DetectConfig.masked_finalists``
(two finalists, chosen after the second level).

    python bench/issue17_masked_starts.py MODEL CLASS Missing/1,Missing/2
"""
import sys
from dataclasses import replace

import torch

from core.anomaly import Detector
from core.anomaly.agreement import pose_agreement
from core.geometry.se3 import pose_errors
from core.io.layouts import load_test_items
from core.pose import refine

det = Detector.load(sys.argv[1])
masked = replace(det.config.refine, coarse_outliers=True)
names = sys.argv[3].split(",")
for it in load_test_items(sys.argv[2], det.working_size):
    if not any(it.name.endswith(n + ".png") for n in names):
        continue
    work = det.working_image(it.image)
    query, alpha, _ = det.isolate(work)
    c2w_truth = it.camera.cam_to_world.double()

    def err(w2c, c2w_truth=c2w_truth):
        return pose_errors(torch.linalg.inv(w2c.double()), c2w_truth)[0]

    hyps = det.coarse.search(query)
    together = refine(det.cloud, [h.camera for h in hyps], query, masked, det.background)
    print(f"{it.name}: {len(hyps)} hypotheses; the masked search picks #{together.hypothesis} -> {err(together.world_to_cam):.3f} rad", flush=True)
    for k, h in enumerate(hyps):
        p = refine(det.cloud, [h.camera], query, masked, det.background)
        c = det.compare(query, p, alpha)
        print(f"  #{k:2d} start {err(h.camera.world_to_cam):.3f} -> {err(p.world_to_cam):.3f} agreement {pose_agreement(c.query, c.rendered):.3f} cost {p.loss:.5f}", flush=True)
