"""The normal-error field: splatting maps back onto the cloud, rendering it, and its use by
calibration and detection."""

import math
from types import SimpleNamespace

import pytest
import torch

from core.anomaly import Detector, calibrate
from core.anomaly.calibrate import _normal_error_fields
from core.anomaly.detect import NORMAL_ERROR
from core.anomaly.normal_error import NormalErrorField, field_values, splat_back
from core.geometry import Camera
from core.io import ProductModel
from core.splat import GaussianCloud, render


def blobs(n=400, seed=0):
    g = torch.Generator().manual_seed(seed)
    pts = torch.randn(n, 3, generator=g) * 0.3
    return GaussianCloud.from_points(pts, torch.rand(n, 3, generator=g), 0.06, opacity=0.8)


def camera(azimuth=0.0, side=40):
    eye = [4 * math.cos(azimuth), 4 * math.sin(azimuth), 1.0]
    return Camera.look_at(eye, [0, 0, 0], [0, 0, 1], math.radians(40), side, side)


def test_splat_back_uses_the_renders_blending_weights():
    cloud, cam = blobs(), camera()
    num, den = splat_back(cloud, cam, torch.ones(40, 40))
    assert torch.allclose(num, den, atol=1e-6)
    with torch.no_grad():
        alpha = render(cloud, cam).alpha
    assert float(den.sum()) == pytest.approx(float(alpha.sum()), rel=1e-4)
    # a map that is 1 on the image's left half only: the Gaussians seen there carry it
    left = torch.zeros(40, 40)
    left[:, :20] = 1.0
    num, den = splat_back(cloud, cam, left)
    seen = den > 1e-3
    share = num[seen] / den[seen]
    x = (cam.world_to_cam[:3, :3].float() @ cloud.means.T + cam.world_to_cam[:3, 3:].float())[0]
    assert share[x[seen] < -0.2].mean() > 0.9 and share[x[seen] > 0.2].mean() < 0.1


def test_the_field_is_its_value_on_the_part_and_nought_off_it():
    cloud, cam = blobs(), camera()
    field = NormalErrorField(cloud, torch.full((len(cloud),), 3.0), level=2.0)
    m = field.at(cam, 64)
    assert m.shape == (64, 64)
    assert m[32, 32] == pytest.approx(3.0, rel=0.02) and m[0, 0] == 0.0
    out = field.normalise(torch.ones(64, 64), cam)
    assert out[32, 32] == pytest.approx(1 / 5, rel=0.02) and out[0, 0] == pytest.approx(0.5)
    with pytest.raises(ValueError, match="calibrate the model again"):
        NormalErrorField(cloud, torch.ones(len(cloud) - 1), level=1.0)


def test_a_calibration_image_is_divided_by_the_other_views_field():
    cloud = blobs()
    cams = [camera(0.0), camera(1.0), camera(0.02)]  # views 0, 1 and a shifted copy of 0
    g = torch.Generator().manual_seed(1)
    maps = [torch.rand(56, 56, generator=g) * 5 for _ in cams]
    det = SimpleNamespace(cloud=cloud, working_size=(40, 40))
    others, values, level, divided = _normal_error_fields(det, maps, cams, [0, 1, 0], 2,
                                                          [True, True, True])

    def sums(k):
        return splat_back(cloud, cams[k], torch.nn.functional.interpolate(
            maps[k][None, None], size=(40, 40), mode="bilinear", align_corners=False,
            antialias=True)[0, 0])

    prior = float(torch.stack([m.max() for m in maps]).median())
    n1, d1 = sums(1)
    assert torch.allclose(others(0).value, field_values(n1, d1, prior), rtol=1e-4, atol=1e-5)
    (n0, d0), (n2, d2) = sums(0), sums(2)
    assert torch.allclose(others(1).value, field_values(n0 + n2, d0 + d2, prior), rtol=1e-4,
                          atol=1e-5)
    assert torch.allclose(others(None).value, values) and level > 0
    for k, v in enumerate([0, 1, 0]):  # each map over the others' field at its camera
        assert torch.allclose(divided[k], others(v).normalise(maps[k], cams[k]))
    # a map whose pose was lost adds nothing to the field, but is divided all the same
    others, _, _, divided = _normal_error_fields(det, maps, cams, [0, 1, 0], 2,
                                                 [True, True, False])
    prior = float(torch.stack([maps[0].max(), maps[1].max()]).median())
    assert torch.allclose(others(1).value, field_values(n0, d0, prior), rtol=1e-4, atol=1e-5)
    assert len(divided) == 3


def test_calibration_stores_the_field_and_detection_uses_it(tiny_model, tmp_path):
    model = ProductModel.load(tiny_model)  # calibrated by training, with the default field
    assert model.metadata["calibration"]["normal_error_level"] > 0
    assert model.extras[NORMAL_ERROR].shape == (len(model.cloud),)
    model.save(tmp_path / "m")
    det = Detector.load(tmp_path / "m")
    assert det.normal_error is not None
    image = model.holdout_views[0].image
    first = det.detect(image)
    # the same detection without the field: the map divided by the field there, no more
    raw = Detector.load(tmp_path / "m")
    raw.normal_error = None
    plain = raw.detect(image)
    field = det.normal_error.at(det.pose_camera(first.pose), 224) + det.normal_error.level
    assert not torch.allclose(first.anomaly_map, plain.anomaly_map)
    assert first.score == pytest.approx(float((det.combine(det.compare(
        det.working_image(image), first.pose).terms) / field).max()), rel=1e-4)

    (tmp_path / "m" / "extras" / f"{NORMAL_ERROR}.pt").unlink()
    with pytest.raises(ValueError, match="calibrate it again"):
        Detector.load(tmp_path / "m")


def test_calibration_without_the_field_keeps_the_raw_map(tiny_model):
    model = ProductModel.load(tiny_model)
    det = Detector(model)
    cal = calibrate(det, model.holdout_views[:3], shifts=0, normal_error=False)  # cheaper
    assert "normal_error_level" not in cal and NORMAL_ERROR not in model.extras
    assert det.normal_error is None
