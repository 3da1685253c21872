"""The differentiable Gaussian rasterizer: one functional entry point, :func:`render`.

Modelled on gsplat's ``rasterization()``; the semantics are those of 3DGS (Kerbl et al.):

* **Projection** (EWA splatting). Camera-space centre ``t = R x + T`` from the world-to-camera
  ``viewmat``; 3D covariance ``Sigma = R_q S S^T R_q^T`` with ``R_q`` from the normalised
  wxyz quaternion and ``S = diag(exp(log_scales))``; 2D covariance ``J W Sigma W^T J^T``
  with ``J`` the Jacobian of the perspective projection at ``t`` (``x/z`` and ``y/z`` clamped
  to 1.3 times the half field of view, as 3DGS does) plus a 0.3 px^2 low-pass on the
  diagonal. ``means2d = (fx x/z + cx, fy y/z + cy)`` in pixels: pixel ``(u, v)`` covers
  ``[u, u+1) x [v, v+1)`` and has its centre at ``(u + 0.5, v + 0.5)`` (``core.camera``).
* **Culling.** A Gaussian is dropped (``radii == 0``) when ``z <= NEAR_PLANE``, when its 2D
  covariance is degenerate, or when its ``radius = ceil(3 sqrt(lambda_max))`` box lies off
  the image.
* **Compositing.** ``alpha = min(0.99, sigmoid(opacity_logit) exp(-0.5 d^T Sigma2d^-1 d))``
  with ``d`` from the projected centre to the pixel centre; a Gaussian touches the pixels of
  its radius box where ``alpha >= 1/255``. Front to back by camera-space depth ``z``:
  ``T_i = prod_{j<i} (1 - alpha_j)``, and a pixel stops (that Gaussian and all behind it
  skipped) once ``T_i (1 - alpha_i)`` would drop below ``1e-4``.
  ``image = sum c_i alpha_i T_i + T_final * background``, ``alpha = 1 - T_final``,
  ``depth = sum z_i alpha_i T_i`` (not divided by ``alpha``; divide for the expected depth
  of the visible surface). Colours are ``cloud.rgb`` (SH degree 0, view independent).

Everything is differentiable with respect to the cloud's parameters and ``viewmat`` and
runs in the cloud's dtype (float32, or float64 for ``gradcheck``) on the cloud's device.

Backends: ``"torch"`` is the pure PyTorch implementation (CPU or CUDA); ``"gsplat"`` calls
``gsplat.rasterization`` (optional dependency, CUDA only); ``"auto"`` takes gsplat when it
is importable and the cloud is on CUDA, else torch.

Example::

    cam = Camera.look_at([0, 0, -4], [0, 0, 0], [0, -1, 0], math.radians(40), 128, 128)
    out = render(cloud, cam)            # out.image [3, 128, 128]
    loss = (out.image - target).abs().mean()
    loss.backward()                     # out.means2d.grad [N, 2] for densification
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from .camera import Camera
from .gaussians import GaussianCloud

NEAR_PLANE = 0.01  # camera-space z below which a Gaussian is culled
EPS2D = 0.3  # low-pass filter added to the 2D covariance's diagonal, px^2
ALPHA_MIN = 1.0 / 255.0  # pairs with a smaller alpha are skipped
ALPHA_MAX = 0.99  # alpha is clamped to this
T_MIN = 1e-4  # a pixel stops once its transmittance would fall below this
FOV_CLAMP = 1.3  # x/z, y/z clamped to this times the half field of view in the Jacobian

_LOG_T_MIN = math.log(T_MIN)
# Candidate (Gaussian, pixel) pairs processed at once; larger renders go in bands of rows.
_MAX_CANDIDATES = 1 << 23


@dataclass
class RenderOutput:
    """What :func:`render` returns (``H x W`` is the camera's image size)."""

    image: Tensor  # [3, H, W] composited colour over the background
    alpha: Tensor  # [1, H, W] accumulated opacity, 1 - T_final
    depth: Tensor  # [1, H, W] alpha-weighted camera-space z, sum_i z_i alpha_i T_i
    means2d: Tensor  # [N, 2] projected centres in pixels (.grad after backward when grads on)
    radii: Tensor  # [N] int, 3-sigma screen radius in pixels, 0 for culled Gaussians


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
        backend = "gsplat" if _gsplat_usable(device) else "torch"
    if backend == "torch":
        return _render_torch(cloud, camera, background, viewmat)
    if backend == "gsplat":
        if not _gsplat_usable(device):
            raise RuntimeError("backend='gsplat' needs the gsplat package and a CUDA cloud")
        return _render_gsplat(cloud, camera, background, viewmat)
    raise ValueError(f"unknown backend {backend!r}: expected 'auto', 'torch' or 'gsplat'")


# --- projection --------------------------------------------------------------------------
def _quat_to_rotmat(q: Tensor) -> Tensor:
    """Rotation matrices ``[N, 3, 3]`` of wxyz quaternions ``[N, 4]`` (normalised here)."""
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1).reshape(-1, 3, 3)


