import numpy as np
import pytest
import torch
import torch.nn.functional as F
from scipy import ndimage

from core.anomaly.features import FeatureExtractor
from core.anomaly.score import (
    anomaly_map,
    gaussian_blur,
    image_score,
    resize_map,
    rgb_error,
    shift_tolerant_error,
)


@pytest.fixture(scope="module")
def fx() -> FeatureExtractor:
    return FeatureExtractor(device="cpu")


def _image(seed: int, h: int = 200, w: int = 200) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    small = torch.rand(1, 3, 6, 6, generator=g)
    return F.interpolate(small, size=(h, w), mode="bicubic", align_corners=False).clamp(0, 1)[0]


def test_identical_images_give_a_zero_map(fx):
    img = _image(0)
    amap = anomaly_map(img, img.clone(), fx)
    assert amap.shape == (224, 224) and amap.dtype == torch.float32
    assert float(amap.abs().max()) == 0.0
    assert float(image_score(amap)) == 0.0


def test_max_lies_on_the_changed_patch(fx):
    query = _image(1, 400, 400)
    render = query.clone()
    query[:, 240:280, 80:120] = torch.tensor([1.0, 0.0, 0.0])[:, None, None]  # a red stain
    amap = anomaly_map(query, render, fx)
    v, u = divmod(int(amap.argmax()), amap.shape[1])
    # the patch is rows 240..280, cols 80..120 of 400 -> 134..157, 45..67 of 224
    assert 134 - 4 <= v <= 157 + 4 and 45 - 4 <= u <= 67 + 4, (v, u)
    far = amap[:60, 150:].max()  # well away from the patch (> 4 sigma)
    assert float(far) < 1e-3 * float(amap.max())


def test_render_is_clamped(fx):
    white = torch.ones(3, 64, 64)
    assert float(anomaly_map(white, white * 1.5, fx).max()) == 0.0


def test_map_is_the_sum_of_rgb_and_feature_terms(fx):
    q, r = _image(2), _image(3)
    kw = dict(blur_sigma=None, size=96)
    a0 = anomaly_map(q, r, fx, rgb_weight=0.0, **kw)
    a1 = anomaly_map(q, r, fx, rgb_weight=1.0, **kw)
    rgb = (F.interpolate(q[None], size=96, mode="bilinear", antialias=True)
           - F.interpolate(r[None], size=96, mode="bilinear", antialias=True)).square().sum(1)[0]
    # The feature terms dwarf the RGB term (~1e4 vs ~1 here), so weigh RGB up to see it.
    a_big = anomaly_map(q, r, fx, rgb_weight=1e4, **kw)
    assert torch.allclose((a_big - a0) / 1e4, rgb, atol=1e-3)
    # feature term by hand
    feats = fx.pyramid(torch.stack([F.interpolate(q[None], size=96, mode="bilinear",
                                                  antialias=True)[0],
                                    F.interpolate(r[None], size=96, mode="bilinear",
                                                  antialias=True)[0]]))
    by_hand = sum(F.interpolate((f[0:1] - f[1:2]).square().sum(1, keepdim=True), size=96,
                                mode="bilinear", align_corners=False)[0, 0] for f in feats)
    assert torch.allclose(a0, by_hand, rtol=1e-4, atol=1e-4)
    blurred = anomaly_map(q, r, fx, size=96)
    assert torch.allclose(blurred, gaussian_blur(a1[None, None], 4.0)[0, 0], atol=1e-4)


def test_cosine_distance_compares_unit_features(fx):
    q, r = _image(2), _image(3)
    kw = dict(blur_sigma=None, size=96, rgb_weight=0.0)
    cos = anomaly_map(q, r, fx, feature_distance="cosine", **kw)
    feats = fx.pyramid(torch.stack([F.interpolate(x[None], size=96, mode="bilinear",
                                                  antialias=True)[0] for x in (q, r)]))
    by_hand = sum(F.interpolate(2 * (1 - F.cosine_similarity(f[0:1], f[1:2], dim=1))[:, None],
                                size=96, mode="bilinear", align_corners=False)[0, 0]
                  for f in feats)
    assert torch.allclose(cos, by_hand, atol=1e-4)
    assert float(cos.max()) <= 4 * len(feats) + 1e-4  # |a - b|^2 <= 4 for unit vectors
    # a change of contrast alone barely moves cosine, but moves l2 a lot
    dim = 0.5 + 0.8 * (q - 0.5)
    l2 = anomaly_map(q, dim, fx, **kw).mean() / anomaly_map(q, r, fx, **kw).mean()
    c = anomaly_map(q, dim, fx, feature_distance="cosine", **kw).mean() / cos.mean()
    assert c < l2
    with pytest.raises(ValueError, match="feature distance"):
        anomaly_map(q, r, fx, feature_distance="l1")


