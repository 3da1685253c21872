"""Calibration from synthetic 3D defects, the uncertain answer and the normalised score."""

import math

import numpy as np
import pytest
import torch

from core.anomaly import DetectConfig, Detector, normalize_score
from core.anomaly.agreement import (
    pose_agreement,
    restart_level,
    second_look_level,
    uncertain_level,
)
from core.anomaly.calibrate import (
    RECOMMENDED_LINE_PHOTOS,
    expected_recall,
    f1_threshold,
    line_photo_advice,
    normal_tail_bound,
    predicted_false_alarm,
    shifted,
)
from core.anomaly.pseudo import KINDS, defective_cloud, pseudo_defect, visible_gaussians
from core.io import ProductModel
from core.splat import render


@pytest.fixture(scope="module")
def model(tiny_model):
    return ProductModel.load(tiny_model)


def test_normalized_score_is_strictly_monotone_and_half_at_the_threshold():
    xs = np.linspace(-50, 150, 401)
    ys = [normalize_score(x, 40.0, 10.0) for x in xs]
    assert all(b > a for a, b in zip(ys, ys[1:]))
    assert normalize_score(40.0, 40.0, 10.0) == 0.5
    assert 0.2 < normalize_score(30.0, 40.0, 10.0) < 0.3  # informative below the threshold
    assert 0.7 < normalize_score(50.0, 40.0, 10.0) < 0.8


def test_f1_threshold_lies_between_normals_and_defects():
    t = f1_threshold([1.0, 2.0, 3.0], [5.0, 6.0, 7.0])
    assert 3.0 < t < 5.0
    # one normal among the defects: with a 5% false-alarm budget it stays below
    t = f1_threshold([1.0, 2.0, 3.0, 6.5], [5.0, 6.0, 7.0], max_false_alarm=0.0)
    assert t > 6.5


def test_f1_threshold_keeps_to_its_floor():
    normal, defect = [1.0, 2.0, 3.0], [5.0, 6.0, 7.0]
    assert f1_threshold(normal, defect, floor=4.5) == 4.5  # the floor itself is a cut
    t = f1_threshold(normal, defect, floor=5.5)
    assert t == 5.5  # the lowest cut at or above it (the highest F1 left)


def test_the_tail_bound_holds_its_false_alarm_rate_where_the_largest_normal_does_not():
    """Eleven log-normal normals, 4000 times: a new normal exceeds the bound at 5% about 5%
    of the time, and the largest of the eleven about 1/12 of the time (the empirical
    budget's threshold with so few normals); the predicted rate at the bound is the target."""
    rng = np.random.default_rng(0)
    over_bound, over_max = [], []
    for _ in range(4000):
        normals = np.exp(rng.normal(0.0, 0.5, 11)).tolist()
        new = float(np.exp(rng.normal(0.0, 0.5)))
        bound = normal_tail_bound(normals, 0.05)
        over_bound.append(new > bound)
        over_max.append(new > max(normals))
    assert 0.04 < np.mean(over_bound) < 0.06
    assert 0.07 < np.mean(over_max) < 0.10
    assert predicted_false_alarm(normals, bound) == pytest.approx(0.05)
    assert normal_tail_bound([1.0, 2.0], 0.05) == float("-inf")  # too few to fit a tail


def test_a_view_and_its_shifted_copy_are_one_draw_of_the_tail():
    """Eleven views scored twice (a copy shifted by a few pixels scores nearly alike), 8000
    times: counted as 22 draws, the bound at 5% is exceeded by about 6.5% of new normals;
    counted as the 11 views they are, by about 5%."""
    rng = np.random.default_rng(0)
    as_views, as_images = [], []
    for _ in range(8000):
        views = rng.normal(0.0, 0.5, 11)
        normals = np.exp(np.concatenate([views, views + rng.normal(0.0, 0.02, 11)])).tolist()
        new = float(np.exp(rng.normal(0.0, 0.5)))
        as_views.append(new > normal_tail_bound(normals, 0.05, independent=11))
        as_images.append(new > normal_tail_bound(normals, 0.05))
    assert 0.043 < np.mean(as_views) < 0.057
    assert np.mean(as_images) > 0.059
    assert normal_tail_bound(normals, 0.05, independent=99) == normal_tail_bound(normals, 0.05)
    assert normal_tail_bound(normals, 0.05, independent=4) == float("-inf")  # too few