@dataclass
class _Projected:
    means2d: Tensor  # [N, 2] pixels
    conics: Tensor  # [N, 3] (A, B, C) of the inverse 2D covariance [[A, B], [B, C]]
    cov_diag: Tensor  # [N, 2] diagonal of the 2D covariance (detached)
    depths: Tensor  # [N] camera-space z
    radii: Tensor  # [N] int64, 0 when culled


def _project(cloud: GaussianCloud, camera: Camera, viewmat: Tensor) -> _Projected:
    rot_w, trans_w = viewmat[:3, :3], viewmat[:3, 3]
    p = cloud.means @ rot_w.T + trans_w  # [N, 3]
    x, y, z = p.unbind(-1)
    in_front = z > NEAR_PLANE
    zs = torch.where(in_front, z, torch.ones_like(z))  # safe for the culled ones
    inv_z = 1.0 / zs
    fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy
    u = fx * x * inv_z + cx
    v = fy * y * inv_z + cy

    # Jacobian of the projection with x/z, y/z clamped (3DGS: 1.3 x tan(fov/2)); the
    # limits follow gsplat's form, which equals 3DGS's for a centred principal point.
    lim_x = (FOV_CLAMP - 1) * 0.5 * camera.width / fx
    lim_y = (FOV_CLAMP - 1) * 0.5 * camera.height / fy
    tx = (x * inv_z).clamp(-(cx / fx) - lim_x, (camera.width - cx) / fx + lim_x)
    ty = (y * inv_z).clamp(-(cy / fy) - lim_y, (camera.height - cy) / fy + lim_y)
    zero = torch.zeros_like(zs)
    jac = torch.stack([fx * inv_z, zero, -fx * tx * inv_z,
                       zero, fy * inv_z, -fy * ty * inv_z], -1).reshape(-1, 2, 3)
    # J W R_q S: the 2D covariance is its Gram matrix.
    m = (jac @ rot_w) @ (_quat_to_rotmat(cloud.quats) * cloud.log_scales.exp()[:, None, :])
    r0, r1 = m[:, 0], m[:, 1]  # [N, 3]
    a = (r0 * r0).sum(-1) + EPS2D
    b = (r0 * r1).sum(-1)
    c = (r1 * r1).sum(-1) + EPS2D
    det = a * c - b * b
    ok = in_front & (det > 0)
    det_s = torch.where(ok, det, torch.ones_like(det))
    conics = torch.stack([c / det_s, -b / det_s, a / det_s], -1)

    with torch.no_grad():
        mid = 0.5 * (a + c)
        lam = mid + (mid * mid - det).clamp_min(0.1).sqrt()
        radii = torch.ceil(3.0 * lam.sqrt())
        ud, vd = u.detach(), v.detach()
        on_screen = ((ud + radii > 0) & (ud - radii < camera.width)
                     & (vd + radii > 0) & (vd - radii < camera.height))
        radii = torch.where(ok & on_screen, radii, torch.zeros_like(radii)).long()
    return _Projected(torch.stack([u, v], -1), conics,
                      torch.stack([a, c], -1).detach(), z, radii)


