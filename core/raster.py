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
``gsplat.rasterization`` (optional dependency, CUDA only); ``"auto"`` takes gsplat when it
is importable and the cloud is on CUDA, else torch.

Example::

    cam = Camera.look_at([0, 0, -4], [0, 0, 0], [0, -1, 0], math.radians(40), 128, 128)
    out = render(cloud, cam)            # out.image [3, 128, 128]
    loss = (out.image - target).abs().mean()
    loss.backward()                     # out.means2d.grad [N, 2] for densification
"""

from __future__ import annotations

import functools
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
    """Rotation matrices ``[N, 3, 3]`` of unit wxyz quaternions ``[N, 4]``."""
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
    cov_diag: Tensor  # [N, 2] diagonal of the 2D covariance (no grad)
    depths: Tensor  # [N] camera-space z
    radii: Tensor  # [N] int64, 0 when culled


def _project(cloud: GaussianCloud, camera: Camera, viewmat: Tensor) -> _Projected:
    """EWA projection of every Gaussian (see the module docstring), differentiable with
    respect to the means, log-scales, quaternions and ``viewmat``."""
    intr = (float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy),
            int(camera.width), int(camera.height))
    means2d, conics, depths, cov_diag, radii = _ProjectFn.apply(
        cloud.means, cloud.log_scales, cloud.quats, viewmat, intr)
    return _Projected(means2d, conics, cov_diag, depths, radii)


def _project_forward(means, log_scales, quats, viewmat, intr):
    fx, fy, cx, cy, width, height = intr
    rot_w, trans_w = viewmat[:3, :3], viewmat[:3, 3]
    p = means @ rot_w.T + trans_w  # [N, 3]
    x, y, z = p.unbind(-1)
    in_front = z > NEAR_PLANE
    zs = torch.where(in_front, z, torch.ones_like(z))  # safe for the culled ones
    iz = 1.0 / zs
    u = fx * x * iz + cx
    v = fy * y * iz + cy
    # Jacobian of the projection with x/z, y/z clamped (3DGS: 1.3 x tan(fov/2)); the
    # limits follow gsplat's form, which equals 3DGS's for a centred principal point.
    lim_x = (FOV_CLAMP - 1) * 0.5 * width / fx
    lim_y = (FOV_CLAMP - 1) * 0.5 * height / fy
    xz, yz = x * iz, y * iz
    lo_x, hi_x = -(cx / fx) - lim_x, (width - cx) / fx + lim_x
    lo_y, hi_y = -(cy / fy) - lim_y, (height - cy) / fy + lim_y
    tx, ty = xz.clamp(lo_x, hi_x), yz.clamp(lo_y, hi_y)
    # J W (W: the view rotation), row by row [N, 2, 3]
    fz, gz = fx * iz, fy * iz
    jw = torch.stack([fz[:, None] * rot_w[0] - (fz * tx)[:, None] * rot_w[2],
                      gz[:, None] * rot_w[1] - (gz * ty)[:, None] * rot_w[2]], 1)
    scales = log_scales.exp()
    qn = quats.norm(dim=-1, keepdim=True)
    qh = quats / qn
    rq = _quat_to_rotmat(qh)
    rs = rq * scales[:, None, :]  # R_q S [N, 3, 3]
    # T = J W R_q S, whose Gram matrix (+ the low-pass) is the 2D covariance
    t = torch.bmm(jw, rs)  # [N, 2, 3]
    cov = torch.bmm(t, t.transpose(1, 2)).reshape(-1, 4)  # [N, 4]: a, b, b, c
    a, b, c = cov[:, 0] + EPS2D, cov[:, 1], cov[:, 3] + EPS2D
    det = a * c - b * b
    ok = in_front & (det > 0)
    inv_det = torch.where(ok, 1.0 / torch.where(ok, det, torch.ones_like(det)),
                          torch.zeros_like(det))  # conic 0 (and no gradient) when culled
    conics = torch.stack([c * inv_det, -b * inv_det, a * inv_det], -1)
    mid = 0.5 * (a + c)
    lam = mid + (mid * mid - det).clamp_min(0.1).sqrt()
    radii = torch.ceil(3.0 * lam.sqrt())
    on_screen = (u + radii > 0) & (u - radii < width) & (v + radii > 0) & (v - radii < height)
    radii = torch.where(ok & on_screen, radii, torch.zeros_like(radii)).long()
    means2d = torch.stack([u, v], -1)
    saved = (means, viewmat, p, iz, xz, yz, in_front, ok, jw, scales, qn, qh, rq, rs, t, conics)
    return means2d, conics, z, torch.stack([a, c], -1), radii, saved


class _ProjectFn(torch.autograd.Function):
    """The projection with a hand-written backward (autograd over its ~60 small ops costs
    more than the compositing on small images)."""

    @staticmethod
    def forward(ctx, means, log_scales, quats, viewmat, intr):
        means2d, conics, z, cov_diag, radii, saved = _project_forward(
            means, log_scales, quats, viewmat, intr)
        ctx.intr = intr
        ctx.save_for_backward(*saved)
        ctx.mark_non_differentiable(cov_diag, radii)
        return means2d, conics, z, cov_diag, radii

    @staticmethod
    def backward(ctx, g_m2d, g_con, g_z, _g_cov, _g_radii):
        fx, fy, cx, cy, width, height = ctx.intr
        (means, viewmat, p, iz, xz, yz, in_front, ok, jw, scales, qn, qh, rq, rs, t,
         conics) = ctx.saved_tensors
        rot_w = viewmat[:3, :3]
        x = p[:, 0]
        y = p[:, 1]
        # conic = cov^-1: d cov = -Q dQ Q (B appears once in conic, b twice in cov)
        okf = ok.to(p.dtype)
        ga_, gb_, gc_ = (g_con * okf[:, None]).unbind(-1)
        qa, qb, qc = conics.unbind(-1)
        gq01 = 0.5 * gb_
        # (Q G Q) for symmetric Q = [[qa, qb], [qb, qc]], G = [[ga_, gq01], [gq01, gc_]]
        m00 = qa * ga_ + qb * gq01
        m01 = qa * gq01 + qb * gc_
        m10 = qb * ga_ + qc * gq01
        m11 = qb * gq01 + qc * gc_
        g_a = -(m00 * qa + m01 * qb)
        g_c = -(m10 * qb + m11 * qc)
        g_b = -2.0 * (m00 * qb + m01 * qc)
        # cov = T T^T: dT = 2 sym(Gc) T
        g_t0 = 2.0 * g_a[:, None] * t[:, 0] + g_b[:, None] * t[:, 1]
        g_t1 = g_b[:, None] * t[:, 0] + 2.0 * g_c[:, None] * t[:, 1]
        g_t = torch.stack([g_t0, g_t1], 1)  # [N, 2, 3]
        # T = JW RS
        g_jw = torch.bmm(g_t, rs.transpose(1, 2))  # [N, 2, 3]
        g_rs = torch.bmm(jw.transpose(1, 2), g_t)  # [N, 3, 3]
        g_scale = (g_rs * rq).sum(1)  # [N, 3]
        g_log_scales = g_scale * scales
        g_rq = g_rs * scales[:, None, :]
        g_quats = _quat_rotmat_backward(qh, qn, g_rq)
        # JW rows: row0 = fz W0 - fz tx W2, row1 = gz W1 - gz ty W2
        tx = xz.clamp(-(cx / fx) - (FOV_CLAMP - 1) * 0.5 * width / fx,
                      (width - cx) / fx + (FOV_CLAMP - 1) * 0.5 * width / fx)
        ty = yz.clamp(-(cy / fy) - (FOV_CLAMP - 1) * 0.5 * height / fy,
                      (height - cy) / fy + (FOV_CLAMP - 1) * 0.5 * height / fy)
        d0 = g_jw[:, 0] @ rot_w[0]  # d/d(fz) of row 0's W0 term   [N]
        d02 = g_jw[:, 0] @ rot_w[2]
        d1 = g_jw[:, 1] @ rot_w[1]
        d12 = g_jw[:, 1] @ rot_w[2]
        fz, gz = fx * iz, fy * iz
        g_iz = fx * (d0 - tx * d02) + fy * (d1 - ty * d12)
        g_tx = -fz * d02
        g_ty = -gz * d12
        g_xz = g_tx * ((xz == tx).to(p.dtype))
        g_yz = g_ty * ((yz == ty).to(p.dtype))
        # u = fx x iz + cx, v = fy y iz + cy, and x/z, y/z
        gu, gv = g_m2d.unbind(-1)
        g_x = (fx * gu + g_xz) * iz
        g_y = (fy * gv + g_yz) * iz
        g_iz = g_iz + (fx * gu + g_xz) * x + (fy * gv + g_yz) * y
        g_zz = g_z - g_iz * iz * iz * in_front.to(p.dtype)
        g_p = torch.stack([g_x, g_y, g_zz], -1)  # [N, 3]
        g_means = g_p @ rot_w
        g_view = None
        if ctx.needs_input_grad[3]:
            g_rot = g_p.T @ means  # [3, 3] from p = W m + t
            # from JW = J W: row0 of J = (fz, 0, -fz tx), row1 = (0, gz, -gz ty)
            j0 = torch.stack([fz, torch.zeros_like(fz), -fz * tx], -1)
            j1 = torch.stack([torch.zeros_like(gz), gz, -gz * ty], -1)
            g_rot = g_rot + j0.T @ g_jw[:, 0] + j1.T @ g_jw[:, 1]
            g_view = torch.zeros_like(viewmat)
            g_view[:3, :3] = g_rot
            g_view[:3, 3] = g_p.sum(0)
        return g_means, g_log_scales, g_quats, g_view, None


@functools.lru_cache(maxsize=8)
def _quat_forms(dtype, device) -> Tensor:
    """``D [9, 4, 4]``: symmetric matrices with ``R_ij = q^T D_ij q`` for a unit wxyz ``q``
    (the homogeneous form of :func:`_quat_to_rotmat`)."""
    d = torch.zeros(9, 4, 4, dtype=dtype, device=device)
    w, x, y, z = range(4)

    def sq(ij, *cs):  # diagonal terms: coefficient of w^2, x^2, y^2, z^2
        for k, c in enumerate(cs):
            d[ij, k, k] = c

    def cross(ij, a, b, c):  # the term 2 c q_a q_b
        d[ij, a, b] = d[ij, b, a] = c

    sq(0, 1, 1, -1, -1); cross(1, x, y, 1); cross(1, w, z, -1); cross(2, x, z, 1)
    cross(2, w, y, 1); cross(3, x, y, 1); cross(3, w, z, 1); sq(4, 1, -1, 1, -1)
    cross(5, y, z, 1); cross(5, w, x, -1); cross(6, x, z, 1); cross(6, w, y, -1)
    cross(7, y, z, 1); cross(7, w, x, 1); sq(8, 1, -1, -1, 1)
    return d


def _quat_rotmat_backward(qh: Tensor, qn: Tensor, g_r: Tensor) -> Tensor:
    """d loss / d q ``[N, 4]`` of ``R(q / |q|)`` (``qh = q / |q|``, ``qn = |q|`` [N, 1]),
    given d loss / d R ``[N, 3, 3]``: ``d R_ij / d qh = 2 D_ij qh``, then the projection
    onto the tangent of the unit sphere."""
    forms = _quat_forms(qh.dtype, qh.device).reshape(9, 16)
    m = (g_r.reshape(-1, 9) @ forms).reshape(-1, 4, 4)
    g_qh = 2.0 * torch.bmm(m, qh[:, :, None])[:, :, 0]
    return (g_qh - qh * (qh * g_qh).sum(-1, keepdim=True)) / qn


# --- tiles -------------------------------------------------------------------------------
# The image is cut into TILE x TILE tiles. Each (tile, Gaussian) instance whose Gaussian's
# alpha >= 1/255 ellipse may reach the tile is listed; instances are sorted by tile, then
# depth. A tile's list is padded to whole chunks of CHUNK slots, and the compositing works
# on dense [chunks, TILE * TILE, CHUNK] blocks: a cumulative sum along the slots within a
# chunk, a carry of transmittance from chunk to chunk of the same tile, batched matrix
# products for the sums. Only the instance list is sorted (not the pixels), no Python loop.
TILE = 4
CHUNK = 16
_MAX_SLOT_PIXELS = 1 << 20  # slot x pixel elements per compositing call: cache-sized pieces


def _extents(proj: _Projected, opac: Tensor, order: Tensor, width: int, height: int):
    """Inclusive pixel boxes ``(x0, x1, y0, y1)`` [M] (int64) that hold every pixel centre
    where the Gaussians ``order`` reach ``alpha >= ALPHA_MIN``: the extent of the ellipse
    ``d^T Sigma^-1 d <= 2 ln(255 opacity)``, cut to the image."""
    m2d = proj.means2d.detach()[order]
    k = 2.0 * torch.log((opac[order] / ALPHA_MIN).clamp_min(1.0))
    ext = (k[:, None] * proj.cov_diag[order]).sqrt() * 1.0001 + 1e-3  # [M, 2]
    lo = torch.ceil(m2d - ext - 0.5).clamp_min(0).long()
    hi = torch.floor(m2d + ext - 0.5).long()
    return (lo[:, 0], hi[:, 0].clamp_max(width - 1), lo[:, 1], hi[:, 1].clamp_max(height - 1))


@dataclass
class _Layout:
    """Where each Gaussian goes in the dense compositing blocks (all int64, no grad)."""

    slot_gid: Tensor  # [C * CHUNK] Gaussian (row of params) in each slot; N for padding
    chunk_tile: Tensor  # [C] tile of each chunk
    chunk_first: Tensor  # [C] first chunk of the same tile
    chunk_last: Tensor  # [C] last chunk of the same tile
    origin: Tensor  # [C, 2] pixel (x, y) of each chunk's tile's top-left corner
    tiles_x: int
    tiles_y: int


def _expand(counts: Tensor, total: int):
    """``(owner, rank)`` [total]: ``counts[i]`` consecutive entries for each ``i``, with
    ``rank`` counting 0, 1, ... within each owner's run."""
    device = counts.device
    owner = torch.repeat_interleave(torch.arange(counts.shape[0], device=device), counts,
                                    output_size=total)
    start = (torch.cumsum(counts, 0) - counts).index_select(0, owner)
    return owner, torch.arange(total, device=device) - start


