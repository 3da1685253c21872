"""The Gaussian cloud: parameters, a rigid transform of the whole cloud, and the standard
3DGS ``.ply`` layout.

Parameters are stored as 3DGS stores them (unconstrained, so that an optimiser can work
on them directly):

* ``means``          ``[N, 3]`` world coordinates;
* ``log_scales``     ``[N, 3]`` log of the standard deviations along the Gaussian's axes;
* ``quats``          ``[N, 4]`` rotation, wxyz, not necessarily normalised;
* ``opacity_logits`` ``[N]``    logit of the opacity;
* ``colors``         ``[N, 3]`` SH degree-0 coefficients (``f_dc``); ``rgb = 0.5 + C0 * f_dc``.

and one setting of how the cloud is rendered, fixed when it is trained: ``low_pass``, the
variance (px^2) added to each projected 2D covariance's diagonal. 3DGS uses 0.3;
``TrainConfig.low_pass`` says why the cpu preset uses less. It travels in the ``.ply``
header as the comment ``low_pass <value>``; a file without it gets 3DGS's 0.3.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from plyfile import PlyData, PlyElement
from torch import Tensor

from ..geometry.se3 import quaternion_multiply, rotation_to_quaternion

DEFAULT_LOW_PASS = 0.3  # px^2, 3DGS's screen-space low-pass
TENSOR_FIELDS = ("means", "log_scales", "quats", "opacity_logits", "colors")
SH_C0 = 0.28209479177387814  # the degree-0 real spherical harmonic, 1 / (2 sqrt(pi))


def rgb_to_sh(rgb: Tensor) -> Tensor:
    return (rgb - 0.5) / SH_C0


def sh_to_rgb(sh: Tensor) -> Tensor:
    return sh * SH_C0 + 0.5


@dataclass
class GaussianCloud:
    """A cloud of N anisotropic 3D Gaussians (see the module docstring for the fields)."""

    means: Tensor  # [N, 3]
    log_scales: Tensor  # [N, 3]
    quats: Tensor  # [N, 4] wxyz
    opacity_logits: Tensor  # [N]
    colors: Tensor  # [N, 3] SH degree 0
    low_pass: float = DEFAULT_LOW_PASS  # px^2 added to the 2D covariance's diagonal

    def __post_init__(self) -> None:
        if not (math.isfinite(self.low_pass) and self.low_pass >= 0):
            raise ValueError(f"GaussianCloud.low_pass must be >= 0, got {self.low_pass}")
        n = self.means.shape[0]
        expected = {"means": (n, 3), "log_scales": (n, 3), "quats": (n, 4),
                    "opacity_logits": (n,), "colors": (n, 3)}
        for name, shape in expected.items():
            got = tuple(getattr(self, name).shape)
            if got != shape:
                raise ValueError(f"GaussianCloud.{name} must be {list(shape)}, got {list(got)}")

    def __len__(self) -> int:
        return self.means.shape[0]

    # --- activated values ---------------------------------------------------------------
    @property
    def scales(self) -> Tensor:
        return self.log_scales.exp()

    @property
    def opacities(self) -> Tensor:
        return torch.sigmoid(self.opacity_logits)

    @property
    def rgb(self) -> Tensor:
        """Colour in [0, 1]-ish (clamped at 0 as 3DGS does) ``[N, 3]``."""
        return sh_to_rgb(self.colors).clamp_min(0.0)

    # --- plumbing -----------------------------------------------------------------------
    def tensors(self) -> dict[str, Tensor]:
        """The parameters by field name (``low_pass`` is a setting, not among them)."""
        return {name: getattr(self, name) for name in TENSOR_FIELDS}

    def map(self, fn) -> GaussianCloud:
        return GaussianCloud(**{k: fn(v) for k, v in self.tensors().items()},
                             low_pass=self.low_pass)

    def to(self, device: torch.device | str) -> GaussianCloud:
        return self.map(lambda t: t.to(device))

    def detach(self) -> GaussianCloud:
        return self.map(lambda t: t.detach())

    def clone(self) -> GaussianCloud:
        return self.map(lambda t: t.clone())

    def subset(self, index: Tensor) -> GaussianCloud:
        """The Gaussians selected by a boolean mask or an index tensor."""
        return self.map(lambda t: t[index])

    @property
    def device(self) -> torch.device:
        return self.means.device

    @staticmethod
    def from_points(points: Tensor, rgb: Tensor, scale: Tensor | float,
                    opacity: float = 0.1) -> GaussianCloud:
        """Isotropic Gaussians at ``points [N, 3]`` with colours ``rgb [N, 3]`` in [0, 1]
        and standard deviation ``scale`` (``[N]`` or a number)."""
        n = points.shape[0]
        scale = torch.as_tensor(scale, dtype=points.dtype, device=points.device).expand(n)
        quats = torch.zeros(n, 4, dtype=points.dtype, device=points.device)
        quats[:, 0] = 1
        logit = torch.logit(torch.tensor(opacity, dtype=points.dtype))
        return GaussianCloud(points.clone(), scale.log()[:, None].repeat(1, 3).clone(), quats,
                             torch.full((n,), float(logit), dtype=points.dtype,
                                        device=points.device),
                             rgb_to_sh(rgb))

    # --- geometry -----------------------------------------------------------------------
    def transform(self, transform: Tensor) -> GaussianCloud:
        """The cloud moved by the rigid transform ``transform [4, 4]``: means and each
        Gaussian's rotation (differentiable w.r.t. the transform and the parameters).

        Rendering ``cloud.transform(T)`` with a camera ``w2c`` equals rendering ``cloud``
        with the view matrix ``w2c @ T``; the rasterizer's ``viewmat`` argument is the cheap
        way to optimise a pose, this method is for moving the cloud itself."""
        rot, t = transform[:3, :3], transform[:3, 3]
        q = rotation_to_quaternion(rot).to(self.quats.dtype)
        return GaussianCloud(self.means @ rot.T + t, self.log_scales,
                             quaternion_multiply(q.expand_as(self.quats), self.quats),
                             self.opacity_logits, self.colors, self.low_pass)

    # --- 3DGS .ply ----------------------------------------------------------------------
    def save_ply(self, path: str | Path) -> None:
        """Write the standard 3DGS layout (binary little endian), SH degree 0."""
        names = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity"]
                 + [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)])
        c = self.detach().to("cpu")
        n = len(c)
        columns = torch.cat([c.means, torch.zeros(n, 3), c.colors, c.opacity_logits[:, None],
                             c.log_scales, c.quats], 1).numpy().astype(np.float32)
        data = np.empty(n, dtype=[(name, "f4") for name in names])
        for i, name in enumerate(names):
            data[name] = columns[:, i]
        PlyData([PlyElement.describe(data, "vertex")], text=False,
                comments=[f"low_pass {self.low_pass!r}"]).write(str(path))

    @staticmethod
    def load_ply(path: str | Path) -> GaussianCloud:
        """Read a 3DGS ``.ply`` (higher SH bands, if any, are ignored)."""
        try:
            ply = PlyData.read(str(path))
            vertex = ply["vertex"]
            low_pass = DEFAULT_LOW_PASS
            for comment in ply.comments:
                key, _, value = comment.partition(" ")
                if key == "low_pass":
                    low_pass = float(value)
        except (OSError, ValueError, KeyError) as exc:
            raise ValueError(f"{path}: not a readable Gaussian-splat .ply ({exc})") from exc
        names = set(vertex.data.dtype.names or ())

        def cols(*keys: str) -> Tensor:
            missing = [k for k in keys if k not in names]
            if missing:
                raise ValueError(f"{path}: .ply lacks the properties {missing}")
            return torch.from_numpy(np.stack([np.asarray(vertex[k], np.float32) for k in keys], 1))

        return GaussianCloud(cols("x", "y", "z"), cols("scale_0", "scale_1", "scale_2"),
                             cols("rot_0", "rot_1", "rot_2", "rot_3"), cols("opacity")[:, 0],
                             cols("f_dc_0", "f_dc_1", "f_dc_2"), low_pass)