# --- pairs -------------------------------------------------------------------------------
def _boxes(proj: _Projected, opac: Tensor, order: Tensor, width: int, height: int):
    """Pixel boxes ``[x0, x1] x [y0, y1]`` (inclusive) of the Gaussians ``order`` that may
    reach ``alpha >= ALPHA_MIN``: the radius box cut to the alpha ellipse's extent."""
    m2d = proj.means2d.detach()[order]
    r = proj.radii[order].to(m2d.dtype)
    k = 2.0 * torch.log((opac[order] / ALPHA_MIN).clamp_min(1.0))  # d^T S^-1 d limit
    ext = (k[:, None] * proj.cov_diag[order]).sqrt() * 1.0001 + 1e-3  # [M, 2]
    ext = torch.minimum(ext, r[:, None])
    lo = torch.ceil(m2d - ext - 0.5)
    hi = torch.floor(m2d + ext - 0.5)
    lo = torch.maximum(lo, torch.zeros_like(lo)).long()
    hi[:, 0] = hi[:, 0].clamp(max=width - 1)
    hi[:, 1] = hi[:, 1].clamp(max=height - 1)
    return lo[:, 0], hi[:, 0].long(), lo[:, 1], hi[:, 1].long()


def _candidate_pairs(x0, x1, y0, y1, width):
    """All (Gaussian, pixel) pairs of the boxes, Gaussian-major: ``(gid [P], pix [P])``."""
    bw = (x1 - x0 + 1).clamp_min(0)
    bh = (y1 - y0 + 1).clamp_min(0)
    counts = bw * bh
    total = int(counts.sum())
    gid = torch.repeat_interleave(torch.arange(len(counts), device=counts.device), counts,
                                  output_size=total)
    start = torch.cumsum(counts, 0) - counts
    local = torch.arange(total, device=counts.device) - start[gid]
    bwg = bw[gid]
    px = x0[gid] + local % bwg
    py = y0[gid] + local // bwg
    return gid, py * width + px, px, py


# --- compositing -------------------------------------------------------------------------
# Per-Gaussian parameters the compositing reads, one row per visible Gaussian, depth-sorted:
# u, v, conic A, B, C, opacity, r, g, b, z.
_NPARAM = 10


def _pair_alpha(params: Tensor, gid: Tensor, px: Tensor, py: Tensor):
    """Per-pair ``(alpha, dx, dy, gauss, rows)`` (``alpha`` clamped to ``ALPHA_MAX``)."""
    rows = params[gid]  # [P, 10]
    dx = px.to(params.dtype) + 0.5 - rows[:, 0]
    dy = py.to(params.dtype) + 0.5 - rows[:, 1]
    power = -0.5 * (rows[:, 2] * dx * dx + rows[:, 4] * dy * dy) - rows[:, 3] * dx * dy
    gauss = torch.exp(power.clamp_max(0.0))
    alpha = (rows[:, 5] * gauss).clamp_max(ALPHA_MAX)
    return alpha, dx, dy, gauss, rows


def _segment_bounds(pix: Tensor, npix: int):
    """For pairs sorted by pixel: index of each pair's first and last pair of its pixel."""
    counts = torch.bincount(pix, minlength=npix)
    ends = torch.cumsum(counts, 0)
    return (ends - counts)[pix], ends[pix] - 1


def _transmittance(alpha: Tensor, first: Tensor):
    """``(T [P], keep [P])``: transmittance in front of each pair and whether the pair is
    composited (before its pixel's early stop); pairs sorted by pixel, then depth."""
    log1m = torch.log1p(-alpha.double())
    cs = torch.cumsum(log1m, 0)
    excl = cs - log1m
    excl = excl - excl[first]
    keep = (excl + log1m) >= _LOG_T_MIN
    return torch.exp(excl).to(alpha.dtype), keep


