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
