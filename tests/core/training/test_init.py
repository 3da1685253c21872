"""Starting clouds: the visual hull, a seed point cloud (3DGS's initialisation), a scene."""

import numpy as np
import pytest
import torch

from core.io import load_train_views
from core.io.points import read_points
from core.training import TrainConfig
from core.training.init import MIN_SEED_POINTS, initial_cloud, visual_hull_points
from tests.conftest import TINY_SIZE


@pytest.fixture(scope="module")
def views(tiny_class):
    return load_train_views(tiny_class, TINY_SIZE)


def _gen():
    return torch.Generator().manual_seed(0)


def test_seed_points_inside_the_silhouettes_replace_the_hull_and_the_rest_are_dropped(views):
    on_part, _, _ = visual_hull_points(views, 2000, 48, generator=_gen())
    far = torch.rand(800, 3, generator=_gen()) * 0.5 + torch.tensor([2.0, 2.0, 2.0])
    cfg = TrainConfig.cpu(init_points=5000)
    cloud = initial_cloud(views, cfg, _gen(), torch.cat([on_part, far]))
    # the points on the part (but a few of the hull's jittered ones), none of the far ones
    assert 1600 <= len(cloud) <= 2000
    assert float(cloud.means.norm(dim=1).max()) < 1.5
    # too few seed points on the part: the visual hull, as without points
    few = initial_cloud(views, cfg, _gen(), on_part[: MIN_SEED_POINTS - 1])
    assert len(few) == min(cfg.init_points, cfg.densify.max_gaussians)


def test_a_scene_starts_from_its_points_or_from_the_ball_the_cameras_surround(views):
    cfg = TrainConfig.cpu(mode="scene", init_points=3000)
    ball = initial_cloud(views, cfg, _gen())
    radius = float(torch.stack([v.camera.center for v in views]).norm(dim=1).median())
    assert len(ball) == 3000 and float(ball.means.norm(dim=1).max()) <= radius + 1e-4
    pts = torch.randn(1000, 3, generator=_gen())
    seeded = initial_cloud(views, cfg, _gen(), pts)
    assert torch.equal(seeded.means.sort(0).values, pts.sort(0).values)
    with pytest.raises(ValueError, match="mode must be one of"):
        TrainConfig.cpu(mode="everything")


def test_points_are_read_from_a_ply_and_a_colmap_model(tmp_path):
    from plyfile import PlyData, PlyElement

    from tests.core.io.test_capture import write_colmap

    xyz = np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32)
    v = np.zeros(50, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    v["x"], v["y"], v["z"] = xyz.T
    PlyData([PlyElement.describe(v, "vertex")]).write(str(tmp_path / "p.ply"))
    np.testing.assert_allclose(read_points(tmp_path / "p.ply"), xyz)
    root = write_colmap(tmp_path / "c")
    np.testing.assert_allclose(read_points(root / "sparse" / "0"), [[0.1, 0.2, 0.3]])
    (tmp_path / "bad.ply").write_text("not a ply")
    with pytest.raises(ValueError, match=r"bad\.ply: not a point cloud"):
        read_points(tmp_path / "bad.ply")
