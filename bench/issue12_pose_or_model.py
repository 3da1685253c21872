# ruff: noqa: E501  (a measurement script of a closing note)
"""Is a high normal score the pose's fault or the model's? For each held-out view of a model:
the image score at the estimated pose and at the view's true camera; for test queries with
known cameras: the rotation error of the estimated pose and of a refinement started at the
true camera (where the objective's own optimum lies), and the image score at the estimated
pose and at the true camera.

    python bench/issue12_pose_or_model.py MODEL CLASS [LIMIT [TEST_IMAGE ...]]
"""
import sys

import torch

from core.anomaly import Detector
from core.evaluation.evaluate import subset
from core.geometry.se3 import pose_errors
from core.io.layouts import load_test_items
from core.pose import PoseResult, refine

torch.set_num_threads(2)
det = Detector.load(sys.argv[1])
limit = int(sys.argv[3]) if len(sys.argv) > 3 else 10
c2w = lambda w: torch.linalg.inv(w.double())  # noqa: E731
print("held-out views: score at the estimated pose / at the true camera, rotation error (rad)")
for v in det.model.holdout_views:
    q = det.working_image(v.image)
    pose, c, _ = det.locate(q)
    true = det.compare(q, PoseResult(v.camera.world_to_cam, 0.0, 0, True))
    rot = pose_errors(c2w(pose.world_to_cam), c2w(v.camera.world_to_cam))[0]
    print(f"  {float(det.combine(c.terms).max()):7.1f} / {float(det.combine(true.terms).max()):7.1f}  {rot:.4f}", flush=True)
print("test queries: rotation error of the estimated pose / of a refinement from the truth; "
      "the calibrated image score at the estimated pose / at the true camera")
names = sys.argv[4:]  # named test images only, e.g. test/good/1.png (default: LIMIT of them)
items = load_test_items(sys.argv[2], det.working_size, masks=det.mode != "scene")
for it in [i for i in items if i.name in names] if names else subset(items, limit):
    q = det.working_image(it.image).to(det.device)
    truth = c2w(it.camera.world_to_cam)
    pose, _ = det.estimate_pose(q)
    start = det.model.train_views[0].camera.with_pose(it.camera.world_to_cam).scaled(q.shape[-1], q.shape[-2])
    again = refine(det.cloud, [start], q, det.config.refine, det.background)
    at_truth = PoseResult(it.camera.world_to_cam, 0.0, 0, True)
    score = lambda p, q=q: float(det.anomaly_map(det.compare(q, p), p).max())  # noqa: E731
    print(f"  {it.name:22s} {pose_errors(c2w(pose.world_to_cam), truth)[0]:.4f} / {pose_errors(c2w(again.world_to_cam), truth)[0]:.4f}"
          f"   score {score(pose):.2f} / {score(at_truth):.2f}", flush=True)
