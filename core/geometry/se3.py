"""SE(3) and SO(3): exponential and logarithm maps, the paper's screw parametrisation,
quaternions (wxyz) and the pose errors of the paper.

A twist is a 6-vector ``xi = (omega, v)``: rotation part first, as the screw axis
``S = (omega, v)`` of Modern Robotics / the paper. ``exp(xi)`` is the 4x4 matrix
``[[R, V v], [0, 1]]`` with ``R = exp([omega])``. Every function accepts leading batch
dimensions and is differentiable everywhere, including at the identity (small angles use
Taylor expansions, so ``gradcheck`` passes at ``xi = 0``).
"""

from __future__ import annotations

import torch
from kornia.geometry.conversions import quaternion_to_rotation_matrix as _kornia_quat_to_rot
from kornia.geometry.conversions import rotation_matrix_to_quaternion as _kornia_rot_to_quat
from torch import Tensor

_SMALL = 1e-4  # below this angle (radians) the series expansions are used


def hat(omega: Tensor) -> Tensor:
    """Skew-symmetric matrix ``[..., 3, 3]`` of ``omega [..., 3]`` (``hat(w) @ x = w x x``)."""
    wx, wy, wz = omega.unbind(-1)
    zero = torch.zeros_like(wx)
    return torch.stack([zero, -wz, wy, wz, zero, -wx, -wy, wx, zero], -1).reshape(
        *omega.shape[:-1], 3, 3)


def _coefficients(theta2: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """A = sin t / t, B = (1 - cos t) / t^2, C = (t - sin t) / t^3, safe at t = 0."""
    small = theta2 < _SMALL**2
    t2 = torch.where(small, torch.ones_like(theta2), theta2)
    t = t2.sqrt()
    a = torch.where(small, 1 - theta2 / 6 + theta2**2 / 120, torch.sin(t) / t)
    b = torch.where(small, 0.5 - theta2 / 24 + theta2**2 / 720, (1 - torch.cos(t)) / t2)
    c = torch.where(small, 1 / 6 - theta2 / 120 + theta2**2 / 5040, (t - torch.sin(t)) / (t2 * t))
    return a, b, c


def so3_exp(omega: Tensor) -> Tensor:
    """Rotation matrix ``[..., 3, 3]`` of the rotation vector ``omega [..., 3]`` (Rodrigues)."""
    a, b, _ = _coefficients((omega * omega).sum(-1))
    w = hat(omega)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device)
    return eye + a[..., None, None] * w + b[..., None, None] * (w @ w)


def so3_log(rotation: Tensor) -> Tensor:
    """Rotation vector ``[..., 3]`` of ``rotation [..., 3, 3]``; robust near pi (through the
    quaternion)."""
    q = rotation_to_quaternion(rotation)
    q = torch.where(q[..., :1] < 0, -q, q)  # w >= 0: angle in [0, pi]
    w, xyz = q[..., 0], q[..., 1:]
    s2 = (xyz * xyz).sum(-1)
    small = s2 < _SMALL**2
    s = torch.where(small, torch.ones_like(s2), s2).sqrt()
    # angle = 2 atan2(s, w); omega = angle * xyz / s, and 2 / w near the identity.
    scale = torch.where(small, 2.0 / w.clamp_min(1e-12) * (1 - s2 / (3 * w.clamp_min(1e-12) ** 2)),
                        2.0 * torch.atan2(s, w) / s)
    return xyz * scale[..., None]


def se3_exp(xi: Tensor) -> Tensor:
    """4x4 rigid transform ``[..., 4, 4]`` of the twist ``xi = (omega, v) [..., 6]``."""
    if xi.shape[-1] != 6:
        raise ValueError(f"a twist has 6 components, got shape {tuple(xi.shape)}")
    omega, v = xi[..., :3], xi[..., 3:]
    a, b, c = _coefficients((omega * omega).sum(-1))
    w = hat(omega)
    w2 = w @ w
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device)
    rot = eye + a[..., None, None] * w + b[..., None, None] * w2
    vmat = eye + b[..., None, None] * w + c[..., None, None] * w2
    t = (vmat @ v[..., None])[..., 0]
    top = torch.cat([rot, t[..., None]], -1)
    bottom = torch.zeros(*xi.shape[:-1], 1, 4, dtype=xi.dtype, device=xi.device)
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], -2)


