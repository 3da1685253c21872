import math
from dataclasses import replace

import pytest
import torch

import core.anomaly.detect as detect_module
from core.anomaly import Detector
from core.anomaly.detect import DetectConfig
from core.geometry import Camera
from core.geometry.se3 import pose_errors
from core.pose import PoseResult, RefineConfig, refine
from core.pose.long_axis import (
    long_axis,
    other_sides,
    turn_about_long_axis,
    turned,
    working_levels,
)
from core.splat import GaussianCloud, render


def bar_cloud(seed=0):
    """A grey bar 2.0 x 0.3 x 0.3 along x with a row of dark studs on top (they show how
    far it is turned about its long axis)."""
    g = torch.Generator().manual_seed(seed)
    n = 3000
    u = torch.rand(n, 3, generator=g) - 0.5
    face = torch.randint(0, 3, (n,), generator=g)
    u[torch.arange(n), face] = torch.where(torch.rand(n, generator=g) < 0.5, -0.5, 0.5)
    box = u * torch.tensor([2.0, 0.3, 0.3])
    studs = torch.stack([torch.linspace(-0.85, 0.85, 8), torch.zeros(8), torch.full((8,), 0.19)], 1)
    knobs = (studs[:, None] + 0.035 * torch.randn(8, 60, 3, generator=g)).reshape(-1, 3)
    rgb = torch.cat([torch.full((n, 3), 0.45), torch.full((len(knobs), 3), 0.1)])
    return GaussianCloud.from_points(torch.cat([box, knobs]), rgb, 0.03, opacity=0.9)


def short_config():
    """Three levels, one LM step at each working-size level; a turn's screens: two steps at
    the working size, and two at 32 px then two at 64 px."""
    return RefineConfig(levels=(32, 64, 64), iterations=(8, 1, 1), blur_sigma=(1.0, 0.5, 0.0),
                        jacobians=("flow", "fd", "fd"), outlier_from_level=1,
                        turn_screens=((0, 2), (2, 2)))


def bar_case():
    cloud = bar_cloud()
    truth = Camera.look_at([0.8, -3.5, 1.2], [0, 0, 0], [0, 0, 1], math.radians(40), 64, 64)
    with torch.no_grad():
        query = render(cloud, truth).image
    return cloud, truth, query


def bar_missing_its_end(cut: float):
    """(cloud, true camera, query, config): the bar's photo at 64 px without the part of it
    beyond ``x = cut``, and a three-level refinement masked from 64 px."""
    cloud = bar_cloud()
    truth = Camera.look_at([0.8, -3.5, 1.2], [0, 0, 0], [0, 0, 1], math.radians(40), 64, 64)
    with torch.no_grad():
        query = render(cloud.subset(cloud.means[:, 0] < cut), truth).image
    config = RefineConfig(levels=(32, 64, 64), iterations=(12, 6, 6), blur_sigma=(1.0, 0.5, 0.0),
                          jacobians=("flow", "fd", "fd"), outlier_from_level=1,
                          repeat_unconverged=0)
    return cloud, truth, query, config


def test_masks_at_the_coarse_levels_keep_a_bar_missing_its_end_in_place():
    """A bar whose last fifth is missing, refined from its true pose: unmasked at 32 px,
    the missing end pulls the pose 0.4 rad round; masked there too, the pose stays (the
    tuning bar's Missing images, docs/RESULTS.md, twenty-third session)."""
    cloud, truth, query, config = bar_missing_its_end(0.6)
    masked = refine(cloud, [truth], query, replace(config, coarse_outliers=True))
    plain = refine(cloud, [truth], query, config)
    assert pose_errors(masked.cam_to_world, truth.cam_to_world)[0] < 0.02
    assert pose_errors(plain.cam_to_world, truth.cam_to_world)[0] > 0.2