def _layout(x0, x1, y0, y1, order: Tensor, n: int, width: int, height: int) -> _Layout:
    """The instance lists of the boxes ``[x0, x1] x [y0, y1]`` of the Gaussians ``order``
    (indices into the ``n`` Gaussians, in depth order)."""
    device = x0.device
    m = x0.shape[0]
    tiles_x, tiles_y = -(-width // TILE), -(-height // TILE)
    tx0, ty0 = x0 // TILE, y0 // TILE
    empty = (x1 < x0) | (y1 < y0)
    ntx = (x1 // TILE - tx0 + 1).masked_fill_(empty, 0)
    nty = (y1 // TILE - ty0 + 1).masked_fill_(empty, 0)
    # rows of tiles of each Gaussian, then the tiles of each row (no integer division)
    rows = int(nty.sum())
    row_gid, row_rank = _expand(nty, rows)
    row_base = (ty0.index_select(0, row_gid) + row_rank) * tiles_x + tx0.index_select(0, row_gid)
    row_len = ntx.index_select(0, row_gid)
    total = int(row_len.sum())
    inst_row, inst_rank = _expand(row_len, total)
    tile = row_base.index_select(0, inst_row) + inst_rank
    gid = row_gid.index_select(0, inst_row)
    # stable: the instances of a tile stay in depth order (gid is the depth rank)
    tile, perm = torch.sort(tile.int(), stable=True)
    tile = tile.long()
    gid = gid.index_select(0, perm)

    ntiles = tiles_x * tiles_y
    tcount = torch.bincount(tile, minlength=ntiles)
    nchunks = (tcount + CHUNK - 1) // CHUNK
    chunk_end = torch.cumsum(nchunks, 0)
    chunk_start = chunk_end - nchunks
    nc = int(chunk_end[-1])
    tile_start = torch.cumsum(tcount, 0) - tcount
    slot = ((chunk_start * CHUNK - tile_start).index_select(0, tile)
            + torch.arange(total, device=device))
    slot_gid = torch.full((nc * CHUNK,), n, dtype=torch.long, device=device)
    slot_gid.index_copy_(0, slot, order.index_select(0, gid))
    chunk_tile = torch.repeat_interleave(torch.arange(ntiles, device=device), nchunks,
                                         output_size=nc)
    origin = torch.stack([chunk_tile % tiles_x, chunk_tile // tiles_x], 1) * TILE
    return _Layout(slot_gid, chunk_tile, chunk_start.index_select(0, chunk_tile),
                   chunk_end.index_select(0, chunk_tile) - 1, origin, tiles_x, tiles_y)


def _split(layout: _Layout) -> list[_Layout]:
    """The layout cut at tile boundaries into pieces of at most ``_MAX_SLOT_PIXELS``."""
    nc = layout.chunk_tile.shape[0]
    per = max(1, _MAX_SLOT_PIXELS // (CHUNK * TILE * TILE))
    if nc <= per:
        return [layout]
    pieces, lo = [], 0
    firsts = layout.chunk_first
    while lo < nc:
        hi = min(nc, lo + per)
        if hi < nc:  # back up to the first chunk of the tile that hi falls in
            cut = int(firsts[hi])
            hi = cut if cut > lo else int(layout.chunk_last[hi]) + 1
        pieces.append(_Layout(layout.slot_gid[lo * CHUNK:hi * CHUNK], layout.chunk_tile[lo:hi],
                              layout.chunk_first[lo:hi] - lo, layout.chunk_last[lo:hi] - lo,
                              layout.origin[lo:hi], layout.tiles_x, layout.tiles_y))
        lo = hi
    return pieces


# Per-Gaussian parameters the compositing reads, one row per Gaussian: u, v, conic A, B, C,
# opacity, r, g, b, z.
_NPARAM = 10


def _offsets(layout: _Layout, dtype):
    """Pixel-centre coordinates of the chunks' tiles: ``(px [C, TILE, 1], py [C, TILE, 1])``."""
    k = torch.arange(TILE, device=layout.origin.device, dtype=dtype) + 0.5
    org = layout.origin.to(dtype)
    return (org[:, 0:1] + k)[:, :, None], (org[:, 1:2] + k)[:, :, None]


def _slots(params: Tensor, layout: _Layout) -> Tensor:
    """Per-slot parameters ``[_NPARAM, C, CHUNK]`` (zeros in the padding)."""
    padded = torch.cat([params.T, params.new_zeros(_NPARAM, 1)], 1)  # [10, N + 1]
    return padded.index_select(1, layout.slot_gid).reshape(_NPARAM, -1, CHUNK)


def _alpha(sp: Tensor, px: Tensor, py: Tensor):
    """``(alpha, dx, dy)``: ``alpha [C, TILE*TILE, CHUNK]`` (pixel ``i * TILE + j`` of the
    tile for row ``i``, column ``j``; 0 below ``ALPHA_MIN``), ``dx, dy [C, TILE, CHUNK]``
    from the Gaussian's centre to the pixel columns' and rows' centres."""
    u, v, ca, cb, cc, op = sp[0], sp[1], sp[2], sp[3], sp[4], sp[5]  # [C, CHUNK]
    dx = px - u[:, None, :]  # [C, TILE(j), CHUNK]
    dy = py - v[:, None, :]  # [C, TILE(i), CHUNK]
    hx = (-0.5 * ca)[:, None, :] * dx
    by = (-cb)[:, None, :] * dy
    qy = ((-0.5 * cc)[:, None, :] * dy * dy).add_(torch.log(op)[:, None, :])
    # log(op G) = -0.5 A dx^2 - B dx dy - 0.5 C dy^2 + log op = dx (hx + by) + qy, in place
    # from here on (padding: op = 0, log op = -inf, alpha = 0)
    power = hx[:, None, :, :] + by[:, :, None, :]  # [C, TILE(i), TILE(j), CHUNK]
    power.mul_(dx[:, None, :, :]).add_(qy[:, :, None, :])
    alpha = power.exp_().clamp_max_(ALPHA_MAX)
    alpha = alpha.view(u.shape[0], TILE * TILE, CHUNK)
    # x if x > nextafter(ALPHA_MIN, 0) else 0: a single pass (``where`` is slow on CPU)
    below = float(torch.nextafter(torch.tensor(ALPHA_MIN, dtype=alpha.dtype),
                                  torch.tensor(0.0, dtype=alpha.dtype)))
    torch.nn.functional.threshold_(alpha, below, 0.0)
    return alpha, dx, dy


@functools.lru_cache(maxsize=16)
def _moment_basis(dtype, device, tile: int) -> Tensor:
    """``[6, tile * tile]``: 1, cx, cy, cx^2, cy^2, cx cy at the pixel centres of a tile,
    about the tile's centre (pixel ``i * tile + j`` for row ``i``, column ``j``)."""
    c = torch.arange(tile, dtype=dtype, device=device) - 0.5 * (tile - 1)
    cy, cx = (t.reshape(-1) for t in torch.meshgrid(c, c, indexing="ij"))
    return torch.stack([torch.ones_like(cx), cx, cy, cx * cx, cy * cy, cx * cy])


def _features(sp: Tensor) -> Tensor:
    """Per-slot ``(r, g, b, 1, z)`` as ``[C, 5, CHUNK]``; padding slots are 0. (Channels
    before slots: the batched products below are several times faster this way round.)"""
    ones = (sp[5] > 0).to(sp.dtype)  # padding has opacity 0
    return torch.stack([sp[6], sp[7], sp[8], ones, sp[9]], 1)


def _carry(total: Tensor, first: Tensor) -> Tensor:
    """Exclusive cumulative sum ``[C, P]`` over the chunks of each tile (``first`` [C]: the
    tile's first chunk), in float64: a cumulative sum over all chunks, less its value at
    the tile's start."""
    acc = torch.cumsum(total.double(), 0)
    excl = acc - total
    return excl - excl.index_select(0, first)


def _weights(alpha: Tensor, layout: _Layout, save: bool):
    """Compositing weights ``w_i = alpha_i T_i`` ``[C, P, CHUNK]`` (0 once the pixel has
    stopped) and, when ``save``, what backward needs: the transmittance behind each slot
    ``T_i (1 - alpha_i)`` (0 once stopped) and ``alpha / (1 - alpha)`` (0 where alpha is
    clamped at ALPHA_MAX or cut to 0: no gradient flows there). ``T`` is a cumulative
    product within each chunk (at most CHUNK factors of at least 0.01: no underflow)
    times the carry of the tile's earlier chunks."""
    om = 1.0 - alpha
    incl = torch.cumprod(om, -1)
    carry = torch.exp(_carry(torch.log(incl[:, :, -1]), layout.chunk_first)).to(alpha.dtype)
    incl.mul_(carry[:, :, None])
    keep = torch.ge(incl, T_MIN, out=torch.empty_like(incl))  # 1.0 / 0.0, no bool casts
    t_incl = incl.mul_(keep)
    if not save:
        return alpha.div_(om).mul_(t_incl), None
    ratio = alpha / om
    w = ratio * t_incl
    live = torch.lt(alpha, ALPHA_MAX, out=keep)
    return w, (t_incl, ratio.mul_(live))


def _forward_blocks(params: Tensor, layout: _Layout, save: bool):
    """Per-chunk sums ``[C, P, 5]`` of ``w (r, g, b, 1, z)``, and what backward needs."""
    sp = _slots(params, layout)
    px, py = _offsets(layout, params.dtype)
    alpha, dx, dy = _alpha(sp, px, py)
    feats = _features(sp)
    w, extra = _weights(alpha, layout, save)
    out = torch.bmm(feats, w.transpose(1, 2))  # [C, 5, P]
    return out, ((sp, w, feats) + extra if save else None)


def _scatter_tiles(chunk_out: Tensor, layout: _Layout, width: int, height: int) -> Tensor:
    """Per-chunk sums ``[C, K, P]`` -> image ``[K, H, W]``."""
    k = chunk_out.shape[1]
    ntiles = layout.tiles_x * layout.tiles_y
    tiles = chunk_out.new_zeros(ntiles, k * TILE * TILE)
    tiles.index_add_(0, layout.chunk_tile, chunk_out.reshape(-1, k * TILE * TILE))
    img = tiles.reshape(layout.tiles_y, layout.tiles_x, k, TILE, TILE).permute(2, 0, 3, 1, 4)
    return img.reshape(k, layout.tiles_y * TILE, layout.tiles_x * TILE)[:, :height, :width]


def _gather_tiles(grad_img: Tensor, layout: _Layout) -> Tensor:
    """Image gradient ``[K, H, W]`` -> per-chunk ``[C, K, P]`` (zero outside the image)."""
    k, height, width = grad_img.shape
    th, tw = layout.tiles_y * TILE, layout.tiles_x * TILE
    g = torch.nn.functional.pad(grad_img, (0, tw - width, 0, th - height))
    g = g.reshape(k, layout.tiles_y, TILE, layout.tiles_x, TILE).permute(1, 3, 0, 2, 4)
    g = g.reshape(layout.tiles_x * layout.tiles_y, k * TILE * TILE)
    return g.index_select(0, layout.chunk_tile).reshape(-1, k, TILE * TILE)


class _Composite(torch.autograd.Function):
    """Front-to-back compositing of the instances of ``layout``, with a hand-written
    backward. ``params [M, 10]`` (see ``_NPARAM``) -> ``[5, H, W]``: the per-pixel sums of
    ``w_i (r, g, b, 1, z)``, ``w_i = alpha_i T_i``."""

    @staticmethod
    def forward(ctx, params, layout, width, height):
        out, saved = _forward_blocks(params, layout, save=True)
        ctx.layout, ctx.m = layout, params.shape[0]
        ctx.save_for_backward(*saved)
        return _scatter_tiles(out, layout, width, height)

    @staticmethod
    def backward(ctx, grad_img):
        sp, w, feats, t_incl, live_ratio = ctx.saved_tensors
        layout = ctx.layout
        gt = _gather_tiles(grad_img.contiguous(), layout)  # [C, 5, P]
        # d loss / d w_i per pixel [C, P, CHUNK], and d loss / d features [C, 5, CHUNK]
        h = torch.bmm(gt.transpose(1, 2).contiguous(), feats)
        grad_f = torch.bmm(gt, w)
        # d out / d alpha_i = T_i h_i - S_i / (1 - alpha_i) = (T_incl_i h_i - S_i) / (1 - alpha_i)
        # with S_i the sum of h_j w_j over the slots j behind i in the same pixel (0 once the
        # pixel has stopped, as T_incl_i is).
        cs = torch.cumsum(h * w, -1)
        total = cs[:, :, -1]
        acc = torch.cumsum(total.double(), 0)
        behind = (acc.index_select(0, layout.chunk_last) - acc).to(h.dtype)  # the later chunks of the tile
        tail = (total + behind)[:, :, None]  # before cs (which total views) changes
        suffix = cs.neg_().add_(tail)
        # d loss / d power = d loss / d alpha * alpha (nothing where alpha is clamped or cut)
        gp = h.mul_(t_incl).sub_(suffix).mul_(live_ratio)
        # the sums over each slot's pixels of gp times 1, dx, dy, dx^2, dy^2, dx dy, from
        # moments about the tile's centre (one batched product): dx = ex + cx, dy = ey + cy
        mom = torch.matmul(_moment_basis(gp.dtype, gp.device, TILE), gp)  # [C, 6, CHUNK]
        m0, m1, m2, m3, m4, m5 = mom.unbind(1)
        centre = layout.origin.to(gp.dtype) + 0.5 * TILE  # [C, 2]
        ex = centre[:, 0:1] - sp[0]
        ey = centre[:, 1:2] - sp[1]
        s_x = ex * m0 + m1
        s_y = ey * m0 + m2
        s_xx = ex * (ex * m0 + 2.0 * m1) + m3
        s_yy = ey * (ey * m0 + 2.0 * m2) + m4
        s_xy = ex * (ey * m0 + m2) + ey * m1 + m5
        op = sp[5]
        grad_op = m0 / torch.where(op > 0, op, torch.ones_like(op))  # [C, CHUNK]
        ca, cb, cc = sp[2], sp[3], sp[4]
        grads = torch.stack([
            ca * s_x + cb * s_y, cb * s_x + cc * s_y,  # u, v
            -0.5 * s_xx, -s_xy, -0.5 * s_yy,  # conic
            grad_op, grad_f[:, 0], grad_f[:, 1], grad_f[:, 2], grad_f[:, 4],
        ]).reshape(_NPARAM, -1)
        grad_params = grads.new_zeros(_NPARAM, ctx.m + 1).index_add_(1, layout.slot_gid, grads)
        return grad_params[:, :-1].T, None, None, None


def _render_torch(cloud: GaussianCloud, camera: Camera, background: Tensor,
                  viewmat: Tensor) -> RenderOutput:
    width, height = camera.width, camera.height
    proj = _project(cloud, camera, viewmat)
    means2d = proj.means2d
    if means2d.requires_grad:
        means2d.retain_grad()
    opac = torch.sigmoid(cloud.opacity_logits)

    with torch.no_grad():
        visible = torch.nonzero(proj.radii > 0)[:, 0]
        visible = visible[opac.detach()[visible] >= ALPHA_MIN]
        order = visible[torch.argsort(proj.depths.detach()[visible], stable=True)]
        layout = _layout(*_extents(proj, opac.detach(), order, width, height), order,
                         len(cloud), width, height)

    params = torch.cat([means2d, proj.conics, opac[:, None], cloud.rgb,
                        proj.depths[:, None]], 1)  # [N, 10]
    grad = torch.is_grad_enabled() and params.requires_grad
    out = None
    for piece in _split(layout):
        if grad:
            part = _Composite.apply(params, piece, width, height)
        else:
            with torch.no_grad():
                blocks, _ = _forward_blocks(params, piece, save=False)
                part = _scatter_tiles(blocks, piece, width, height)
        out = part if out is None else out + part
    if out is None:
        out = params.new_zeros(5, height, width)
    acc = out[3:4]
    image = out[:3] + (1 - acc) * background[:, None, None]
    return RenderOutput(image, acc, out[4:5], means2d, proj.radii)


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
