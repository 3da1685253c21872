from dataclasses import replace

import torch

import core.anomaly.detect as detect_module
from core.anomaly import Detector
from core.anomaly.agreement import most_agreeing, pose_agreement
from core.anomaly.detect import DetectConfig
from core.geometry.se3 import pose_errors
from core.pose import RefineConfig, refine
from core.pose.restarts import restart_at_working_size
from core.splat import render

from .test_long_axis import bar_missing_its_end


def test_a_start_refined_at_the_working_size_alone_keeps_a_bar_missing_its_end():
    """A bar missing the last 0.15 of its length, refined from its true pose through every
    level: the unmasked 32 px level pulls it 0.2 rad round. The same start refined at the
    working size only, masked, stays, and the choice among the two by agreement within the
    loss ratio keeps it (core.pose.restarts; with the last fifth missing the right pose
    costs twice the wrong one's loss and is not chosen)."""
    cloud, truth, query, config = bar_missing_its_end(0.85)
    config = replace(config, restart_outline_steps=0)  # the start itself only
    pulled = refine(cloud, [truth], query, config)
    assert pose_errors(pulled.cam_to_world, truth.cam_to_world)[0] > 0.15
    pulled.diagnostics.candidates_world_to_cam = [truth.world_to_cam]
    bg = torch.ones(3)
    found = restart_at_working_size(cloud, truth.with_pose(pulled.world_to_cam), pulled, query,
                                    config, bg)
    assert len(found) == 1 and found[0].renders > 0
    assert pose_errors(found[0].cam_to_world, truth.cam_to_world)[0] < 0.01
    pool = [pulled, *found]
    with torch.no_grad():
        agree = [pose_agreement(query, render(cloud, truth.with_pose(p.world_to_cam), bg).image)
                 for p in pool]
    assert most_agreeing([p.loss for p in pool], agree) == 1

    # nothing to refine: no starts, or no masked level at the working size
    pulled.diagnostics.candidates_world_to_cam = []
    assert restart_at_working_size(cloud, truth, pulled, query, config, bg) == []
    pulled.diagnostics.candidates_world_to_cam = [truth.world_to_cam]
    unmasked = RefineConfig(levels=(32, 64, 64), outlier_from_level=None,
                            iterations=(1, 1, 1), blur_sigma=(1.0, 0.5, 0.0),
                            jacobians=("flow", "fd", "fd"))
    assert restart_at_working_size(cloud, truth, pulled, query, unmasked, bg) == []


def test_the_most_agreeing_pose_is_chosen_among_those_near_the_lowest_loss():
    # the flip (index 2) agrees most but costs 6x: left out; index 1 within 1.6x wins
    assert most_agreeing([0.0034, 0.0046, 0.02], [0.98, 0.994, 0.996]) == 1
    assert most_agreeing([0.0034, 0.0046, 0.02], [0.98, 0.994, 0.996], ratio=10) == 1
    assert most_agreeing([0.0034, 0.0046, 0.02], [0.98, 0.994, 0.996], ratio=10, tie=0) == 2
    # agreements within the tie are one: the lower loss wins (a right pose beside a flip
    # that agrees 0.0008 more, the seed-97 bar's Missing/0)
    assert most_agreeing([0.00896, 0.00724], [0.9973, 0.9965]) == 1
    assert most_agreeing([0.00896, 0.00724], [0.9973, 0.9965], tie=0) == 0
    assert most_agreeing([0.0034, 0.0060], [0.98, 0.994]) == 0  # 1.76x: too costly
    assert most_agreeing([0.002, 0.002], [0.99, 0.99]) == 0  # a tie keeps the first
    for losses, agreements in (([], []), ([0.1], [0.9, 0.8])):
        try:
            most_agreeing(losses, agreements)
        except ValueError:
            continue
        raise AssertionError("expected a ValueError")


def test_the_detector_restarts_only_below_the_restart_level(tiny_model, monkeypatch):
    """Below the restart level (and with the switch on) the coarse starts are refined again;
    a restarted pose that agrees with fewer pixels is not kept."""
    calls = []

    def far_restart(cloud, camera, pose, query, config, background):
        calls.append("restart")
        w2c = pose.world_to_cam.clone()
        w2c[0, 3] += 0.8  # the part pushed out of most of its silhouette
        return [type(pose)(w2c, 0.0, 50, True)]  # the lowest loss, but it agrees less

    monkeypatch.setattr(detect_module, "restart_at_working_size", far_restart)
    view = Detector.load(tiny_model).model.holdout_views[1]
    quiet = DetectConfig(turn_when_uncertain=False, sides_when_doubtful=False,
                         masks_when_uncertain=False)
    for level, config, expected in ((1.01, quiet, True), (0.0, quiet, False),
                                    (1.01, DetectConfig(turn_when_uncertain=False,
                                                        sides_when_doubtful=False,
                                                        masks_when_uncertain=False,
                                                        restarts_when_doubtful=False), False)):
        det = Detector.load(tiny_model, config=config)
        det.uncertain_below, det.second_look_below, det.restart_below = 0.0, 0.0, level
        calls.clear()
        pose, _, timings = det.locate(det.working_image(view.image))
        assert calls == (["restart"] if expected else [])
        assert ("restart" in timings) == expected
        assert pose_errors(pose.cam_to_world, view.camera.cam_to_world)[1] < 0.5


def test_the_restart_choice_uses_the_configured_loss_ratio(tiny_model, monkeypatch):
    seen = []
    monkeypatch.setattr(detect_module, "restart_at_working_size",
                        lambda cloud, camera, pose, *rest: [pose])
    real = detect_module.most_agreeing
    monkeypatch.setattr(detect_module, "most_agreeing",
                        lambda losses, agreements, ratio, tie: seen.append((ratio, tie))
                        or real(losses, agreements, ratio, tie))
    view = Detector.load(tiny_model).model.holdout_views[1]
    det = Detector.load(tiny_model, config=DetectConfig(
        turn_when_uncertain=False, sides_when_doubtful=False, masks_when_uncertain=False,
        restart_loss_ratio=2.5, restart_agreement_tie=0.01))
    det.uncertain_below, det.second_look_below, det.restart_below = 0.0, 0.0, 1.01
    det.locate(det.working_image(view.image))
    assert seen == [(2.5, 0.01)]
    try:
        DetectConfig(restart_loss_ratio=0.9)
    except ValueError as e:
        assert "restart_loss_ratio" in str(e)
    else:
        raise AssertionError("a ratio below 1 would leave out even the lowest loss")
