"""Detection when the station differs from training: a textured background (with its
plate), a global exposure change. On the tiny generated class of the shared fixtures."""

import pytest
import torch

from core.anomaly import Detector
from tests.core.io.test_foreground import texture


@pytest.fixture(scope="module")
def good_items(tiny_class):
    from core.io import load_mad_test

    return [it for it in load_mad_test(tiny_class, 40) if it.label == 0]


def _on(image: torch.Tensor, background: torch.Tensor) -> torch.Tensor:
    part = (1 - image).amax(0, keepdim=True) > 0.04
    return torch.where(part, image, background)


def _stain(image: torch.Tensor) -> torch.Tensor:
    out = image.clone()
    obj = (1 - image).amax(0) > 0.1
    ys, xs = obj.nonzero(as_tuple=True)
    cy, cx = int(ys.float().mean()), int(xs.float().mean())
    out[:, cy - 4:cy + 4, cx - 4:cx + 4] = torch.tensor([1.0, 0.0, 1.0])[:, None, None]
    return out


def test_a_textured_station_with_its_plate_scores_good_parts_normal_and_finds_defects(
        tiny_model, good_items):
    det = Detector.load(tiny_model)
    plate = texture(40, 40, seed=1)
    plain = [det.detect(it.image) for it in good_items]
    assert all(r.background == "white" for r in plain)
    det.set_background(plate)
    on_plate = [det.detect(_on(it.image, plate)) for it in good_items]
    assert all(r.background == "plate" for r in on_plate)
    for a, b in zip(plain, on_plate):
        assert (b.label == "anomalous") == (a.label == "anomalous")
    defect = det.detect(_on(_stain(good_items[0].image), plate))
    assert defect.label == "anomalous" and defect.score > max(r.score for r in on_plate)
    # without the plate the station cannot be told from the part: it says so
    det.set_background(None)
    assert det.detect(_on(good_items[0].image, plate)).background == "none"


@pytest.mark.parametrize("gain", [0.8, 1.2])
def test_a_global_exposure_change_does_not_flip_a_good_part(tiny_model, good_items, gain):
    det = Detector.load(tiny_model)
    for it in good_items:
        before = det.detect(it.image)
        after = det.detect((it.image * gain).clamp(0, 1))
        if before.label == "normal":
            assert after.label != "anomalous", (it.name, before.score, after.score)
        assert after.exposure.significant
        # the fitted gain follows the change (clipping at white pulls 1.2 down)
        assert abs(float(after.exposure.gain.mean()) - gain) < 0.12
    stained = det.detect((_stain(good_items[0].image) * gain).clamp(0, 1))
    assert stained.label == "anomalous"
