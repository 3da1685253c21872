"""Pose evaluation: errors, the coarse stage's hit rate and the pose confidence."""

import math

import torch

from core.anomaly import Detector
from core.evaluation import evaluate_pose
from core.evaluation.evaluate import image_displacement_px
from core.geometry import Camera
from core.geometry.se3 import se3_exp
from core.io import load_mad_test
from core.splat import GaussianCloud


def test_pose_evaluation_reports_coarse_hits_and_confidence(tiny_model, tiny_class, monkeypatch):
    det = Detector.load(tiny_model)
    items = [it for it in load_mad_test(tiny_class, 40) if it.label == 0][:2]
    res = evaluate_pose(det, items)
    assert res["queries"] == 2 and 0 <= res["coarse_hit_rate"] <= 1
    assert res["coarse_top_hit_rate"] <= res["coarse_hit_rate"]
    assert 0 < res["pose_agreement_mean"] <= 1
    assert 0 <= res["image_displacement_px_median"] < 2  # right poses: within a pixel or so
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


def test_a_turn_about_a_bars_long_axis_barely_moves_it_in_the_image():
    """The image displacement tells the rotations the image constrains from those it does
    not: the same angle about a thin bar's long axis moves it far less than about the
    viewing direction."""
    x = torch.linspace(-1, 1, 201)
    bar = torch.stack([x, 0.05 * torch.cos(7 * x), 0.05 * torch.sin(7 * x)], 1)
    cloud = GaussianCloud.from_points(bar, torch.full_like(bar, 0.5), 0.02, opacity=0.9)
    cam = Camera.look_at([0, -3.3, 0], [0, 0, 0], [0, 0, 1], 0.69, 128, 128)
    assert image_displacement_px(cloud, cam, cam.world_to_cam) == 0.0

    def turned(axis):  # the camera turned by 0.02 rad about a world axis through the origin
        xi = torch.zeros(6, dtype=torch.float64)
        xi[axis] = 0.02
        return cam.world_to_cam.double() @ se3_exp(xi)

    about_long = image_displacement_px(cloud, cam, turned(0))  # world x: the bar's axis
    about_view = image_displacement_px(cloud, cam, turned(1))  # world y: towards the camera
    assert 0 < about_long < 0.2 < about_view
    fx = cam.fx
    assert math.isclose(about_view, fx * 0.02 * 0.5 / 3.3, rel_tol=0.25)  # mean |x| of 0.5
