"""Detection when the station differs from training: a textured background (with its
plate), a global exposure change. On the tiny generated class of the shared fixtures."""

import pytest
import torch

from core.anomaly import Detector


@pytest.fixture(scope="module")
def good_items(tiny_class):
    from core.io import load_mad_test

    return [it for it in load_mad_test(tiny_class, 40) if it.label == 0]


def _stain(image: torch.Tensor, plate: torch.Tensor | None = None) -> torch.Tensor:
    """A magenta patch on the part (the pixels that differ from white, or from ``plate``)."""
    out = image.clone()
    obj = ((1 if plate is None else plate) - image).abs().amax(0) > 0.1
    ys, xs = obj.nonzero(as_tuple=True)
    cy, cx = int(ys.float().mean()), int(xs.float().mean())
    out[:, cy - 4:cy + 4, cx - 4:cx + 4] = torch.tensor([1.0, 0.0, 1.0])[:, None, None]
    return out


@pytest.fixture(scope="module")
def textured_class(tmp_path_factory):
    """The tiny class's object (same seed: the same creature, views and defects) generated
    on textured backdrops: training views with masks, test views on the station plate."""
    from core.synth import SynthConfig, generate_class
    from tests.conftest import TINY_SIZE

    return generate_class(tmp_path_factory.mktemp("textured"), 0, seed=3,
                          config=SynthConfig.cpu(size=TINY_SIZE, train_views=105,
                                                 test_per_type=2, background="texture"))


def test_masked_training_views_on_backdrops_are_the_part_on_white(textured_class, tiny_class):
    from core.io import load_train_views

    tex, white = load_train_views(textured_class), load_train_views(tiny_class)
    assert torch.all(tex[0].image[:, 0, :] == 1.0)
    diff = torch.stack([(a.image - b.image).abs().mean() for a, b in zip(tex, white)])
    assert float(diff.max()) < 0.01


def test_a_textured_station_with_its_plate_keeps_the_defects_found_on_white(
        tiny_model, textured_class, tiny_class):
    """The same parts photographed on the station's texture, with its plate: every defect
    found on white is still found. (At this 40 px size the good views' edges are a large
    share of the part and are called anomalous on the texture; at 128 px the good views
    stay normal: bench/issue13_conditions.py, docs/RESULTS.md.)"""
    from core.io import load_mad_test, read_image

    det = Detector.load(tiny_model)
    white_items = load_mad_test(tiny_class, 40)
    white = [det.detect(it.image) for it in white_items]
    det.set_background(read_image(textured_class / "background.png"))
    items = load_mad_test(textured_class, 40)
    assert [it.name for it in items] == [it.name for it in white_items]
    on_plate = [det.detect(it.image) for it in items]
    assert all(r.background == "plate" for r in on_plate)
    found = [i for i, (r, it) in enumerate(zip(white, items))
             if it.label == 1 and r.label == "anomalous"]
    assert found and all(on_plate[i].label == "anomalous" for i in found)
    # without the plate the station cannot be told from the part: it says so
    det.set_background(None)
    assert det.detect(items[0].image).background == "none"


@pytest.mark.parametrize("gain", [0.8, 1.2])
def test_a_global_exposure_change_does_not_flip_a_good_part(tiny_model, good_items, gain):
    det = Detector.load(tiny_model)
    for it in good_items:
        before = det.detect(it.image)
        after = det.detect((it.image * gain).clamp(0, 1))
        if before.label == "normal":
            assert after.label != "anomalous", (it.name, before.score, after.score)
        assert after.exposure.significant
        assert "rerefine" in after.timings  # the correction fits better: the pose is refined again
        # the fitted gain follows the change (clipping at white pulls 1.2 down)
        assert abs(float(after.exposure.gain.mean()) - gain) < 0.12
    stained = det.detect((_stain(good_items[0].image) * gain).clamp(0, 1))
    assert stained.label == "anomalous"
