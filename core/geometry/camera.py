"""Pinhole cameras.

Conventions, used everywhere in ``core``:

* extrinsics are a **world-to-camera** 4x4 matrix in **OpenCV axes** (x right, y down,
  z forward, looking along +z);
* pixel ``(u, v)`` has its centre at ``(u + 0.5, v + 0.5)``: ``cx = width / 2`` puts the
  principal point in the middle of the image;
* NeRF/Blender files store camera-to-world matrices in OpenGL axes (x right, y up,
  z backwards); they are converted once, here, by :meth:`Camera.from_nerf`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
from torch import Tensor

# Flips the y and z axes: OpenGL camera axes <-> OpenCV camera axes (its own inverse).
GL_TO_CV = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=torch.float64))


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera: intrinsics in pixels and a world-to-camera matrix (OpenCV axes).

    ``world_to_cam`` is a ``[4, 4]`` tensor; ``x_cam = world_to_cam @ [x_world, 1]``.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    world_to_cam: Tensor  # [4, 4]

    def __post_init__(self) -> None:
        if tuple(self.world_to_cam.shape) != (4, 4):
            raise ValueError(f"world_to_cam must be [4, 4], got {tuple(self.world_to_cam.shape)}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")

    # --- construction -------------------------------------------------------------------
    @staticmethod
    def from_nerf(
        cam_to_world_gl: Tensor | list, camera_angle_x: float, width: int, height: int
    ) -> Camera:
        """From a NeRF/Blender ``transform_matrix`` (camera-to-world, OpenGL axes) and
        ``camera_angle_x`` (horizontal field of view in radians)."""
        fx = 0.5 * width / math.tan(0.5 * float(camera_angle_x))
        return Camera.from_gl(cam_to_world_gl, fx, fx, width / 2.0, height / 2.0, width, height)

    @staticmethod
    def from_gl(cam_to_world_gl: Tensor | list, fx: float, fy: float, cx: float, cy: float,
                width: int, height: int) -> Camera:
        """From a camera-to-world matrix in OpenGL axes (NeRF, nerfstudio) and intrinsics."""
        c2w = torch.as_tensor(cam_to_world_gl, dtype=torch.float64)
        if tuple(c2w.shape) != (4, 4):
            raise ValueError(f"transform_matrix must be 4x4, got {tuple(c2w.shape)}")
        w2c = torch.linalg.inv(c2w @ GL_TO_CV)
        return Camera(float(fx), float(fy), float(cx), float(cy), int(width), int(height),
                      w2c.to(torch.float32))

    @staticmethod
    def look_at(eye, target, up, fov_x: float, width: int, height: int) -> Camera:
        """A camera at ``eye`` looking at ``target``; ``up`` is the world's up direction."""
        eye, target, up = (torch.as_tensor(a, dtype=torch.float64) for a in (eye, target, up))
        z = target - eye
        z = z / z.norm()
        x = torch.linalg.cross(z, up)
        if x.norm() < 1e-9:  # looking straight along up: pick any perpendicular
            x = torch.linalg.cross(z, torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
        x = x / x.norm()
        y = torch.linalg.cross(z, x)  # y down in the image
        c2w = torch.eye(4, dtype=torch.float64)
        c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = x, y, z, eye
        fx = 0.5 * width / math.tan(0.5 * fov_x)
        return Camera(fx, fx, width / 2.0, height / 2.0, int(width), int(height),
                      torch.linalg.inv(c2w).to(torch.float32))

    # --- derived ------------------------------------------------------------------------
    @property
    def K(self) -> Tensor:
        """Intrinsic matrix ``[3, 3]`` (float32, on the extrinsics' device)."""
        return torch.tensor(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]],
            dtype=torch.float32, device=self.world_to_cam.device)

    @property
    def cam_to_world(self) -> Tensor:
        """Camera-to-world ``[4, 4]`` in OpenCV axes."""
        return torch.linalg.inv(self.world_to_cam.double()).to(self.world_to_cam.dtype)

    @property
    def center(self) -> Tensor:
        """Camera centre in world coordinates ``[3]``."""
        return self.cam_to_world[:3, 3]

    @property
    def fov_x(self) -> float:
        return 2.0 * math.atan(0.5 * self.width / self.fx)

    def to_nerf(self) -> Tensor:
        """Camera-to-world ``[4, 4]`` in OpenGL axes, as NeRF/Blender files store it."""
        return (self.cam_to_world.double() @ GL_TO_CV).to(torch.float32)

    def project(self, points: Tensor, world_to_cam: Tensor | None = None) -> Tensor:
        """Pixel coordinates ``[N, 2]`` (x right, y down, OpenCV) of world ``points [N, 3]``
        through this camera's intrinsics, at ``world_to_cam`` (default its own); float64.
        Points at or behind the camera plane come back as ``nan``."""
        w2c = (self.world_to_cam if world_to_cam is None else world_to_cam).double()
        pc = points.double() @ w2c[:3, :3].T + w2c[:3, 3]
        z = torch.where(pc[:, 2] > 0, pc[:, 2], torch.full_like(pc[:, 2], float("nan")))
        return torch.stack([self.fx * pc[:, 0] / z + self.cx, self.fy * pc[:, 1] / z + self.cy], 1)

    # --- changes ------------------------------------------------------------------------
    def scaled(self, width: int, height: int | None = None) -> Camera:
        """The same camera for an image resized to ``width x height`` (aspect kept when
        ``height`` is omitted)."""
        if height is None:
            height = max(1, round(self.height * width / self.width))
        sx, sy = width / self.width, height / self.height
        return replace(self, fx=self.fx * sx, fy=self.fy * sy, cx=self.cx * sx,
                       cy=self.cy * sy, width=int(width), height=int(height))

    def with_pose(self, world_to_cam: Tensor) -> Camera:
        return replace(self, world_to_cam=world_to_cam)

    def to(self, device: torch.device | str) -> Camera:
        return replace(self, world_to_cam=self.world_to_cam.to(device))

    # --- serialisation ------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
                "width": self.width, "height": self.height,
                "world_to_cam": self.world_to_cam.detach().cpu().double().tolist()}

    @staticmethod
    def from_dict(d: dict) -> Camera:
        return Camera(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]),
                      int(d["width"]), int(d["height"]),
                      torch.tensor(d["world_to_cam"], dtype=torch.float32))