def test_batched_equals_single(fx):
    q = torch.stack([_image(4), _image(5)])
    r = torch.stack([_image(6), _image(4)])
    batched = anomaly_map(q, r, fx)
    assert batched.shape == (2, 224, 224)
    for i in range(2):
        assert torch.allclose(batched[i], anomaly_map(q[i], r[i], fx), rtol=1e-4, atol=1e-4)
    assert torch.equal(image_score(batched), batched.flatten(1).amax(1))


def test_mask_multiplies_the_map(fx):
    q, r = _image(7), _image(8)
    full = anomaly_map(q, r, fx)
    assert torch.allclose(anomaly_map(q, r, fx, mask=torch.ones(1, 200, 200)), full)
    half = torch.zeros(1, 200, 200)
    half[:, :, :100] = 1.0
    masked = anomaly_map(q, r, fx, mask=half)
    assert float(masked[:, 120:].abs().max()) == 0.0
    assert torch.allclose(masked[:, :100], full[:, :100])


def test_gaussian_blur_matches_scipy_inside():
    x = torch.zeros(1, 1, 80, 80)
    x[0, 0, 40, 37] = 1.0
    ours = gaussian_blur(x, 4.0)[0, 0].numpy()
    ref = ndimage.gaussian_filter(x[0, 0].numpy(), 4.0)  # truncate 4 sigma
    assert np.abs(ours - ref).max() < 1e-7
    assert abs(ours.sum() - 1.0) < 1e-5


def test_resize_map():
    amap = torch.rand(224, 224)
    assert resize_map(amap, 400).shape == (400, 400)
    assert resize_map(amap[None].repeat(3, 1, 1), (300, 200)).shape == (3, 300, 200)
    const = torch.full((2, 224, 224), 0.7)
    assert torch.allclose(resize_map(const, 800), torch.full((2, 800, 800), 0.7))
    assert torch.allclose(resize_map(const, 100), torch.full((2, 100, 100), 0.7))


def test_bad_input(fx):
    with pytest.raises(ValueError):
        anomaly_map(torch.rand(2, 3, 32, 32), torch.rand(3, 3, 32, 32), fx)
    with pytest.raises(ValueError):
        anomaly_map(torch.rand(1, 32, 32), torch.rand(1, 32, 32), fx)
    with pytest.raises(ValueError):
        image_score(torch.rand(5))


def test_a_one_pixel_edge_shift_is_tolerated_and_a_stain_is_not():
    part = torch.ones(1, 3, 32, 32)
    part[..., 8:24, 8:20] = torch.tensor([0.1, 0.2, 0.6]).view(1, 3, 1, 1)
    moved = torch.roll(part, 1, dims=-1)  # the render draws the edges a pixel off
    assert float(shift_tolerant_error(part, moved, 0).max()) > 0.5
    assert float(shift_tolerant_error(part, moved, 1).max()) == 0.0
    stained = part.clone()
    stained[..., 14:19, 12:17] = torch.tensor([0.6, 0.5, 0.1]).view(1, 3, 1, 1)
    plain = shift_tolerant_error(stained, part, 0)
    tolerant = shift_tolerant_error(stained, part, 1)
    assert float(tolerant[..., 16, 14]) == pytest.approx(float(plain[..., 16, 14]))
    assert float(tolerant[..., 16, 14]) > 0.3
    with pytest.raises(ValueError, match="radius"):
        shift_tolerant_error(part, part, -1)


def _box(offset: float, side: int = 32, supersample: int = 12) -> torch.Tensor:
    """A dark box on white ``[1, 3, side, side]``, its left edge ``offset`` px to the
    right, each pixel the area average of its ``supersample``^2 sub-pixels (as a camera)."""
    n = side * supersample
    fine = torch.ones(1, 3, n, n)
    x0 = round((8 + offset) * supersample)
    fine[..., 8 * supersample:24 * supersample, x0:20 * supersample] = 0.2
    return torch.nn.functional.avg_pool2d(fine, supersample)


def test_sub_pixel_steps_match_an_edge_drawn_a_third_of_a_pixel_off_and_keep_a_stain():
    query, render = _box(1.0 / 3.0), _box(0.0)  # the photo's edge pixel a blend
    whole = rgb_error(query, render, 32, shift=1, subpixel=1)
    thirds = rgb_error(query, render, 32, shift=1, subpixel=3)
    assert float(whole.max()) > 0.15  # no whole-pixel shift matches the blended edge pixel
    assert float(thirds.max()) < 0.2 * float(whole.max())
    stained = query.clone()
    stained[..., 14:19, 12:17] = torch.tensor([0.6, 0.5, 0.1]).view(1, 3, 1, 1)
    assert float(rgb_error(stained, render, 32, shift=1, subpixel=3)[..., 16, 14]) > 0.2
    assert torch.equal(rgb_error(query, render, 32, 1, 1), shift_tolerant_error(query, render, 1))
    with pytest.raises(ValueError, match="sub-pixel"):
        rgb_error(query, render, 32, 1, 0)
