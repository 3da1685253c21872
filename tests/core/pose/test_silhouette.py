import torch

from core.geometry.se3 import pose_errors
from core.pose.long_axis import turned
from core.pose.restarts import restart_at_working_size
from core.pose.results import PoseDiagnostics, PoseResult
from core.pose.silhouette import align_silhouette, outline

from .test_long_axis import bar_missing_its_end


def rotation_error(world_to_cam, truth):
    return pose_errors(torch.linalg.inv(world_to_cam.double()), truth.cam_to_world.double())[0]


def test_the_outline_brings_a_start_back_into_the_basin_of_the_working_size():
    """A bar missing its end, a start turned 0.3 rad about the vertical: refined at the
    working size alone (as a restart refines) it ends 0.4 rad off; aligned to the query's
    outline first, the same refinement ends at the truth. A restart returns both."""
    cloud, truth, query, config = bar_missing_its_end(0.85)
    bg = torch.ones(3)
    start = truth.with_pose(turned(truth.world_to_cam, torch.zeros(3), torch.tensor([0, 1.0, 0]),
                                   -0.3).to(truth.world_to_cam))
    aligned, renders = align_silhouette(cloud, start, query, bg, prior=config.outline_prior)
    assert renders > 1
    assert rotation_error(aligned, truth) < 0.2 < rotation_error(start.world_to_cam, truth)

    pose = PoseResult(start.world_to_cam, 1.0, 0, True,
                      diagnostics=PoseDiagnostics(candidates_world_to_cam=[start.world_to_cam]))
    both = restart_at_working_size(cloud, start, pose, query, config, bg)
    assert len(both) == 2 and both[1].renders > both[0].renders
    errors = [pose_errors(p.cam_to_world, truth.cam_to_world)[0] for p in both]
    assert errors[0] > 0.2 and errors[1] < 0.02  # the start itself, then aligned first


def test_nothing_to_align_leaves_the_start():
    cloud, truth, query, config = bar_missing_its_end(0.85)
    bg = torch.ones(3)
    blank = torch.ones_like(query)
    w2c, renders = align_silhouette(cloud, truth, blank, bg)
    assert renders == 0 and torch.equal(w2c, truth.world_to_cam)
    away = truth.world_to_cam.clone()
    away[2, 3] = -5.0  # the part behind the camera: the render shows no outline
    w2c, renders = align_silhouette(cloud, truth.with_pose(away), query, bg)
    assert renders == 1 and torch.equal(w2c, away)


def test_the_outline_is_the_border_of_the_part():
    part = torch.zeros(7, 7, dtype=torch.bool)
    part[1:6, 2:5] = True
    ring = outline(part)
    assert ring.sum() == 5 * 3 - 3 * 1 and not ring[2:5, 3].any() and ring[1, 2:5].all()
