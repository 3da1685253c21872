"""Stage 1: EWA projection of every Gaussian to the image, with a hand-written backward."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch
from torch import Tensor

from ...geometry.camera import Camera
from ..cloud import GaussianCloud
from .spec import FOV_CLAMP, NEAR_PLANE


# Written on rows [k, N] (one contiguous row per component): per-Gaussian 2x3 and 3x3
# products on [N, ...] layouts go through strided or batched kernels that are several times
# slower on CPU than whole-row elementwise operations.
@functools.lru_cache(maxsize=8)
def _quat_forms(dtype, device) -> Tensor:
    """``D [9, 16]``: row ``3 i + j`` holds the symmetric 4x4 ``D_ij`` with
    ``R_ij = q^T D_ij q`` for a unit wxyz quaternion ``q`` (rotation matrix ``R``)."""
    d = torch.zeros(9, 4, 4, dtype=torch.float64)
    w, x, y, z = range(4)
    for ij, diag in ((0, (1, 1, -1, -1)), (4, (1, -1, 1, -1)), (8, (1, -1, -1, 1))):
        for k, c in enumerate(diag):  # w^2 + x^2 - y^2 - z^2, ...
            d[ij, k, k] = c
    for ij, a, b, c in ((1, x, y, 1), (1, w, z, -1), (2, x, z, 1), (2, w, y, 1),
                        (3, x, y, 1), (3, w, z, 1), (5, y, z, 1), (5, w, x, -1),
                        (6, x, z, 1), (6, w, y, -1), (7, y, z, 1), (7, w, x, 1)):
        d[ij, a, b] = d[ij, b, a] = c  # the term 2 c q_a q_b
    return d.reshape(9, 16).to(dtype=dtype, device=device)


@dataclass
class Projected:
    means2d: Tensor  # [N, 2] pixels
    conics: Tensor  # [N, 3] (A, B, C) of the inverse 2D covariance [[A, B], [B, C]]
    cov_diag: Tensor  # [N, 2] diagonal of the 2D covariance (no grad)
    depths: Tensor  # [N] camera-space z
    radii: Tensor  # [N] int64, 0 when culled


def project(cloud: GaussianCloud, camera: Camera, viewmat: Tensor) -> Projected:
    """EWA projection of every Gaussian (see the module docstring), differentiable with
    respect to the means, log-scales, quaternions and ``viewmat``."""
    intr = (float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy),
            int(camera.width), int(camera.height))
    means2d, conics_t, depths, cov_t, radii = ProjectFn.apply(
        cloud.means, cloud.log_scales, cloud.quats, viewmat, intr, float(cloud.low_pass))
    return Projected(means2d, conics_t.T, cov_t.T, depths, radii)


@torch.no_grad()
def screen_covariances(cloud: GaussianCloud, camera: Camera, viewmat: Tensor,
                       low_pass: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Each Gaussian's 2D covariance ``[[a, b], [b, c]]`` in pixels^2 with ``low_pass``
    added to its diagonal, in float64 (a flat Gaussian's determinant cancels in float32):
    ``(a, b, c, ok)``, all ``[N]``, ``ok`` False where the projection culls it (behind the
    near plane). No gradient."""
    intr = (float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy),
            int(camera.width), int(camera.height))
    d = torch.float64
    _, conics, _, diag, _, _ = _project_forward(
        cloud.means.to(d), cloud.log_scales.to(d), cloud.quats.to(d), viewmat.to(d), intr,
        float(low_pass))
    qa, qb = conics[0], conics[1]
    ok = qa > 0  # the projection zeroes the conic of a culled Gaussian; c / det otherwise
    a, c = diag[0], diag[1]
    b = torch.where(ok, -qb * c / torch.where(ok, qa, torch.ones_like(qa)), torch.zeros_like(qa))
    return a, b, c, ok