def test_the_long_axis_is_the_bar_s_length_through_its_middle():
    centre, axis = long_axis(bar_cloud())
    assert abs(float(axis[0])) > 0.999
    assert float(centre.norm()) < 0.05
    # a turn moves no point of the axis
    w2c = torch.eye(4)
    w2c[2, 3] = 4.0
    on_axis = torch.cat([centre + 0.7 * axis, torch.ones(1, dtype=torch.float64)])
    moved = turned(w2c, centre, axis, 0.3).double() @ on_axis
    assert torch.allclose(moved, w2c.double() @ on_axis, atol=1e-5)


@pytest.mark.parametrize("roll", [0.25, -0.35])
def test_a_turn_about_the_long_axis_undoes_a_roll_the_working_levels_cannot(roll):
    """With one LM step per working-size level (and no repeat), refining a pose rolled about
    the bar's long axis leaves it 0.09-0.11 rad off; the turns search round the axis and end
    at the truth."""
    cloud, truth, query = bar_case()
    config = short_config()
    centre, axis = long_axis(cloud)
    rolled = truth.with_pose(turned(truth.world_to_cam, centre, axis, roll))
    local = refine(cloud, [rolled], query, RefineConfig(
        levels=(64, 64), iterations=(1, 1), blur_sigma=(0.5, 0.0), jacobians=("fd", "fd"),
        outlier_from_level=0, repeat_unconverged=0))
    assert pose_errors(local.cam_to_world, truth.cam_to_world)[0] > 0.05
    better = turn_about_long_axis(cloud, truth, local, query, config)
    rot, trans = pose_errors(better.cam_to_world, truth.cam_to_world)
    assert rot < 2e-3 and trans < 1e-2, (rot, trans)
    assert better.diagnostics.turn_rad is not None and better.loss < local.loss
    assert better.renders > local.renders + len(config.turn_angles)


@pytest.mark.parametrize("roll", [0.3, -0.3])
def test_a_roll_with_a_shift_is_undone(roll):
    """A pose rolled about the long axis and shifted 0.2 / 0.1 along the camera's x / y: the
    turned starts are off in translation too (the real bar's case, docs/RESULTS.md,
    eighteenth session), and the screens still find the right turn."""
    cloud, truth, query = bar_case()
    centre, axis = long_axis(cloud)
    w2c = turned(truth.world_to_cam, centre, axis, roll).clone()
    w2c[0, 3] += 0.2
    w2c[1, 3] += 0.1
    local = refine(cloud, [truth.with_pose(w2c)], query, RefineConfig(
        levels=(64, 64), iterations=(1, 1), blur_sigma=(0.5, 0.0), jacobians=("fd", "fd"),
        outlier_from_level=0, repeat_unconverged=0))
    assert pose_errors(local.cam_to_world, truth.cam_to_world)[0] > 0.2
    better = turn_about_long_axis(cloud, truth, local, query, short_config())
    rot, trans = pose_errors(better.cam_to_world, truth.cam_to_world)
    assert rot < 5e-3 and trans < 1e-2, (rot, trans)


def test_a_right_pose_is_kept():
    cloud, truth, query = bar_case()
    right = PoseResult(truth.world_to_cam, 0.0, 10, True)
    kept = turn_about_long_axis(cloud, truth, right, query, short_config())
    assert kept.diagnostics.turn_rad is None
    assert torch.equal(kept.world_to_cam, right.world_to_cam)
    assert kept.renders > right.renders  # the search is counted


def test_no_turn_without_masked_working_levels():
    """Below the masked levels' size (or with no mask) there is no level to judge a turn at."""
    assert working_levels(RefineConfig(), 64) == []
    assert working_levels(RefineConfig(outlier_from_level=None), 128) == []
    assert working_levels(RefineConfig(method="paper"), 128) == []
    assert [lv[0] for lv in working_levels(RefineConfig(), 128)] == [128, 128]
    cloud, truth, query = bar_case()
    right = PoseResult(truth.world_to_cam, 0.0, 10, True)
    assert turn_about_long_axis(cloud, truth, right, query, RefineConfig()) is right


