"""The per-channel exposure fit: global changes removed, a local defect kept."""

import pytest
import torch

from core.anomaly.exposure import correct, correction_fits_better, fit_exposure


def test_a_global_change_is_fitted_despite_a_defect_and_removed():
    g = torch.Generator().manual_seed(0)
    render = 0.2 + 0.6 * torch.rand(3, 40, 40, generator=g)
    gain, offset = torch.tensor([0.8, 0.85, 0.78]), torch.tensor([0.02, -0.01, 0.03])
    query = gain[:, None, None] * render + offset[:, None, None]
    query[:, 5:12, 5:12] = torch.tensor([1.0, 0.0, 1.0])[:, None, None]  # a stain
    region = torch.ones(40, 40, dtype=torch.bool)
    e = fit_exposure(query, render, region)
    assert torch.allclose(e.gain, gain, atol=0.01) and torch.allclose(e.offset, offset, atol=0.01)
    assert e.significant and e.pixels < 40 * 40 - 40  # the stain was left out
    fixed = correct(query, e, torch.ones(40, 40))
    assert (fixed[:, 20:, 20:] - render[:, 20:, 20:]).abs().max() < 0.02
    assert (fixed[:, 5:12, 5:12] - render[:, 5:12, 5:12]).abs().amax(0).min() > 0.2


def test_no_change_is_not_significant_and_too_few_pixels_fit_nothing():
    render = torch.rand(3, 20, 20)
    assert not fit_exposure(render, render, torch.ones(20, 20, dtype=torch.bool)).significant
    few = torch.zeros(20, 20, dtype=torch.bool)
    few[:3, :3] = True
    assert fit_exposure(render * 0.5, render, few).pixels == 0


def test_the_drift_is_the_change_of_the_colours_the_part_shows():
    """On a part of one colour (a little shading), gain and offset are poorly determined
    and trade off; what matters is how much the colours shown change. A plain part once
    reported a drift of 0.4 on a good photo and had its pose refined twice."""
    g = torch.Generator().manual_seed(1)
    render = 0.7 + 0.05 * torch.rand(3, 30, 30, generator=g)  # one grey, shaded
    query = 1.4 * render - 0.29  # the same greys, give or take 0.01
    e = fit_exposure(query, render, torch.ones(30, 30, dtype=torch.bool))
    assert float((e.gain - 1).abs().max()) > 0.3  # the fit itself wanders
    assert e.drift < 0.02
    darker = fit_exposure(0.8 * render, render, torch.ones(30, 30, dtype=torch.bool))
    assert darker.drift == pytest.approx(0.2 * 0.75, abs=0.01)  # a real 20 % change


def test_a_real_change_fits_better_once_corrected_and_a_wrong_correction_does_not():
    """The second pose refinement runs only where the correction fits the render better."""
    g = torch.Generator().manual_seed(2)
    render = 0.2 + 0.6 * torch.rand(3, 40, 40, generator=g)
    part = torch.ones(40, 40)
    darker = 0.8 * render
    e = fit_exposure(darker, render, part.bool())
    assert correction_fits_better(darker, correct(darker, e, part), render)
    # the same correction applied to a photo whose exposure did not change makes it worse
    assert not correction_fits_better(render, correct(render, e, part), render)


@pytest.mark.parametrize("change", [1.0, 0.8])
def test_a_defect_over_a_third_of_a_small_part_does_not_drag_the_fit(change):
    """At 40 px a part shows some 150 pixels, and an 8 x 8 px stain is a third of them. A
    first least-squares fit over all of them was dragged so far that the part's good pixels
    were dropped as the outliers: a good grey corrected to a gain of 0.53 in red, and the
    comparison found only 12 % of the pixels agreeing."""
    g = torch.Generator().manual_seed(3)
    render = 0.4 + 0.3 * torch.rand(3, 12, 12, generator=g)
    query = change * render
    query[:, :7, :7] = torch.tensor([1.0, 0.0, 1.0])[:, None, None]
    e = fit_exposure(query, render, torch.ones(12, 12, dtype=torch.bool))
    assert torch.allclose(e.gain, torch.full((3,), change), atol=0.02)
    assert e.offset.abs().max() < 0.02 and e.pixels == 144 - 49