class _Composite(torch.autograd.Function):
    """Front-to-back compositing of depth-ordered (Gaussian, pixel) pairs with a hand-written
    backward. Input ``params [M, 10]`` (see ``_NPARAM``); output ``[npix, 5]``: the sums of
    ``w_i (r, g, b, 1, z)`` per pixel, ``w_i = alpha_i T_i``."""

    @staticmethod
    def forward(ctx, params, gid, px, py, pix, npix):
        alpha, dx, dy, gauss, rows = _pair_alpha(params, gid, px, py)
        first, last = _segment_bounds(pix, npix)
        trans, keep = _transmittance(alpha, first)
        w = alpha * trans * keep
        feats = torch.cat([rows[:, 6:9], torch.ones_like(w)[:, None], rows[:, 9:10]], 1)
        out = torch.zeros(npix, 5, dtype=params.dtype, device=params.device)
        out.index_add_(0, pix, feats * w[:, None])
        ctx.save_for_backward(params, gid, pix, first, last, alpha, dx, dy, gauss, trans,
                              keep, w, feats)
        ctx.npix = npix
        return out

    @staticmethod
    def backward(ctx, grad_out):
        (params, gid, pix, first, last, alpha, dx, dy, gauss, trans, keep, w,
         feats) = ctx.saved_tensors
        g = grad_out[pix]  # [P, 5]
        h = (g * feats).sum(1)
        # S_i = sum_{j > i, same pixel} h_j w_j, by a cumulative sum in float64.
        cs = torch.cumsum((h * w).double(), 0)
        suffix = (cs[last] - cs).to(h.dtype)
        grad_alpha = torch.where(keep, trans * h - suffix / (1 - alpha), torch.zeros_like(h))
        rows = params[gid]
        unclamped = rows[:, 5] * gauss < ALPHA_MAX
        grad_alpha = grad_alpha * unclamped
        grad_power = grad_alpha * alpha
        conic_a, conic_b, conic_c = rows[:, 2], rows[:, 3], rows[:, 4]
        gp = torch.stack([
            grad_power * (conic_a * dx + conic_b * dy),
            grad_power * (conic_b * dx + conic_c * dy),
            -0.5 * grad_power * dx * dx,
            -grad_power * dx * dy,
            -0.5 * grad_power * dy * dy,
            grad_alpha * gauss,
        ], 1)
        gf = g[:, [0, 1, 2, 4]] * w[:, None]
        grad_rows = torch.cat([gp, gf], 1)
        grad_params = torch.zeros_like(params).index_add_(0, gid, grad_rows)
        return grad_params, None, None, None, None, None


def _composite_nograd(params, gid, px, py, pix, npix):
    alpha, _, _, _, rows = _pair_alpha(params, gid, px, py)
    first, _ = _segment_bounds(pix, npix)
    trans, keep = _transmittance(alpha, first)
    w = alpha * trans * keep
    feats = torch.cat([rows[:, 6:9], torch.ones_like(w)[:, None], rows[:, 9:10]], 1)
    return torch.zeros(npix, 5, dtype=params.dtype, device=params.device).index_add_(
        0, pix, feats * w[:, None])