def column_scene():
    """A column along z that looks the same from its four sides but for a small red knob,
    and a camera on a ring round it (azimuth in rad, 48 px)."""
    g = torch.Generator().manual_seed(5)
    side = torch.rand(400, 3, generator=g) * torch.tensor([0.5, 0.5, 2.0]) - torch.tensor(
        [0.25, 0.25, 1.0])
    colours = torch.rand(400, 3, generator=g)
    quarter = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    sides = [side @ torch.linalg.matrix_power(quarter, k).T for k in range(4)]
    knob = torch.tensor([0.3, 0.0, 0.5]) + 0.04 * torch.randn(40, 3, generator=g)
    red = torch.tensor([[0.9, 0.1, 0.1]]).expand(40, 3)
    cloud = GaussianCloud.from_points(torch.cat(sides + [knob]),
                                      torch.cat([colours] * 4 + [red]), 0.05, opacity=0.8)

    def cam(azimuth):
        eye = [4 * math.cos(azimuth), 4 * math.sin(azimuth), 1.2]
        return Camera.look_at(eye, [0, 0, 0], [0, 0, 1], math.radians(45), 48, 48)

    return cloud, cam


def test_the_other_sides_of_a_near_symmetric_part_recover_a_pose_on_the_wrong_side():
    """A start a quarter turn round the column refines to the wrong side (the knob is all
    that tells them apart); a refinement started from the refined pose's other sides about
    the long axis (``RefineConfig.side_turns``) finds the right one, and a right pose stays
    as it is."""
    cloud, cam = column_scene()
    assert abs(float(long_axis(cloud)[1][2])) > 0.99  # the column's axis
    truth = cam(0.3)
    with torch.no_grad():
        query = render(cloud, truth).image
    config = RefineConfig(levels=(24, 48, 48), iterations=(8, 6, 6), blur_sigma=(1.0, 0.5, 0.0),
                          jacobians=("flow", "fd", "fd"), outlier_from_level=1)
    wrong = refine(cloud, [cam(0.3 + math.pi / 2 + 0.05)], query, config)
    assert pose_errors(wrong.cam_to_world, truth.cam_to_world)[0] > 1.0
    found = other_sides(cloud, truth.with_pose(wrong.world_to_cam), wrong, query, config)
    rot, trans = pose_errors(found.cam_to_world, truth.cam_to_world)
    assert rot < 0.03 and trans < 0.1, (rot, trans)
    assert found.diagnostics.turn_rad == pytest.approx(-math.pi / 2)
    assert found.loss < wrong.loss and found.renders > wrong.renders

    right = refine(cloud, [cam(0.32)], query, config)
    kept = other_sides(cloud, truth.with_pose(right.world_to_cam), right, query, config)
    assert kept.diagnostics.turn_rad is None
    assert torch.equal(kept.world_to_cam, right.world_to_cam)
    assert kept.renders > right.renders  # the search is counted
    none = RefineConfig(side_turns=())
    assert other_sides(cloud, truth.with_pose(wrong.world_to_cam), wrong, query, none) is wrong


def test_the_detector_looks_again_only_at_a_pose_it_doubts(tiny_model, monkeypatch):
    """Below the uncertain level the small turns are tried, then (the pose still below the
    second-look level) the other sides; below the second-look level alone only the
    sides; each as its switch allows."""
    calls = []

    def record(name):
        def look(cloud, camera, pose, query, config, background=None):
            calls.append(name)
            return pose
        return look

    monkeypatch.setattr(detect_module, "turn_about_long_axis", record("turn"))
    monkeypatch.setattr(detect_module, "other_sides", record("sides"))
    view = Detector.load(tiny_model).model.holdout_views[1]
    for second, trust, config, expected in (
            (1.01, 1.01, None, ["turn", "sides"]), (1.01, 0.0, None, ["sides"]),
            (0.0, 0.0, None, []),
            (1.01, 1.01, DetectConfig(turn_when_uncertain=False), ["sides"]),
            (1.01, 1.01, DetectConfig(sides_when_doubtful=False), ["turn"])):
        det = Detector.load(tiny_model, config=config)
        det.second_look_below, det.uncertain_below = second, trust
        calls.clear()
        _, _, timings = det.locate(det.working_image(view.image))
        assert calls == expected
        assert {"sides", "turn"} & set(timings) == set(expected)


