"""The differentiable Gaussian rasterizer: one functional entry point, :func:`render`.

Modelled on gsplat's ``rasterization()``; the semantics are those of 3DGS (Kerbl et al.):

* **Projection** (EWA splatting). Camera-space centre ``t = R x + T`` from the world-to-camera
  ``viewmat``; 3D covariance ``Sigma = R_q S S^T R_q^T`` with ``R_q`` from the normalised
  wxyz quaternion and ``S = diag(exp(log_scales))``; 2D covariance ``J W Sigma W^T J^T``
  with ``J`` the Jacobian of the perspective projection at ``t`` (``x/z`` and ``y/z`` clamped
  to 1.3 times the half field of view, as 3DGS does) plus the cloud's low-pass
  ``cloud.low_pass`` (px^2, 0.3 in 3DGS) on the diagonal.
  ``means2d = (fx x/z + cx, fy y/z + cy)`` in pixels: pixel ``(u, v)`` covers
  ``[u, u+1) x [v, v+1)`` and has its centre at ``(u + 0.5, v + 0.5)`` (``core.geometry.camera``).
* **Culling.** A Gaussian is dropped (``radii == 0``) when ``z <= NEAR_PLANE``, when its 2D
  covariance is degenerate, or when its ``radius = ceil(3 sqrt(lambda_max))`` box lies off
  the image (``lambda_max = mid + sqrt(max(0.1, mid^2 - det))`` as in 3DGS). ``means2d``
  of a culled Gaussian is finite but meaningless.
* **Compositing.** ``alpha = min(0.99, sigmoid(opacity_logit) exp(-0.5 d^T Sigma2d^-1 d))``
  with ``d`` from the projected centre to the pixel centre; a Gaussian is composited into
  every pixel where ``alpha >= 1/255`` (the radius only culls, and is reported for
  densification). Front to back by camera-space depth ``z``:
  ``T_i = prod_{j<i} (1 - alpha_j)``, and a pixel stops (that Gaussian and all behind it
  skipped) once ``T_i (1 - alpha_i)`` would drop below ``1e-4``.
  ``image = sum c_i alpha_i T_i + T_final * background``, ``alpha = 1 - T_final``,
  ``depth = sum z_i alpha_i T_i`` (not divided by ``alpha``; divide for the expected depth
  of the visible surface). Colours are ``cloud.rgb`` (SH degree 0, view independent).

Everything is differentiable with respect to the cloud's parameters and ``viewmat`` and
runs in the cloud's dtype (float32, or float64 for ``gradcheck``) on the cloud's device.

Backends: ``"torch"`` is the pure PyTorch implementation (CPU or CUDA); ``"gsplat"`` calls
``gsplat.rasterization`` (optional dependency, float32 on CUDA only; its footprint follows its
16 px tiles, so it differs slightly); ``"auto"`` takes gsplat when it is importable and the
cloud is float32 on CUDA, else torch.

The torch backend (see "tiles" below) lists (4x4 tile, Gaussian) instances, sorts only that
list, and composites dense blocks with hand-written backward passes for the projection and
the compositing; renders without gradients take the same forward without saving anything.
On a 2-core CPU it renders 128 px / 10k Gaussians forward + backward in about 20 ms of CPU
time and 400 px / 30k forward in about 50 ms (``splatpose bench raster``). When other
processes compete for the cores, OpenMP's default spin-waiting makes every multi-threaded
torch operation stall (10-50x slower); run such processes with ``OMP_WAIT_POLICY=PASSIVE``
(set before torch is imported) or one thread.

Example::

    cam = Camera.look_at([0, 0, -4], [0, 0, 0], [0, -1, 0], math.radians(40), 128, 128)
    out = render(cloud, cam)            # out.image [3, 128, 128]
    loss = (out.image - target).abs().mean()
    loss.backward()                     # out.means2d.grad [N, 2] for densification
"""

from __future__ import annotations

import torch
from torch import Tensor

from ...geometry.camera import Camera
from ..cloud import GaussianCloud
from .composite import render_torch
from .gsplat_backend import gsplat_usable, render_gsplat
from .spec import RenderOutput


def render(
    cloud: GaussianCloud,
    camera: Camera,
    background: Tensor | None = None,  # [3], default white
    *,
    viewmat: Tensor | None = None,  # [4, 4] world-to-camera, overrides camera.world_to_cam
    backend: str = "auto",  # "auto" | "torch" | "gsplat"
) -> RenderOutput:
    """Render ``cloud`` seen by ``camera`` (intrinsics and, unless ``viewmat`` is given, the
    pose) over ``background``.

    ``viewmat`` is the world-to-camera matrix (OpenCV axes) to use instead of
    ``camera.world_to_cam``; it may require grad (pose optimisation passes
    ``w2c @ se3_exp(xi)``, which renders the same as ``cloud.transform(se3_exp(xi))``).
    See the module docstring for the conventions and semantics.
    """
    device, dtype = cloud.means.device, cloud.means.dtype
    if viewmat is None:
        viewmat = camera.world_to_cam
    viewmat = viewmat.to(device=device, dtype=dtype)
    if tuple(viewmat.shape) != (4, 4):
        raise ValueError(f"viewmat must be [4, 4], got {tuple(viewmat.shape)}")
    if background is None:
        background = torch.ones(3, device=device, dtype=dtype)
    background = torch.as_tensor(background).to(device=device, dtype=dtype).reshape(3)

    if backend == "auto":
        backend = "gsplat" if gsplat_usable(device, dtype) else "torch"
    if backend == "torch":
        return render_torch(cloud, camera, background, viewmat)
    if backend == "gsplat":
        if not gsplat_usable(device, dtype):
            raise RuntimeError("backend='gsplat' needs the gsplat package and a float32 cloud "
                               "on CUDA")
        return render_gsplat(cloud, camera, background, viewmat)
    raise ValueError(f"unknown backend {backend!r}: expected 'auto', 'torch' or 'gsplat'")