def _fov_limits(intr):
    """Bounds of x/z and y/z in the Jacobian: 1.3 x the half field of view, in gsplat's
    form (equal to 3DGS's for a centred principal point)."""
    fx, fy, cx, cy, width, height = intr
    lim_x = (FOV_CLAMP - 1) * 0.5 * width / fx
    lim_y = (FOV_CLAMP - 1) * 0.5 * height / fy
    return (-(cx / fx) - lim_x, (width - cx) / fx + lim_x,
            -(cy / fy) - lim_y, (height - cy) / fy + lim_y)


def _project_forward(means, log_scales, quats, viewmat, intr, low_pass: float):
    fx, fy, cx, cy, width, height = intr
    lo_x, hi_x, lo_y, hi_y = _fov_limits(intr)
    rot_w = viewmat[:3, :3]
    means_t = means.T.contiguous()  # [3, N]
    pc = torch.addmm(viewmat[:3, 3:4], rot_w, means_t)  # camera space [3, N]
    x, y, z = pc[0], pc[1], pc[2]
    in_front = z > NEAR_PLANE
    iz = torch.where(in_front, z, torch.ones_like(z)).reciprocal_()  # safe when culled
    xz, yz = x * iz, y * iz
    u, v = xz * fx + cx, yz * fy + cy
    tx, ty = xz.clamp(lo_x, hi_x), yz.clamp(lo_y, hi_y)
    fz, gz = iz * fx, iz * fy
    # J W (J: Jacobian of the projection, W: view rotation) as [2, 3, N]
    jw = torch.stack([rot_w[0, :, None] * fz - rot_w[2, :, None] * (fz * tx),
                      rot_w[1, :, None] * gz - rot_w[2, :, None] * (gz * ty)])
    q = quats.T.contiguous()  # [4, N]
    qn = (q * q).sum(0).sqrt_()
    qh = q / qn
    rq = (_quat_forms(q.dtype, q.device) @ (qh[:, None] * qh[None]).reshape(16, -1))
    rq = rq.view(3, 3, -1)
    scales = log_scales.T.exp()  # [3, N]
    rs = rq * scales[None]  # R_q S
    # T = J W R_q S [2, 3, N]; its Gram matrix plus the low-pass is the 2D covariance
    t = (jw[:, :, None] * rs[None]).sum(1)
    cov = (t[:, None] * t[None]).sum(2)  # [2, 2, N]
    a, b, c = cov[0, 0] + low_pass, cov[0, 1], cov[1, 1] + low_pass
    det = a * c - b * b
    ok = in_front & (det > 0)
    inv_det = torch.where(ok, torch.where(ok, det, torch.ones_like(det)).reciprocal(),
                          torch.zeros_like(det))  # conic 0 (and no gradient) when culled
    conics = torch.stack([c * inv_det, -b * inv_det, a * inv_det])  # [3, N]
    mid = 0.5 * (a + c)
    lam = mid + (mid * mid - det).clamp_min_(0.1).sqrt_()
    radii = torch.ceil(3.0 * lam.sqrt())
    on_screen = (u + radii > 0) & (u - radii < width) & (v + radii > 0) & (v - radii < height)
    radii = torch.where(ok & on_screen, radii, torch.zeros_like(radii)).long()
    means2d = torch.stack([u, v], -1)
    saved = (means_t, viewmat, x, y, iz, xz, yz, tx, ty, in_front, ok, jw, scales, qn, qh,
             rq, rs, t, conics)
    return means2d, conics, z, torch.stack([a, c]), radii, saved


