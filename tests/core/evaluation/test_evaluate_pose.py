"""Pose evaluation: errors, the coarse stage's hit rate and the pose confidence."""

import torch

from core.anomaly import Detector
from core.evaluation import evaluate_pose
from core.io import load_mad_test


def test_pose_evaluation_reports_coarse_hits_and_confidence(tiny_model, tiny_class, monkeypatch):
    det = Detector.load(tiny_model)
    items = [it for it in load_mad_test(tiny_class, 40) if it.label == 0][:2]
    res = evaluate_pose(det, items)
    assert res["queries"] == 2 and 0 <= res["coarse_hit_rate"] <= 1
    assert res["coarse_top_hit_rate"] <= res["coarse_hit_rate"]
    assert 0 < res["pose_agreement_mean"] <= 1
    if res["success_rate"] == 1.0:
        assert res["confidence_auroc_agreement"] is None  # nothing to separate

    # a pose search that ends far off (a start turned half-way round) on one query:
    # counted as a failure, and its confidence is below the right pose's
    far = det.model.train_views[len(det.model.train_views) // 2].camera.world_to_cam
    real = Detector.estimate_pose
    calls = []

    def sometimes_lost(self, query):
        pose, t = real(self, query)
        calls.append(1)
        if len(calls) == 2:
            pose.world_to_cam = far.clone()
        return pose, t

    monkeypatch.setattr(Detector, "estimate_pose", sometimes_lost)
    res = evaluate_pose(det, items)
    if res["success_rate"] == 0.5:  # the first query's pose was right
        assert res["confidence_auroc_agreement"] == 1.0
    assert res["success_rate"] <= 0.5


def test_coarse_starts_are_recorded(tiny_model, tiny_class):
    det = Detector.load(tiny_model)
    it = load_mad_test(tiny_class, 40)[0]
    pose, _ = det.estimate_pose(det.working_image(it.image))
    starts = pose.diagnostics.candidates_world_to_cam
    assert 1 <= len(starts) <= det.coarse.config.hypotheses
    assert torch.equal(starts[pose.hypothesis], pose.diagnostics.coarse_world_to_cam)
