import math

import pytest
import torch

from core.geometry import se3


def test_exp_log_round_trip():
    torch.manual_seed(0)
    xi = torch.randn(64, 6, dtype=torch.float64)
    xi[:, :3] *= 2.0 / xi[:, :3].norm(dim=1, keepdim=True).clamp_min(1) # angles < 2 rad
    xi[:8] *= 1e-6  # near identity
    assert torch.allclose(se3.se3_log(se3.se3_exp(xi)), xi, atol=1e-9)
    T = se3.se3_exp(xi)
    assert torch.allclose(se3.se3_exp(se3.se3_log(T)), T, atol=1e-9)


def test_so3_log_near_pi():
    omega = torch.tensor([0.0, 0.0, math.pi - 1e-7], dtype=torch.float64)
    assert torch.allclose(se3.so3_log(se3.so3_exp(omega)).abs(), omega, atol=1e-6)


def test_exp_matches_matrix_exponential():
    xi = torch.tensor([0.3, -0.2, 0.5, 1.0, 2.0, -0.5], dtype=torch.float64)
    m = torch.zeros(4, 4, dtype=torch.float64)
    m[:3, :3] = se3.hat(xi[:3])
    m[:3, 3] = xi[3:]
    assert torch.allclose(se3.se3_exp(xi), torch.linalg.matrix_exp(m), atol=1e-12)


def test_screw_closed_form_of_the_paper():
    omega = torch.tensor([1.0, 2.0, 2.0], dtype=torch.float64) / 3
    v = torch.tensor([0.1, -0.4, 0.3], dtype=torch.float64)
    theta = torch.tensor(0.7, dtype=torch.float64)
    w = se3.hat(omega)
    eye = torch.eye(3, dtype=torch.float64)
    rot = eye + torch.sin(theta) * w + (1 - torch.cos(theta)) * w @ w
    g = eye * theta + (1 - torch.cos(theta)) * w + (theta - torch.sin(theta)) * w @ w
    T = se3.screw_to_matrix(omega, v, theta)
    assert torch.allclose(T[:3, :3], rot, atol=1e-12)
    assert torch.allclose(T[:3, 3], g @ v, atol=1e-12)


def test_gradcheck_exp_at_identity_and_away():
    for xi in (torch.zeros(6, dtype=torch.float64), torch.randn(6, dtype=torch.float64)):
        assert torch.autograd.gradcheck(se3.se3_exp, (xi.requires_grad_(),))


def test_quaternion_round_trip_and_product():
    torch.manual_seed(1)
    q = torch.randn(32, 4, dtype=torch.float64)
    q = q / q.norm(dim=1, keepdim=True)
    r = se3.quaternion_to_rotation(q)
    q2 = se3.rotation_to_quaternion(r)
    assert torch.allclose((q * q2).sum(1).abs(), torch.ones(32, dtype=torch.float64), atol=1e-9)
    p = se3.quaternion_multiply(q[:16], q[16:])
    assert torch.allclose(se3.quaternion_to_rotation(p), r[:16] @ r[16:], atol=1e-9)
    # wxyz: a rotation of 90 deg about z
    qz = torch.tensor([math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)], dtype=torch.float64)
    assert torch.allclose(se3.quaternion_to_rotation(qz) @ torch.tensor([1.0, 0, 0], dtype=torch.float64),
                          torch.tensor([0.0, 1, 0], dtype=torch.float64), atol=1e-12)


def test_rotation_error_hand_computed():
    ident = torch.tensor([1.0, 0, 0, 0])
    half = math.radians(30) / 2
    qx = torch.tensor([math.cos(half), math.sin(half), 0, 0])
    assert se3.rotation_error(ident, qx).item() == pytest.approx(math.radians(30), abs=1e-6)
    assert se3.rotation_error(ident, -ident).item() == pytest.approx(0.0, abs=1e-3)


def test_pose_errors_hand_computed():
    a = torch.eye(4, dtype=torch.float64)
    b = torch.eye(4, dtype=torch.float64)
    b[:3, :3] = se3.so3_exp(torch.tensor([0.0, 0.0, 0.1], dtype=torch.float64))
    b[:3, 3] = torch.tensor([3.0, 4.0, 0.0])
    rot, trans = se3.pose_errors(a, b)
    assert rot == pytest.approx(0.1, abs=1e-6)
    assert trans == pytest.approx(5.0)


def test_invert_rigid():
    T = se3.se3_exp(torch.randn(5, 6, dtype=torch.float64))
    assert torch.allclose(se3.invert_rigid(T), torch.linalg.inv(T), atol=1e-10)


def test_orbits_turn_the_camera_about_the_pivot():
    torch.manual_seed(1)
    w2c = se3.se3_exp(torch.randn(6, dtype=torch.float64))
    pivot = torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64)
    turned = se3.orbits(w2c, pivot, 0.01)
    assert turned.shape == (4, 4, 4)
    p = torch.cat([pivot, torch.ones(1, dtype=torch.float64)])
    for t in turned:  # the pivot stays where the camera sees it ...
        assert torch.allclose(t @ p, w2c @ p, atol=1e-12)
        rel = t[:3, :3] @ w2c[:3, :3].T  # ... and the camera turned by the angle
        assert math.isclose(float(se3.so3_log(rel).norm()), 0.01, rel_tol=1e-9)
    # the turns' axes in camera terms: the camera's own x and y axes, either way
    cam_axes = [se3.so3_log(t[:3, :3] @ w2c[:3, :3].T) / 0.01 for t in turned]
    assert torch.allclose(cam_axes[0], -cam_axes[1]) and torch.allclose(cam_axes[2], -cam_axes[3])
    assert torch.allclose(cam_axes[0].abs(), torch.tensor([1.0, 0, 0], dtype=torch.float64), atol=1e-9)
    assert torch.allclose(cam_axes[2].abs(), torch.tensor([0, 1.0, 0], dtype=torch.float64), atol=1e-9)
    assert torch.allclose(se3.orbits(w2c, pivot, 0.0), w2c.expand(4, 4, 4))