def _render_torch(cloud: GaussianCloud, camera: Camera, background: Tensor,
                  viewmat: Tensor) -> RenderOutput:
    width, height = camera.width, camera.height
    npix = width * height
    proj = _project(cloud, camera, viewmat)
    means2d = proj.means2d
    if means2d.requires_grad:
        means2d.retain_grad()
    opac = torch.sigmoid(cloud.opacity_logits)

    with torch.no_grad():
        visible = torch.nonzero(proj.radii > 0)[:, 0]
        visible = visible[opac.detach()[visible] >= ALPHA_MIN]
        order = visible[torch.argsort(proj.depths.detach()[visible], stable=True)]
        x0, x1, y0, y1 = _boxes(proj, opac.detach(), order, width, height)

    params = torch.cat([means2d[order], proj.conics[order], opac[order, None],
                        cloud.rgb[order], proj.depths[order, None]], 1)  # [M, 10]
    grad = torch.is_grad_enabled() and params.requires_grad

    out = torch.zeros(npix, 5, dtype=params.dtype, device=params.device)
    for band_lo, band_hi in _bands(x0, x1, y0, y1, height):
        with torch.no_grad():
            by0, by1 = y0.clamp_min(band_lo), y1.clamp_max(band_hi - 1)
            gid, pix, px, py = _candidate_pairs(x0, x1, by0, by1, width)
            alpha = _pair_alpha(params.detach(), gid, px, py)[0]
            sel = torch.nonzero(alpha >= ALPHA_MIN)[:, 0]
            # Stable sort by pixel keeps the depth order within each pixel.
            pix_sorted, perm = torch.sort(pix[sel], stable=True)
            sel = sel[perm]
            gid, px, py = gid[sel], px[sel], py[sel]
        if grad:
            out = out + _Composite.apply(params, gid, px, py, pix_sorted, npix)
        else:
            out = out + _composite_nograd(params, gid, px, py, pix_sorted, npix)

    out = out.T.reshape(5, height, width)
    acc = out[3:4]
    image = out[:3] + (1 - acc) * background[:, None, None]
    return RenderOutput(image, acc, out[4:5], means2d, proj.radii)


def _bands(x0, x1, y0, y1, height):
    """Row bands ``[lo, hi)`` with at most about ``_MAX_CANDIDATES`` candidate pairs each."""
    with torch.no_grad():
        bw = (x1 - x0 + 1).clamp_min(0)
        bh = (y1 - y0 + 1).clamp_min(0)
        total = int((bw * bh).sum())
        if total <= _MAX_CANDIDATES:
            return [(0, height)]
        # candidates per row, from a difference array over the rows each box covers
        per_row = torch.zeros(height + 1, dtype=torch.long, device=bw.device)
        live = bh > 0
        per_row.index_add_(0, y0[live], bw[live])
        per_row.index_add_(0, y1[live] + 1, -bw[live])
        per_row = torch.cumsum(per_row, 0)[:height].tolist()
    bands, lo, acc = [], 0, 0
    for row, n in enumerate(per_row):
        if acc and acc + n > _MAX_CANDIDATES:
            bands.append((lo, row))
            lo, acc = row, 0
        acc += n
    bands.append((lo, height))
    return bands


# --- gsplat backend ----------------------------------------------------------------------
def _gsplat_usable(device: torch.device) -> bool:
    if device.type != "cuda":
        return False
    try:
        import gsplat  # noqa: F401
    except ImportError:
        return False
    return True


def _render_gsplat(cloud: GaussianCloud, camera: Camera, background: Tensor,
                   viewmat: Tensor) -> RenderOutput:
    from gsplat import rasterization

    K = torch.tensor([[camera.fx, 0.0, camera.cx], [0.0, camera.fy, camera.cy],
                      [0.0, 0.0, 1.0]], dtype=viewmat.dtype, device=viewmat.device)
    colors, alphas, meta = rasterization(
        cloud.means, cloud.quats, cloud.log_scales.exp(), torch.sigmoid(cloud.opacity_logits),
        cloud.rgb, viewmat[None], K[None], camera.width, camera.height,
        near_plane=NEAR_PLANE, eps2d=EPS2D, packed=False, backgrounds=background[None],
        render_mode="RGB+D")
    means2d = meta["means2d"][0]  # [N, 2], a view of gsplat's [1, N, 2]
    if means2d.requires_grad:  # hand gsplat's gradient of its [1, N, 2] to the view
        meta["means2d"].register_hook(lambda g: setattr(means2d, "grad", g[0]))
    radii = meta["radii"][0]  # [N] (older gsplat) or [N, 2] (per axis, newer)
    if radii.dim() == 2:
        radii = radii.max(-1).values
    colors = colors[0].permute(2, 0, 1)  # [4, H, W]
    return RenderOutput(colors[:3], alphas[0].permute(2, 0, 1), colors[3:4],
                        means2d, radii.long())