def test_the_tail_counts_the_views_whose_pose_was_found_and_the_line_photos():
    from core.anomaly.calibrate import _independent_normals

    # three views, then their shifted copies in view order; view 1's both images lost
    cal = {"views": 3, "scores": [1.0, 2.0, 3.0, 1.1, 2.1, 3.1], "uncertain_below": 0.5,
           "pose_agreement_normal": [0.9, 0.1, 0.9, 0.9, 0.2, 0.8], "tail_count": "views"}
    assert _independent_normals(cal) == 2
    assert _independent_normals({**cal, "pose_agreement_normal": [0.9, 0.1, 0.1, 0.1, 0.9,
                                                                  0.9]}) == 3
    assert _independent_normals({**cal, "line_scores": [1.0, 1.5]}) == 4
    assert _independent_normals({k: v for k, v in cal.items() if k != "tail_count"}) == 4
    # two shifted copies per view
    assert _independent_normals({**cal, "scores": [1.0] * 9,
                                 "pose_agreement_normal": [0.9] * 9}) == 3


def test_a_calibration_without_a_tail_target_keeps_its_threshold(tiny_model):
    """Calibrations from before the tail bound derive the same threshold as before; with a
    target, the threshold is at least the bound (or the robust cap)."""
    from core.anomaly.calibrate import image_operating_point

    cal = ProductModel.load(tiny_model).metadata["calibration"]
    old = image_operating_point({k: v for k, v in cal.items()
                                 if k != "predicted_false_alarm_target"})
    assert old["tail_bound"] is None and "log-normal" not in old["statistic"]
    strict = image_operating_point({**cal, "predicted_false_alarm_target": 0.001})
    assert strict["image_threshold"] >= old["image_threshold"]
    assert strict["f1_threshold"] >= strict["tail_bound"]
    assert strict["image_threshold"] == min(strict["robust_threshold"], strict["f1_threshold"])
    assert strict["predicted_false_alarm_rate"] <= old["predicted_false_alarm_rate"]


def test_the_advice_to_add_line_photos_counts_down_and_stops():
    cal = {"image_threshold": 3.0, "line_scores": [1.0] * 5}
    assert f"add at least {RECOMMENDED_LINE_PHOTOS - 5} more" in line_photo_advice(cal)
    assert line_photo_advice({**cal, "line_scores": [1.0] * RECOMMENDED_LINE_PHOTOS}) is None
    assert line_photo_advice({}) is None  # uncalibrated: nothing to say about false alarms


def test_shifted_fills_with_white():
    img = torch.zeros(3, 8, 8)
    out = shifted(img, 2, -1)
    assert out[:, :, :2].eq(1).all() and out[:, -1:, :].eq(1).all()
    assert out[:, :7, 2:].eq(0).all()


def test_expected_recall_by_kind_and_size():
    defects = [{"kind": "Stains", "area": 0.001, "score": 5.0},
               {"kind": "Stains", "area": 0.03, "score": 1.0},
               {"kind": "Missing", "area": 0.01, "score": 9.0}]
    r = expected_recall(defects, 2.0)
    assert r["Stains"]["recall"] == 0.5 and r["Missing"]["recall"] == 1.0
    assert r["Stains"]["by_size"]["under 0.5% of the image"]["recall"] == 1.0
    assert r["Stains"]["by_size"]["over 2% of the image"]["recall"] == 0.0


