import math
import time

import numpy as np
import pytest
import torch

from core.evaluation.metrics import aupro, f1_at_threshold, image_auroc, pixel_auroc, pro_curve


def test_image_auroc_tiny_ranking():
    # 4 (normal, anomalous) pairs; 3 ranked right: 0.35 < 0.4 is the one wrong pair.
    assert image_auroc([0.1, 0.4, 0.35, 0.8], [0, 0, 1, 1]) == pytest.approx(0.75)
    assert image_auroc([0.1, 0.2, 0.9], [0, 0, 1]) == 1.0
    assert image_auroc([0.5, 0.5], [0, 1]) == 0.5  # a tie counts one half
    assert image_auroc(torch.tensor([3.0, 1.0]), torch.tensor([0, 1])) == 0.0


def test_auroc_undefined_with_one_class():
    with pytest.raises(ValueError, match="only normal"):
        image_auroc([0.1, 0.2], [0, 0])
    with pytest.raises(ValueError, match="only anomalous"):
        pixel_auroc(np.ones((1, 2, 2)), np.ones((1, 2, 2)))
    with pytest.raises(ValueError):
        image_auroc([0.1, 0.2], [0, 2])


def test_pixel_auroc_over_all_pixels():
    maps = np.array([[[0.9, 0.1], [0.2, 0.3]], [[0.8, 0.0], [0.0, 0.4]]])
    masks = np.array([[[1, 0], [0, 0]], [[0, 0], [0, 1]]])
    # positives 0.9, 0.4; negatives 0.1 0.2 0.3 0.8 0 0: 0.9 beats 6, 0.4 beats 5 -> 11/12
    assert pixel_auroc(maps, masks) == pytest.approx(11 / 12)
    # [N, 1, H, W] masks (core's layout) and 0/255 masks read the same
    assert pixel_auroc(maps, (masks * 255).astype(np.uint8)[:, None]) == pytest.approx(11 / 12)


def test_pro_curve_by_hand():
    # Regions A = pixels {0, 1} and B = {5}; normal pixels 2, 3, 4.
    maps = np.array([[0.9, 0.1, 0.8, 0.2, 0.3, 0.7]])
    masks = np.array([[1, 1, 0, 0, 0, 1]])
    fpr, pro, thr = pro_curve(maps, masks)
    np.testing.assert_allclose(fpr, [0, 0, 1 / 3, 1 / 3, 2 / 3, 1, 1])
    np.testing.assert_allclose(pro, [0, 0.25, 0.25, 0.75, 0.75, 0.75, 1])
    np.testing.assert_allclose(thr, [np.inf, 0.9, 0.8, 0.7, 0.3, 0.2, 0.1])
    # up to FPR 0.3 the PRO is 0.25 throughout
    assert aupro(maps, masks) == pytest.approx(0.25)
    # up to 0.5: 0.25 * 1/3 + 0.75 * (0.5 - 1/3), over 0.5
    assert aupro(maps, masks, fpr_limit=0.5) == pytest.approx((0.25 / 3 + 0.75 / 6) / 0.5)
    # up to 1: the whole curve
    assert aupro(maps, masks, fpr_limit=1.0) == pytest.approx(0.25 / 3 + 0.75 * 2 / 3)


def test_regions_are_8_connected_and_span_images():
    mask = np.zeros((2, 5, 5), bool)
    mask[0, 0, 0] = mask[0, 1, 1] = True  # diagonal neighbours: one region (8-connectivity)
    mask[1, 3, 3] = True  # a region of its own, in the second image
    maps = np.zeros((2, 5, 5))
    maps[1, 3, 3] = 1.0
    fpr, pro, _ = pro_curve(maps, mask)
    assert (fpr[1], pro[1]) == (0.0, pytest.approx(0.5))  # 1 of K = 2 regions (not 1 of 3)


def test_aupro_perfect_constant_and_random():
    rng = np.random.default_rng(0)
    masks = np.zeros((20, 64, 64), bool)
    for i in range(10):
        y, x = rng.integers(0, 50, 2)
        masks[i, y:y + rng.integers(2, 14), x:x + rng.integers(2, 14)] = True
    assert aupro(masks.astype(np.float32), masks) == pytest.approx(1.0)
    # constant map: one step from (0,0) to (1,1) -> PRO = FPR -> 0.3^2 / 2 / 0.3 = 0.15
    assert aupro(np.zeros(masks.shape), masks) == pytest.approx(0.15)
    # random map: every region is hit in proportion FPR -> about 0.15 too
    assert aupro(rng.random(masks.shape), masks) == pytest.approx(0.15, abs=0.03)
    # a worse-than-random map (anomalies scored lowest) gives 0
    assert aupro(1.0 - masks.astype(float), masks) == 0.0


