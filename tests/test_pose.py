import math

import torch

from core.camera import Camera
from core.detect import Detector
from core.gaussians import GaussianCloud
from core.raster import render
from core.refine import RefineConfig, refine
from core.se3 import pose_errors, se3_exp


def blob_scene(n=1500, seed=0):
    g = torch.Generator().manual_seed(seed)
    pts = torch.randn(n, 3, generator=g) * 0.35
    pts[:, 0] *= 1.6  # not symmetric: the pose is determined
    pts[:, 2] += 0.3 * (pts[:, 0] > 0).float()
    return GaussianCloud.from_points(pts, torch.rand(n, 3, generator=g), 0.05, opacity=0.8)


def test_lm_refinement_recovers_a_small_perturbation():
    torch.manual_seed(0)
    cloud = blob_scene()
    start = Camera.look_at([0, -4, 1], [0, 0, 0], [0, 0, 1], math.radians(40), 48, 48)
    truth = se3_exp(torch.tensor([0.04, -0.03, 0.05, 0.08, -0.05, 0.06])) @ start.world_to_cam
    with torch.no_grad():
        query = render(cloud, start.with_pose(truth)).image
    before = pose_errors(start.cam_to_world, torch.linalg.inv(truth))
    config = RefineConfig(levels=(24, 48), iterations=(10, 6), blur_sigma=(1.0, 0.5))
    res = refine(cloud, [start], query, config)
    rot, trans = pose_errors(res.cam_to_world, torch.linalg.inv(truth))
    assert before[0] > 0.05
    assert rot < 2e-3 and trans < 1e-2, (rot, trans)
    assert res.renders > 0 and res.loss < 0.01


def test_lm_picks_the_better_hypothesis():
    cloud = blob_scene(seed=1)
    good = Camera.look_at([0, -4, 1], [0, 0, 0], [0, 0, 1], math.radians(40), 32, 32)
    bad = Camera.look_at([4, 0, 1], [0, 0, 0], [0, 0, 1], math.radians(40), 32, 32)
    with torch.no_grad():
        query = render(cloud, good).image
    res = refine(cloud, [bad, good], query, RefineConfig(levels=(16, 32), iterations=(6, 3),
                                                         blur_sigma=(1.0, 0.5)))
    assert res.hypothesis == 1


def test_paper_refinement_reduces_the_loss():
    cloud = blob_scene(seed=2)
    start = Camera.look_at([0, -4, 1], [0, 0, 0], [0, 0, 1], math.radians(40), 32, 32)
    truth = se3_exp(torch.tensor([0.02, 0.0, -0.02, 0.03, 0.0, 0.0])) @ start.world_to_cam
    with torch.no_grad():
        query = render(cloud, start.with_pose(truth)).image
    res = refine(cloud, [start], query, RefineConfig(method="paper", steps=60))
    before = pose_errors(start.cam_to_world, torch.linalg.inv(truth))[0]
    after = pose_errors(res.cam_to_world, torch.linalg.inv(truth))[0]
    assert res.renders == 61 and after < 0.5 * before


def test_coarse_search_finds_the_training_view(tiny_model):
    det = Detector.load(tiny_model)
    for k in (0, 7, 20):
        view = det.model.train_views[k]
        hyps = det.coarse.search(view.image)
        assert hyps[0].view_index == k
        rot, trans = pose_errors(hyps[0].camera.cam_to_world, view.camera.cam_to_world)
        assert rot < 0.02 and trans < 0.05


def test_detector_pose_on_a_held_out_view(tiny_model):
    det = Detector.load(tiny_model)
    view = det.model.holdout_views[1]
    pose, timings = det.estimate_pose(view.image)
    rot, trans = pose_errors(pose.cam_to_world, view.camera.cam_to_world)
    assert rot < 0.05 and trans < 0.15, (rot, trans)
    assert set(timings) == {"coarse", "refine"}
