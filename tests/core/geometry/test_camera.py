import json
import math

import torch

from core.geometry import Camera


def test_look_at_projects_target_to_centre():
    cam = Camera.look_at([0, -4, 0], [0, 0, 0], [0, 0, 1], math.radians(40), 64, 48)
    p = cam.world_to_cam @ torch.tensor([0.0, 0.0, 0.0, 1.0])
    assert p[2] > 0  # in front (OpenCV: +z forward)
    uv = cam.K @ p[:3] / p[2]
    assert torch.allclose(uv[:2], torch.tensor([32.0, 24.0]), atol=1e-5)
    # world up (+z) appears towards the top of the image (OpenCV y down)
    q = cam.world_to_cam @ torch.tensor([0.0, 0.0, 0.5, 1.0])
    assert (cam.K @ q[:3] / q[2])[1] < 24.0
    assert torch.allclose(cam.center, torch.tensor([0.0, -4.0, 0.0]), atol=1e-5)


def test_nerf_round_trip_and_scaling():
    c2w_gl = torch.tensor([[1.0, 0, 0, 0.5], [0, 0, -1, -3.0], [0, 1, 0, 0.2], [0, 0, 0, 1]])
    cam = Camera.from_nerf(c2w_gl, 0.6911, 800, 800)
    assert torch.allclose(cam.to_nerf(), c2w_gl, atol=1e-6)
    small = cam.scaled(128)
    assert small.width == small.height == 128
    assert math.isclose(small.fx, cam.fx * 128 / 800)
    assert math.isclose(small.fov_x, cam.fov_x, rel_tol=1e-9)
    assert torch.equal(Camera.from_dict(json.loads(json.dumps(cam.to_dict()))).world_to_cam,
                       cam.world_to_cam)


def test_lego_frame_looks_at_the_origin(lego_dir):
    meta = json.loads((lego_dir / "transforms_train.json").read_text())
    for frame in meta["frames"][:5]:
        cam = Camera.from_nerf(frame["transform_matrix"], meta["camera_angle_x"], 400, 400)
        assert abs(cam.center.norm().item() - 4.03) < 0.05  # cameras at radius 4.03
        p = cam.world_to_cam @ torch.tensor([0.0, 0.0, 0.0, 1.0])
        assert p[2] > 3.5  # the origin lies in front of the camera, along +z
        uv = cam.K @ p[:3] / p[2]
        assert (uv[:2] - 200).abs().max() < 40  # and near the image centre
        assert abs(cam.fx - 0.5 * 400 / math.tan(0.5 * meta["camera_angle_x"])) < 1e-3


def test_project_matches_the_intrinsics_and_drops_points_behind():
    cam = Camera.look_at([0, -4, 0], [0, 0, 0], [0, 0, 1], math.radians(40), 64, 48)
    pts = torch.tensor([[0.0, 0.0, 0.0], [0.3, 0.1, -0.2], [0.0, -6.0, 0.0]])
    uv = cam.project(pts)
    assert torch.allclose(uv[0], torch.tensor([32.0, 24.0], dtype=torch.float64), atol=1e-5)
    p = cam.world_to_cam @ torch.tensor([0.3, 0.1, -0.2, 1.0])
    assert torch.allclose(uv[1], (cam.K @ p[:3] / p[2])[:2].double(), atol=1e-4)
    assert torch.isnan(uv[2]).all()  # behind the camera
    # another pose: the target moves in the image
    moved = cam.world_to_cam.clone()
    moved[0, 3] += 0.1
    assert cam.project(pts[:1], moved)[0, 0] > 32.0