def test_aupro_undefined_cases():
    with pytest.raises(ValueError, match="no anomalous"):
        aupro(np.random.rand(2, 4, 4), np.zeros((2, 4, 4)))
    with pytest.raises(ValueError, match="no normal"):
        aupro(np.random.rand(1, 4, 4), np.ones((1, 4, 4)))
    with pytest.raises(ValueError, match="resize"):
        aupro(np.random.rand(1, 4, 4), np.ones((1, 8, 8)))


def test_maps_of_different_sizes():
    maps = [np.array([[0.9, 0.1]]), np.array([[0.2], [0.8], [0.3]])]
    masks = [np.array([[1, 0]]), np.array([[0], [1], [0]])]
    assert aupro(maps, masks) == pytest.approx(1.0)
    assert pixel_auroc(maps, masks) == 1.0


def test_aupro_is_fast_enough():
    rng = np.random.default_rng(1)
    maps = rng.random((100, 224, 224), dtype=np.float32)
    masks = np.zeros(maps.shape, bool)
    masks[::2, 100:130, 50:90] = True
    t = time.perf_counter()
    value = aupro(maps, masks)
    assert time.perf_counter() - t < 10.0
    assert value == pytest.approx(0.15, abs=0.01)


def test_f1_at_threshold():
    # predicted [0, 1, 1, 1] vs labels [0, 1, 0, 1]: tp 2, fp 1, fn 0 -> 2*2 / (2*2+1) = 0.8
    assert f1_at_threshold([0.1, 0.6, 0.5, 0.9], [0, 1, 0, 1], 0.5) == pytest.approx(0.8)
    # score == threshold counts as positive
    assert f1_at_threshold([0.5], [1], 0.5) == 1.0
    # pixel level: maps and masks
    m = np.array([[[0.9, 0.2], [0.7, 0.1]]])
    g = np.array([[[1, 0], [0, 0]]])
    assert f1_at_threshold(m, g, 0.5) == pytest.approx(2 / 3)
    assert f1_at_threshold(m, g, 0.95) == 0.0
    # nothing to find and nothing found: 0/0
    assert math.isnan(f1_at_threshold([0.1, 0.2], [0, 0], 0.5))


def _brute_force_aupro(maps, masks, limit):
    """PRO and FPR threshold by threshold, straight from the definition."""
    from scipy import ndimage

    regions = []
    for i, g in enumerate(masks):
        lab, n = ndimage.label(g, structure=np.ones((3, 3)))
        regions += [(i, lab == k) for k in range(1, n + 1)]
    normal = ~masks
    pts = [(0.0, 0.0)]
    for t in np.unique(maps)[::-1]:
        pred = maps >= t
        pro = np.mean([pred[i][r].mean() for i, r in regions])
        pts.append((pred[normal].mean(), pro))
    area = 0.0
    for (x0, y0), (x1, y1) in zip(pts[:-1], pts[1:]):  # trapezoids clipped to [0, limit]
        if x0 >= limit:
            break
        if x1 > x0:
            xe = min(x1, limit)
            ye = y0 + (y1 - y0) * (xe - x0) / (x1 - x0)
            area += (xe - x0) * (y0 + ye) / 2
    return area / limit


@pytest.mark.parametrize("limit", [0.05, 0.3, 1.0])
def test_aupro_matches_the_definition(limit):
    rng = np.random.default_rng(2)
    masks = np.zeros((3, 16, 16), bool)
    masks[0, 2:6, 3:9] = masks[0, 10:12, 10:15] = masks[2, 7:14, 1:4] = True
    masks[2, 5, 5] = masks[2, 6, 6] = True
    maps = np.round(rng.random(masks.shape) + 0.6 * masks, 1)  # ties on purpose
    assert aupro(maps, masks, limit) == pytest.approx(_brute_force_aupro(maps, masks, limit))
    full = pro_curve(maps, masks)
    cut = pro_curve(maps, masks, limit)
    n = len(cut[0])
    assert cut[0][-1] > limit or limit == 1.0
    for a, b in zip(full, cut):
        np.testing.assert_allclose(a[:n], b)