@pytest.mark.parametrize("kind", KINDS)
def test_a_pseudo_defect_lies_on_the_part_and_its_removal_restores_the_render(
        model, kind):
    cloud = model.cloud
    view = model.holdout_views[0]
    rng = np.random.default_rng(1)
    pd = pseudo_defect(cloud, view.camera, view.image, kind, rng)
    assert pd is not None and pd.mask.any() and pd.kind == kind
    with torch.no_grad():
        out = render(cloud, view.camera)
    silhouette = torch.nn.functional.max_pool2d((out.alpha[None] > 0.05).float(), 5, 1, 2)[0, 0] > 0
    if kind != "Burrs":  # a burr may stick out of the silhouette; the others lie inside it
        assert silhouette[pd.mask].float().mean() > 0.95
    # outside the mask the photo is unchanged: taking the defect away restores it
    assert torch.allclose(pd.image[:, ~pd.mask], view.image[:, ~pd.mask], atol=0.041)
    assert visible_gaussians(cloud, view.camera).numel() > 0
    centre = cloud.means[0]
    same = defective_cloud(cloud, kind, centre, 0.0, rng)  # an empty ball: nothing changes
    with torch.no_grad():
        assert torch.allclose(render(same, view.camera).image, out.image, atol=1e-6)


def test_a_pose_forced_far_off_is_uncertain(model, monkeypatch):
    # without the other sides' search, which may find the part again from a far pose
    det = Detector(model, config=DetectConfig(sides_when_doubtful=False))
    assert det.calibrated and det.uncertain_below is not None
    view = model.train_views[0]
    far = model.train_views[len(model.train_views) // 2].camera

    def at(camera):  # the pose search ends at ``camera``
        def search(query):
            pose, t = Detector.estimate_pose(det, query)
            pose.world_to_cam = camera.world_to_cam.clone()
            return pose, t
        return search

    right = det.detect(view.image)  # the pose search's own answer
    monkeypatch.setattr(det, "estimate_pose", at(far))
    lost = det.detect(view.image)
    assert lost.label == "uncertain" and "pose" in lost.reason
    assert lost.pose_agreement < right.pose_agreement


def test_the_second_look_level_lies_above_the_uncertain_level():
    agree = [0.99, 0.995, 0.998, 0.97, 0.985]  # median 0.99, 4 robust sigmas 0.03
    lo = uncertain_level(agree)
    assert lo == pytest.approx(0.89)  # the floor of 0.1 binds
    assert second_look_level(agree, lo) == pytest.approx(0.94)  # and here 0.05
    assert second_look_level(agree, 0.96) == 0.96  # never below the uncertain level
    assert second_look_level(None, lo) == lo and second_look_level([], None) is None
    spread = [0.99, 0.9, 0.95, 0.85, 0.97]  # 4 robust sigmas above both floors
    assert second_look_level(spread, uncertain_level(spread)) == uncertain_level(spread)


def test_pose_agreement_is_one_for_identical_images():
    img = torch.ones(3, 16, 16)
    img[:, 4:12, 4:12] = 0.3
    assert pose_agreement(img, img) == 1.0
    moved = torch.roll(img, 6, dims=2)
    assert pose_agreement(img, moved) < 0.6
    assert math.isclose(pose_agreement(torch.ones(3, 4, 4), torch.ones(3, 4, 4)), 1.0)


def test_training_calibration_reports_expected_recall_and_uncertain(model):
    cal = model.metadata["calibration"]
    assert cal["statistic"].startswith("pseudo") and 0.3 <= cal["uncertain_below"] <= 0.95
    assert set(cal["expected_recall"]) <= set(KINDS) and cal["pseudo_defects"]


def test_pseudo_calibration_keeps_its_operating_point(tiny_model):
    from core.anomaly.calibrate import robust_threshold

    # the default calibration, as training made and stored it
    cal = ProductModel.load(tiny_model).metadata["calibration"]
    assert cal["statistic"].startswith("pseudo")
    normals = [s for s, a in zip(cal["scores"], cal["pose_agreement_normal"])
               if a >= cal["uncertain_below"]]
    defects = [d["score"] for d in cal["pseudo_defects"]
               if d["agreement"] >= cal["uncertain_below"]]
    f1_t = cal["f1_threshold"]
    assert np.sum(np.asarray(normals) > f1_t) <= max(1, 0.05 * len(normals))  # the budget
    assert np.median(normals) < f1_t  # above the bulk of the normals
    # the F1 threshold is the lowest one the false-alarm budget allows, or one that
    # catches some pseudo-defects: nothing between it and the next normal below (or the
    # normals' tail bound, the lowest threshold allowed, where that is higher) catches more
    below = [s for s in normals if s <= f1_t]
    tail = cal.get("tail_bound")
    assert tail is None or f1_t >= tail
    lowest = max(max(below), tail if tail is not None else -np.inf)
    assert not [d for d in defects if lowest < d <= f1_t], (lowest, f1_t, tail)
    # the threshold in force: that one, capped by median + 6 robust sigmas of the normals
    assert cal["image_threshold"] == min(f1_t, cal["robust_threshold"])
    assert cal["robust_threshold"] == pytest.approx(robust_threshold(normals))
    recall = {k: v["recall"] for k, v in cal["expected_recall"].items()}
    assert set(recall) <= set(KINDS) and all(0.0 <= r <= 1.0 for r in recall.values())


def test_a_held_out_photo_whose_pose_is_lost_sets_neither_weights_nor_field(model):
    from core.anomaly import calibrate
    from core.anomaly.detect import NORMAL_ERROR
    from core.io.views import View

    views = list(model.holdout_views[:2])  # two, without shifted copies: cheaper
    ref = calibrate(Detector(model), views, shifts=0)
    ref_field = model.extras[NORMAL_ERROR].clone()
    noise = torch.rand(views[0].image.shape, generator=torch.Generator().manual_seed(0))
    lost = View(noise, views[0].camera, "a photo of something else")
    cal = calibrate(Detector(model), views + [lost], shifts=0)
    n = len(views)
    agree = cal["pose_agreement_normal"]
    assert len(agree) == n + 1 and agree[n] < cal["uncertain_below"]
    assert cal["term_weights"] == pytest.approx(ref["term_weights"], rel=1e-5)
    assert torch.allclose(model.extras[NORMAL_ERROR], ref_field, rtol=1e-5)
    assert cal["normal_error_level"] == pytest.approx(ref["normal_error_level"], rel=1e-5)


def test_good_line_photos_join_the_normals_of_the_image_threshold(tiny_model, tiny_class):
    from core.anomaly.calibrate import (
        add_good_photos,
        f1_threshold,
        false_alarm_budget,
        normal_tail_bound,
        robust_threshold,
    )
    from core.io.images import read_image

    model = ProductModel.load(tiny_model)  # with the calibration training stored
    det = Detector(model)
    line = [read_image(p) for p in sorted((tiny_class / "test" / "good").glob("*.png"))]
    noise = torch.rand(line[0].shape, generator=torch.Generator().manual_seed(1))
    cal = add_good_photos(det, line + [noise])
    assert cal["line_photos"] == len(line) + 1
    assert len(cal["line_scores"]) == len(line)  # the lost noise photo says nothing of normals
    # each scored as the line scores it, with the calibration the model now has
    for img, s in zip(line, cal["line_scores"]):
        assert det.detect(img).score == pytest.approx(s, rel=1e-4)
    assert det.image_threshold == cal["image_threshold"]
    lo = cal["uncertain_below"]
    normals = [s for s, a in zip(cal["scores"], cal["pose_agreement_normal"]) if a >= lo]
    normals += cal["line_scores"]
    defects = [d["score"] for d in cal["pseudo_defects"] if d["agreement"] >= lo]
    views = {i % cal["views"] for i, a in enumerate(cal["pose_agreement_normal"]) if a >= lo}
    floor = normal_tail_bound(normals, cal["predicted_false_alarm_target"],
                              independent=len(views) + len(cal["line_scores"]))
    assert cal["image_threshold"] == pytest.approx(min(
        f1_threshold(normals, defects, false_alarm_budget(len(normals)), floor),
        robust_threshold(normals)))
    assert f"also {len(line)} good photos from the line" in cal["statistic"]


def test_the_stored_scores_give_the_stored_image_threshold_again(tiny_model):
    """What training stored is enough to derive the image threshold again, unchanged: the
    base on which good line photos are added without detecting anything twice."""
    from core.anomaly.calibrate import image_operating_point

    cal = ProductModel.load(tiny_model).metadata["calibration"]
    again = image_operating_point(cal)
    for key in ("image_threshold", "false_alarm_rate", "score_spread", "statistic",
                "expected_recall"):
        assert again[key] == pytest.approx(cal[key]) if isinstance(cal[key], float) \
            else again[key] == cal[key], key


def test_good_scores_move_only_the_image_threshold_and_can_be_forgotten(tiny_model):
    from core.anomaly.calibrate import MAX_LINE_SCORES, with_good_scores, without_good_scores

    cal = ProductModel.load(tiny_model).metadata["calibration"]
    top = max(cal["scores"])
    # good photos scoring above every held-out normal: the threshold rises to keep them
    # (almost all) normal
    more = with_good_scores(cal, [top * 1.5] * 40, photos=41)
    assert more["image_threshold"] > cal["image_threshold"]
    assert more["line_photos"] == 41 and len(more["line_scores"]) == 40
    assert "also 40 good photos from the line" in more["statistic"]
    assert more["false_alarm_rate"] <= 0.05
    for key in ("pixel_threshold", "term_weights", "uncertain_below", "normal_error_level"):
        assert more[key] == cal[key], key
    assert more["expected_recall"] != cal["expected_recall"] or \
        all(d["score"] > more["image_threshold"] for d in cal["pseudo_defects"])
    low = with_good_scores(more, [0.0] * (MAX_LINE_SCORES + 5))  # the newest kept
    assert len(low["line_scores"]) == MAX_LINE_SCORES and max(low["line_scores"]) == 0.0
    back = without_good_scores(more)
    assert back["image_threshold"] == pytest.approx(cal["image_threshold"])
    assert "line_scores" not in back and "from the line" not in back["statistic"]
    with pytest.raises(ValueError, match="calibrate it first"):
        with_good_scores({}, [1.0])
    with pytest.raises(ValueError, match="not finite"):
        with_good_scores(cal, [float("nan")])


def test_robust_calibration_is_median_plus_six_sigmas_of_the_views(model):
    from core.anomaly import calibrate
    from core.anomaly.calibrate import robust_threshold

    views = model.holdout_views[:3]  # three: cheaper
    cal = calibrate(Detector(model), views, statistic="robust")
    assert cal["statistic"].startswith("robust")
    assert cal["normals"] == cal["views"] == len(views)  # no shifted copies
    assert cal["image_threshold"] == robust_threshold(cal["scores"])


def test_more_pseudo_defect_rounds_begin_with_the_defects_of_fewer(model):
    from core.anomaly import calibrate

    views = list(model.holdout_views[:2])  # two, without shifted copies: cheaper
    one = calibrate(Detector(model), views, shifts=0, defects_per_kind=1)["pseudo_defects"]
    two = calibrate(Detector(model), views, shifts=0, defects_per_kind=2)["pseudo_defects"]
    assert 0 < len(one) < len(two) <= 2 * len(views) * len(KINDS)
    assert [d["score"] for d in two[:len(one)]] == pytest.approx([d["score"] for d in one])
    assert [d["kind"] for d in two[:len(one)]] == [d["kind"] for d in one]


def test_the_restart_level_lies_one_robust_sigma_below_the_normals_median():
    agree = [0.96, 0.93, 0.99, 0.9, 0.95]  # median 0.95, a robust sigma 1.4826 * 0.02
    assert restart_level(agree, 0.9) == pytest.approx(0.95 - 1.4826 * 0.02)
    assert restart_level(agree, 0.93) == 0.93  # never below the second-look level
    tight = [0.99, 0.995, 0.998, 0.97, 0.985]
    assert restart_level(tight, 0.9) == 0.95  # clipped like the others
    assert restart_level(None, 0.94) == 0.94 and restart_level([], None) is None