class ProjectFn(torch.autograd.Function):
    """The projection with a hand-written backward (autograd over its many small
    operations costs more than the compositing on small images). Outputs ``means2d
    [N, 2]``, conics ``[3, N]``, depths ``[N]``, the 2D covariance's diagonal ``[2, N]`` and
    the radii ``[N]`` (the last two without gradient)."""

    @staticmethod
    def forward(ctx, means, log_scales, quats, viewmat, intr, low_pass):
        means2d, conics, z, cov_diag, radii, saved = _project_forward(
            means, log_scales, quats, viewmat, intr, low_pass)
        ctx.intr = intr
        ctx.save_for_backward(*saved)
        ctx.mark_non_differentiable(cov_diag, radii)
        return means2d, conics, z, cov_diag, radii

    @staticmethod
    def backward(ctx, g_m2d, g_con, g_z, _g_cov, _g_radii):
        fx, fy, cx, cy, width, height = ctx.intr
        (means_t, viewmat, x, y, iz, xz, yz, tx, ty, in_front, ok, jw, scales, qn, qh,
         rq, rs, t, conics) = ctx.saved_tensors
        rot_w = viewmat[:3, :3]
        dtype = x.dtype
        # conic = cov^-1: d cov = -Q dQ Q (B appears once in the conic, b twice in cov)
        gA, gB, gC = g_con
        qa, qb, qc = conics
        gq01 = 0.5 * gB
        m00 = qa * gA + qb * gq01
        m01 = qa * gq01 + qb * gC
        m10 = qb * gA + qc * gq01
        m11 = qb * gq01 + qc * gC
        g_b = -2.0 * (m00 * qb + m01 * qc)
        # d cov / d T for cov = T T^T: g_T = (G + G^T) T, G = [[g_a, g_b / 2], [., g_c]]
        g2 = torch.stack([-2.0 * (m00 * qa + m01 * qb), g_b,
                          g_b, -2.0 * (m10 * qb + m11 * qc)]).view(2, 2, -1)
        g_t = (g2[:, :, None] * t[None]).sum(1)  # [2, 3, N]
        # T = JW RS
        g_jw = (g_t[:, None] * rs[None]).sum(2)  # [2, 3, N]
        g_rs = (jw[:, :, None] * g_t[:, None]).sum(0)  # [3, 3, N]
        g_log_scales = g_quats = None  # not needed when only the pose is optimised
        if ctx.needs_input_grad[1]:
            g_log_scales = ((g_rs * rq).sum(0) * scales).T
        if ctx.needs_input_grad[2]:
            # R_ij = qh^T D_ij qh: d/dqh = 2 (sum_ij g_ij D_ij) qh, then the sphere's tangent
            g_rq = (g_rs * scales[None]).reshape(9, -1)
            m = (_quat_forms(dtype, x.device).T @ g_rq).view(4, 4, -1)
            g_qh = 2.0 * (m * qh[None]).sum(1)
            g_quats = ((g_qh - qh * (qh * g_qh).sum(0)) / qn).T
        # JW rows: fz W0 - fz tx W2 and gz W1 - gz ty W2
        a0 = rot_w @ g_jw[0]  # rows: W0 . g, W1 . g, W2 . g   [3, N]
        a1 = rot_w @ g_jw[1]
        fz, gz = iz * fx, iz * fy
        g_iz = fx * (a0[0] - tx * a0[2]) + fy * (a1[1] - ty * a1[2])
        g_xz = -fz * a0[2] * (xz == tx).to(dtype)  # through tx = clamp(x / z)
        g_yz = -gz * a1[2] * (yz == ty).to(dtype)
        # u = fx x/z + cx, v = fy y/z + cy
        gu, gv = g_m2d.T
        hx = fx * gu + g_xz
        hy = fy * gv + g_yz
        g_iz = g_iz + hx * x + hy * y
        g_pc = torch.stack([hx * iz, hy * iz, g_z - g_iz * iz * iz * in_front.to(dtype)])
        g_means = (rot_w.T @ g_pc).T
        g_view = None
        if ctx.needs_input_grad[3]:
            g_rot = g_pc @ means_t.T  # from pc = W m + t
            # from JW = J W: J's rows are (fz, 0, -fz tx) and (0, gz, -gz ty)
            ftx, gty = fz * tx, gz * ty
            g_rot = g_rot + torch.stack([g_jw[0] @ fz, g_jw[1] @ gz,
                                         -(g_jw[0] @ ftx) - g_jw[1] @ gty])
            g_view = torch.zeros_like(viewmat)
            g_view[:3, :3] = g_rot
            g_view[:3, 3] = g_pc.sum(1)
        return g_means, g_log_scales, g_quats, g_view, None, None