def test_the_detector_searches_again_with_coarse_masks_only_below_the_uncertain_level(
        tiny_model, monkeypatch):
    """Below the uncertain level the pose is searched again with the coarse levels masked
    (the tiny model's 40 px has no masked level, so the levels are planted), and the second
    search's pose is kept only where its render agrees with more of the part's pixels."""
    monkeypatch.setattr(detect_module, "masked_levels",
                        lambda config, side: range(0 if config.coarse_outliers else 2, 4))
    real = Detector.estimate_pose
    view = Detector.load(tiny_model).model.holdout_views[1]

    def far_off(pose):
        w2c = pose.world_to_cam.clone()
        w2c[0, 3] += 0.8  # the part pushed out of most of its silhouette
        return replace(pose, world_to_cam=w2c)

    calls = []
    quiet = DetectConfig(turn_when_uncertain=False, sides_when_doubtful=False)
    for trust, config, masked_far, first_far, expected in (
            (1.01, quiet, True, False, ["plain", "masked"]),
            (1.01, quiet, False, True, ["plain", "masked"]),
            (0.0, quiet, False, True, ["plain"]),
            (1.01, replace(quiet, masks_when_uncertain=False), False, True, ["plain"])):
        def estimate(self, query, refine_config=None, masked_far=masked_far, first_far=first_far):
            masked = refine_config is not None and refine_config.coarse_outliers
            calls.append("masked" if masked else "plain")
            pose, timings = real(self, query, refine_config)
            return (far_off(pose) if (masked_far if masked else first_far) else pose), timings

        monkeypatch.setattr(Detector, "estimate_pose", estimate)
        det = Detector.load(tiny_model, config=config)
        det.uncertain_below, det.second_look_below = trust, 0.0
        calls.clear()
        pose, c, timings = det.locate(det.working_image(view.image))
        assert calls == expected
        assert ("masked" in timings) == ("masked" in expected)
        truth = view.camera.cam_to_world
        off = pose_errors(pose.cam_to_world, truth)[1] > 0.5
        # the far-off pose is kept only where no search with masks replaced it
        assert off == (first_far and "masked" not in expected), (trust, masked_far, first_far)


def test_a_look_s_pose_that_agrees_on_fewer_pixels_is_not_kept(tiny_model, monkeypatch):
    """The other sides are chosen on the photometric loss; a side that fits the image better
    while its render agrees with fewer of the part's pixels (a missing piece hidden) does
    not replace the pose, but its renders are counted."""
    view = Detector.load(tiny_model).model.holdout_views[1]

    def far_side(cloud, camera, pose, query, config, background=None):
        w2c = pose.world_to_cam.clone()
        w2c[0, 3] += 0.8
        return replace(pose, world_to_cam=w2c, renders=pose.renders + 100)

    monkeypatch.setattr(detect_module, "other_sides", far_side)
    query = Detector.load(tiny_model).working_image(view.image)
    poses = []
    for sides in (False, True):
        det = Detector.load(tiny_model, config=DetectConfig(turn_when_uncertain=False,
                                                            sides_when_doubtful=sides))
        det.uncertain_below, det.second_look_below = 0.0, 1.01
        pose, _, timings = det.locate(query)
        assert ("sides" in timings) == sides
        poses.append(pose)
    assert torch.equal(poses[1].world_to_cam, poses[0].world_to_cam)
    assert poses[1].renders == poses[0].renders + 100
