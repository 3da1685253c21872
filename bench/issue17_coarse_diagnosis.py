# ruff: noqa: E501  (a measurement script of a closing note)
"""Where the right basin is in the coarse stage, per query with a known camera: the final
rotation error, the rank (by descriptor) of the training view nearest the truth and its
angle, the angles of the 8 best retrieved views, the hypotheses handed to refinement (angle
to the truth) with their screening costs (x 1e3), and the hypothesis that won.

    python bench/issue17_coarse_diagnosis.py MODEL CLASS LIMIT
"""
import sys

import torch

from core.anomaly import Detector
from core.evaluation.evaluate import subset
from core.geometry.se3 import pose_errors
from core.io.layouts import load_test_items

torch.set_num_threads(2)
det = Detector.load(sys.argv[1])
items = subset(load_test_items(sys.argv[2], det.working_size), int(sys.argv[3]))
views = det.model.train_views
c2w = lambda w2c: torch.linalg.inv(w2c.double())  # noqa: E731
for it in items:
    q = det.working_image(it.image)
    truth = c2w(it.camera.world_to_cam)
    sims = det.coarse.descriptors @ det.extractor.global_descriptor(q[None]).cpu()[0]
    order = torch.argsort(sims, descending=True).tolist()
    ang = [pose_errors(c2w(views[i].camera.world_to_cam), truth)[0] for i in order]
    nearest = min(range(len(ang)), key=lambda k: ang[k])
    pose, _ = det.estimate_pose(q)
    r, t = pose_errors(c2w(pose.world_to_cam), truth)
    hy = [pose_errors(c2w(w), truth)[0] for w in pose.diagnostics.candidates_world_to_cam]
    print(f"{it.name:20s} final rot {r:.3f} | nearest view rank {nearest} ({ang[nearest]:.2f} rad) | top8 {[round(a,2) for a in ang[:8]]} | hyps {[round(a,2) for a in hy]} costs {[round(c*1e3,2) for c in pose.diagnostics.screen_costs]} won {pose.hypothesis}", flush=True)
