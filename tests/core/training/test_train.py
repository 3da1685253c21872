import threading

import pytest
import torch

from core.io import ProductModel, load_train_views
from core.splat import render
from core.training import TrainingCancelled, split_holdout, train_cloud, visual_hull_points
from tests.conftest import TINY_SIZE, tiny_train_config


def test_holdout_split_is_every_tenth():
    views = list(range(40))
    train, held = split_holdout(views, 10)
    assert held == [0, 10, 20, 30] and len(train) == 36
    assert split_holdout(views[:15], 10) == (views[:15], [])  # too few to spare any


def test_visual_hull_points_lie_on_the_object(tiny_class):
    views = load_train_views(tiny_class, TINY_SIZE)
    pts, rgb, voxel = visual_hull_points(views, 500, grid=32)
    assert pts.shape == (500, 3) and rgb.shape == (500, 3)
    assert pts.norm(dim=1).max() < 1.3  # the generator's object fits in radius ~1
    assert 0 < voxel < 0.2


def test_training_improves_and_densifies(tiny_class):
    views = load_train_views(tiny_class, TINY_SIZE)
    seen = []
    result = train_cloud(views, tiny_train_config(), progress=seen.append)
    assert result.holdout_psnr > result.initial_psnr + 4  # well above the initial render
    assert result.holdout_psnr > 24
    assert seen and seen[-1].iteration == 1200 and seen[-1].eta_s == 0
    assert any(p.gaussians > 2500 for p in seen)  # densification added Gaussians
    assert result.added > 0 and result.pruned > 0  # densification both adds and prunes
    assert len(result.cloud) == 2500 + result.added - result.pruned


def test_cancel_stops_training(tiny_class):
    views = load_train_views(tiny_class, TINY_SIZE)
    stop = threading.Event()
    calls = []

    def progress(p):
        calls.append(p.iteration)
        if p.iteration >= 20:
            stop.set()

    with pytest.raises(TrainingCancelled):
        train_cloud(views, tiny_train_config(), progress=progress, should_stop=stop.is_set)
    assert max(calls) < 100


def test_too_few_views_is_an_error(tiny_class):
    views = load_train_views(tiny_class, TINY_SIZE)[:3]
    with pytest.raises(ValueError, match="at least 4"):
        train_cloud(views, tiny_train_config())


def test_saved_model_renders_identically(tiny_model, tmp_path):
    model = ProductModel.load(tiny_model)
    model.save(tmp_path / "copy")
    again = ProductModel.load(tmp_path / "copy")
    cam = model.holdout_views[0].camera
    with torch.no_grad():
        a = render(model.cloud, cam).image
        b = render(again.cloud, cam).image
    assert torch.equal(a, b)
    assert len(again.train_views) == len(model.train_views)
    assert again.metadata["training"]["gaussians"] == len(again.cloud)
    assert torch.equal(again.extras["descriptors"], model.extras["descriptors"])


def test_no_opacity_reset_at_the_end_of_training():
    """A reset scheduled at the last step (iterations = reset_every) would save a faint
    cloud: the strategy skips resets within ``reset_recovery`` steps of the end."""
    import torch
    from torch import nn

    from core.splat import RenderOutput
    from core.training import DensifyConfig, DensifyStrategy

    cfg = DensifyConfig(start=10_000, stop=10_000, every=100, reset_every=1000,
                        reset_recovery=500)
    for iterations, expect_reset in ((1000, False), (1600, True)):
        params = {"means": nn.Parameter(torch.zeros(4, 3)),
                  "opacity_logits": nn.Parameter(torch.full((4,), 3.0))}
        opt = torch.optim.Adam([{"params": [p], "name": k} for k, p in params.items()])
        strategy = DensifyStrategy(cfg, 1.0, iterations)
        out = RenderOutput(torch.zeros(3, 2, 2), torch.zeros(1, 2, 2), torch.zeros(1, 2, 2),
                           torch.zeros(4, 2), torch.zeros(4, dtype=torch.long))
        strategy.step_post_backward(params, opt, out, 1000, 2, 2)
        reset = float(params["opacity_logits"].max()) < 0
        assert reset == expect_reset, iterations


def test_quality_warnings_flag_a_collapsed_model():
    from core.training.pipeline import quality_warnings
    from core.training.train import TrainResult

    def result(final, history):
        return TrainResult(None, [], [], final, None, None, 1.0, 1000,
                           [{"holdout_psnr": p} for p in history])

    assert quality_warnings(result(28.0, [27.0, 28.5])) == []
    drop = quality_warnings(result(15.3, [25.0, 28.5]))
    assert any("below the best" in w for w in drop) and any("below 20" in w for w in drop)


@pytest.mark.slow
def test_1000_iterations_train_as_well_as_1100(tiny_class):
    """The cpu preset's opacity reset falls on step 1000: a 1000-iteration run must not end
    on it (it once saved a 15 dB model from a 28 dB run)."""
    from core.training import TrainConfig

    views = load_train_views(tiny_class, TINY_SIZE)
    psnr = {}
    for n in (1000, 1100):
        cfg = TrainConfig.cpu(size=TINY_SIZE, iterations=n, max_gaussians=6000,
                              init_points=2500, holdout_every=20)
        psnr[n] = train_cloud(views, cfg).holdout_psnr
    assert psnr[1000] > psnr[1100] - 1.5, psnr


def test_a_shortened_run_keeps_the_schedule_in_proportion():
    """``--iterations 1100`` on the cpu preset once kept densifying up to the last step (the
    preset stopped at 2200 of 3000) and saved Gaussians it never fitted: 28.1 dB held out on a
    64 px class against 33.0 dB with the schedule scaled (docs/RESULTS.md)."""
    from core.training import TrainConfig

    base = TrainConfig.cpu()
    for n in (1100, 3000, 12000):
        cfg = TrainConfig.cpu(iterations=n)
        f = n / base.iterations
        assert cfg.densify.stop == round(base.densify.stop * f) < n
        assert cfg.densify.start == round(base.densify.start * f)
        assert cfg.densify.reset_every == round(base.densify.reset_every * f)
        assert cfg.densify.every == base.densify.every
    assert TrainConfig.cpu(iterations=base.iterations).densify == base.densify
    capped = TrainConfig.cpu(iterations=1100, max_gaussians=9000)  # as the service asks
    assert capped.densify.stop == round(base.densify.stop * 1100 / base.iterations)
    assert capped.densify.max_gaussians == 9000
    explicit = TrainConfig.cpu().with_overrides(iterations=500, densify=base.densify)
    assert explicit.densify == base.densify  # a schedule given with the length is kept