def se3_log(transform: Tensor) -> Tensor:
    """Twist ``(omega, v) [..., 6]`` of a rigid transform ``[..., 4, 4]``."""
    rot, t = transform[..., :3, :3], transform[..., :3, 3]
    omega = so3_log(rot)
    theta2 = (omega * omega).sum(-1)
    a, b, _ = _coefficients(theta2)
    small = theta2 < _SMALL**2
    t2 = torch.where(small, torch.ones_like(theta2), theta2)
    # V^-1 = I - W/2 + k W^2, k = (1 - A / (2B)) / theta^2 -> 1/12 at 0.
    k = torch.where(small, 1 / 12 + theta2 / 720, (1 - a / (2 * b)) / t2)
    w = hat(omega)
    eye = torch.eye(3, dtype=transform.dtype, device=transform.device)
    vinv = eye - 0.5 * w + k[..., None, None] * (w @ w)
    return torch.cat([omega, (vinv @ t[..., None])[..., 0]], -1)


def screw_to_matrix(omega: Tensor, v: Tensor, theta: Tensor) -> Tensor:
    """The paper's ``T = exp([S] theta)`` for a screw axis ``S = (omega [..., 3], v [..., 3])``
    and a distance ``theta [...]``. For unit ``omega`` this is the paper's closed form
    ``[[Rot(omega, theta), G(theta) v], [0, 1]]``; ``omega`` is not normalised (as in the
    reference code), which makes it the exponential of the twist ``theta * (omega, v)``."""
    theta = torch.as_tensor(theta, dtype=omega.dtype, device=omega.device)
    return se3_exp(torch.cat([omega, v], -1) * theta[..., None])


def invert_rigid(transform: Tensor) -> Tensor:
    """Inverse ``[..., 4, 4]`` of a rigid transform, without a general matrix inverse."""
    rot_t = transform[..., :3, :3].transpose(-1, -2)
    t = -(rot_t @ transform[..., :3, 3:4])
    out = torch.zeros_like(transform)
    out[..., :3, :3] = rot_t
    out[..., :3, 3:4] = t
    out[..., 3, 3] = 1
    return out


def orbits(world_to_cam: Tensor, pivot: Tensor, angle: float) -> Tensor:
    """The camera ``world_to_cam [4, 4]`` turned by ``+-angle`` (radians) about its own x and
    y axes through ``pivot [3]`` (world coordinates): ``[4, 4, 4]``, the turns about +x, -x,
    +y, -y. The pivot stays where it is in the image's centre line; what lies in front of or
    behind it moves by parallax, as when the camera looks from a slightly other direction."""
    w2c = world_to_cam.double()
    p = pivot.to(w2c).reshape(3)
    axes = torch.stack([w2c[0, :3], -w2c[0, :3], w2c[1, :3], -w2c[1, :3]])  # in the world
    turn = torch.eye(4, dtype=w2c.dtype, device=w2c.device).repeat(4, 1, 1)
    rot = so3_exp(axes * angle)
    turn[:, :3, :3] = rot.transpose(-1, -2)  # the world turned back: the camera turned on
    turn[:, :3, 3] = p - (rot.transpose(-1, -2) @ p)
    return (w2c @ turn).to(world_to_cam.dtype)


# --- quaternions (w, x, y, z) ----------------------------------------------------------
def quaternion_to_rotation(q: Tensor) -> Tensor:
    """Rotation matrix ``[..., 3, 3]`` of a quaternion ``q [..., 4]`` (wxyz, normalised here)."""
    return _kornia_quat_to_rot(q / q.norm(dim=-1, keepdim=True))


def rotation_to_quaternion(rotation: Tensor) -> Tensor:
    """Unit quaternion ``[..., 4]`` (wxyz) of ``rotation [..., 3, 3]``; sign not fixed."""
    return _kornia_rot_to_quat(rotation.contiguous())


def quaternion_multiply(q1: Tensor, q2: Tensor) -> Tensor:
    """Hamilton product ``q1 * q2`` of wxyz quaternions ``[..., 4]`` (rotate by q2, then q1)."""
    w1, x1, y1, z1 = q1.unbind(-1)
    w2, x2, y2, z2 = q2.unbind(-1)
    return torch.stack([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ], -1)


# --- the paper's pose errors -----------------------------------------------------------
def rotation_error(q1: Tensor, q2: Tensor) -> Tensor:
    """Phi(q1, q2) = 2 arccos |q1 . q2| in radians, for unit quaternions ``[..., 4]``."""
    q1 = q1 / q1.norm(dim=-1, keepdim=True)
    q2 = q2 / q2.norm(dim=-1, keepdim=True)
    return 2 * torch.arccos((q1 * q2).sum(-1).abs().clamp(max=1.0))


def pose_errors(cam_to_world_a: Tensor, cam_to_world_b: Tensor) -> tuple[float, float]:
    """(rotation error in radians, translation error = distance of camera centres) of two
    camera-to-world ``[4, 4]`` matrices (same axes convention for both)."""
    a, b = cam_to_world_a.double(), cam_to_world_b.double()
    rot = rotation_error(rotation_to_quaternion(a[:3, :3]), rotation_to_quaternion(b[:3, :3]))
    return float(rot), float((a[:3, 3] - b[:3, 3]).norm())
