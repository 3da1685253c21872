import pytest
import torch

from core.anomaly import Detector, normalize_score
from core.io import ProductModel


def test_calibration_threshold_is_above_the_held_out_scores(tiny_model):
    cal = ProductModel.load(tiny_model).metadata["calibration"]
    sure = [s for s, a in zip(cal["scores"], cal["pose_agreement_normal"])
            if a >= cal["uncertain_below"]]
    assert cal["statistic"].startswith("pseudo")
    # the F1 threshold keeps to its false-alarm budget; the robust cap may lie lower
    assert sum(s > cal["f1_threshold"] for s in sure) <= max(1.0, 0.05 * len(sure))
    assert cal["image_threshold"] == min(cal["f1_threshold"], cal["robust_threshold"])
    assert cal["image_threshold"] > sorted(sure)[len(sure) // 2]  # above the bulk
    assert cal["pixel_threshold"] > 0
    assert cal["views"] == len(ProductModel.load(tiny_model).holdout_views)
    assert cal["feature_distance"] == "cosine"


def test_a_calibration_keeps_its_feature_distance(tiny_model):
    model = ProductModel.load(tiny_model)
    assert Detector(model).feature_distance == "cosine"
    old = dict(model.metadata["calibration"])
    del old["feature_distance"]  # calibrated before the option existed: the paper's l2
    model.metadata["calibration"] = old
    assert Detector(model).feature_distance == "l2"


def test_a_calibration_keeps_its_rgb_shift(tiny_model):
    from core.anomaly.detect import DetectConfig

    model = ProductModel.load(tiny_model)
    cal = model.metadata["calibration"]
    assert cal["rgb_shift"] == DetectConfig().rgb_shift == 1
    assert cal["rgb_subpixel"] == DetectConfig().rgb_subpixel == 3
    assert cal["rgb_orbit"] == DetectConfig().rgb_orbit == 0.012
    det = Detector(model, config=DetectConfig(rgb_shift=3, rgb_subpixel=1, rgb_orbit=0.0))
    assert (det.rgb_shift, det.rgb_subpixel, det.rgb_orbit) == (1, 3, 0.012)  # calibrated so
    old = dict(cal)
    del old["rgb_shift"], old["rgb_subpixel"], old["rgb_orbit"]  # from before the options
    model.metadata["calibration"] = old
    det = Detector(model)
    assert (det.rgb_shift, det.rgb_subpixel, det.rgb_orbit) == (0, 1, 0.0)
    with pytest.raises(ValueError, match="rgb_shift"):
        DetectConfig(rgb_shift=-1)
    with pytest.raises(ValueError, match="rgb_subpixel"):
        DetectConfig(rgb_subpixel=0)
    with pytest.raises(ValueError, match="masked_finalists"):
        DetectConfig(masked_finalists=0)
    with pytest.raises(ValueError, match="rgb_orbit"):
        DetectConfig(rgb_orbit=-0.01)


def test_the_turned_renders_lower_an_edge_not_a_defect(tiny_model, tiny_class):
    from core.io import load_mad_test

    det = Detector.load(tiny_model)
    image = next(it for it in load_mad_test(tiny_class, 40) if it.label == 0).image.clone()
    query = det.working_image(image)
    pose, _, _ = det.locate(query)
    obj = (1 - image).amax(0) > 0.1
    ys, xs = obj.nonzero(as_tuple=True)
    cy, cx = int(ys.float().mean()), int(xs.float().mean())
    image[:, cy - 4:cy + 4, cx - 4:cx + 4] = torch.tensor([1.0, 0.0, 1.0])[:, None, None]
    stained = det.working_image(image)
    turned, turned_stain = det.compare(query, pose), det.compare(stained, pose)
    det.rgb_orbit = 0.0
    plain, plain_stain = det.compare(query, pose), det.compare(stained, pose)
    assert torch.equal(turned.terms[:, 1:], plain.terms[:, 1:])  # the features as they were
    assert (turned.terms[:, 0] <= plain.terms[:, 0]).all()
    assert float(turned.terms[:, 0].sum()) < 0.9 * float(plain.terms[:, 0].sum())  # edges
    s = turned.terms.shape[-1]  # the stain's core on the score grid keeps its error
    core = (slice(None), 0, slice((cy - 2) * s // 40, (cy + 2) * s // 40),
            slice((cx - 2) * s // 40, (cx + 2) * s // 40))
    assert torch.allclose(turned_stain.terms[core], plain_stain.terms[core], rtol=0.05)
    assert float(plain_stain.terms[core].min()) > float(plain.terms[:, 0].max())  # a real error


def test_an_obvious_defect_scores_above_every_good_image(tiny_model, tiny_class):
    from core.io import load_mad_test

    det = Detector.load(tiny_model)
    good = [it for it in load_mad_test(tiny_class, 40) if it.label == 0]
    good_scores = [det.detect(it.image).score for it in good]
    image = good[0].image.clone()
    # an obvious defect: a magenta patch on the object
    obj = (1 - image).amax(0) > 0.1
    ys, xs = obj.nonzero(as_tuple=True)
    cy, cx = int(ys.float().mean()), int(xs.float().mean())
    image[:, cy - 4:cy + 4, cx - 4:cx + 4] = torch.tensor([1.0, 0.0, 1.0])[:, None, None]
    res = det.detect(image)
    assert res.score > max(good_scores)
    assert res.label == "anomalous" and res.normalized_score > 0.5
    truth = torch.zeros(40, 40, dtype=torch.bool)
    truth[cy - 4:cy + 4, cx - 4:cx + 4] = True
    assert (res.mask & truth).sum() > 0.5 * truth.sum()
    assert res.anomaly_map.shape == (40, 40) and res.mask.shape == (40, 40)
    assert set(res.timings) >= {"decode", "coarse", "refine", "score", "total"}


def test_sensitivity_and_thresholds(tiny_model):
    det = Detector.load(tiny_model)
    base = det.effective_thresholds()
    det.set_thresholds(sensitivity=1.0)
    assert det.effective_thresholds()[0] == pytest.approx(base[0] / 2)
    with pytest.raises(ValueError):
        det.set_thresholds(sensitivity=2.0)
    with pytest.raises(ValueError):
        det.set_thresholds(image_threshold=-1.0)


def test_bad_query_images_are_rejected(tiny_model):
    det = Detector.load(tiny_model)
    with pytest.raises(ValueError, match="at least"):
        det.detect(torch.rand(3, 8, 8))
    with pytest.raises(ValueError, match="aspect"):
        det.detect(torch.rand(3, 40, 80))
    with pytest.raises(ValueError):
        det.detect_bytes(b"not an image")


def test_robust_threshold_ignores_one_failed_view():
    from core.anomaly import robust_threshold

    scores = [10.0, 11.0, 12.0, 9.0, 10.5, 11.5, 500.0]
    thr = robust_threshold(scores)
    assert 12.0 < thr < 30.0


def test_normalize_score_saturates_far_from_the_threshold():
    assert normalize_score(5.0, 5.0, 1.0) == 0.5
    assert normalize_score(100.0, 5.0, 1.0) > 0.999
    assert normalize_score(-100.0, 5.0, 1.0) < 0.001
