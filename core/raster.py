"""The differentiable Gaussian rasterizer: one functional entry point, :func:`render`.

Modelled on gsplat's ``rasterization()``; the semantics are those of 3DGS (Kerbl et al.):

* **Projection** (EWA splatting). Camera-space centre ``t = R x + T`` from the world-to-camera
  ``viewmat``; 3D covariance ``Sigma = R_q S S^T R_q^T`` with ``R_q`` from the normalised
  wxyz quaternion and ``S = diag(exp(log_scales))``; 2D covariance ``J W Sigma W^T J^T``
  with ``J`` the Jacobian of the perspective projection at ``t`` (``x/z`` and ``y/z`` clamped
  to 1.3 times the half field of view, as 3DGS does) plus the cloud's low-pass
  ``cloud.low_pass`` (px^2, 0.3 in 3DGS) on the diagonal.
  ``means2d = (fx x/z + cx, fy y/z + cy)`` in pixels: pixel ``(u, v)`` covers
  ``[u, u+1) x [v, v+1)`` and has its centre at ``(u + 0.5, v + 0.5)`` (``core.camera``).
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

import functools
from dataclasses import dataclass

import torch
from torch import Tensor

from .camera import Camera
from .gaussians import GaussianCloud

NEAR_PLANE = 0.01  # camera-space z below which a Gaussian is culled
ALPHA_MIN = 1.0 / 255.0  # pairs with a smaller alpha are skipped
ALPHA_MAX = 0.99  # alpha is clamped to this
T_MIN = 1e-4  # a pixel stops once its transmittance would fall below this
FOV_CLAMP = 1.3  # x/z, y/z clamped to this times the half field of view in the Jacobian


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
        backend = "gsplat" if _gsplat_usable(device, dtype) else "torch"
    if backend == "torch":
        return _render_torch(cloud, camera, background, viewmat)
    if backend == "gsplat":
        if not _gsplat_usable(device, dtype):
            raise RuntimeError("backend='gsplat' needs the gsplat package and a float32 cloud "
                               "on CUDA")
        return _render_gsplat(cloud, camera, background, viewmat)
    raise ValueError(f"unknown backend {backend!r}: expected 'auto', 'torch' or 'gsplat'")


# --- projection --------------------------------------------------------------------------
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
    means2d, conics_t, depths, cov_t, radii = _ProjectFn.apply(
        cloud.means, cloud.log_scales, cloud.quats, viewmat, intr, float(cloud.low_pass))
    return _Projected(means2d, conics_t.T, cov_t.T, depths, radii)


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


class _ProjectFn(torch.autograd.Function):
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


# --- tiles -------------------------------------------------------------------------------
# The image is cut into TILE x TILE tiles. Each (tile, Gaussian) instance whose Gaussian's
# alpha >= 1/255 ellipse may reach the tile is listed; instances are sorted by tile, then
# depth. A tile's list is padded to whole chunks of CHUNK slots, and the compositing works
# on dense [chunks, TILE * TILE, CHUNK] blocks: a cumulative product of (1 - alpha) along
# the slots of a chunk, a carry of transmittance from chunk to chunk of the same tile (a
# float64 cumulative sum of logs), batched matrix products for the sums. Only the instance
# list is sorted (not the pixels); no Python loop but over cache-sized pieces of the blocks.
TILE = 4
CHUNK = 16
_MAX_SLOT_PIXELS = 1 << 20  # slot x pixel elements per compositing call: cache-sized pieces


def _extents(proj: _Projected, opac: Tensor, order: Tensor, width: int, height: int):
    """Inclusive pixel boxes ``(x0, x1, y0, y1)`` [M] (int32) that hold every pixel centre
    where the Gaussians ``order`` reach ``alpha >= ALPHA_MIN``: the extent of the ellipse
    ``d^T Sigma^-1 d <= 2 ln(255 opacity)``, cut to the image."""
    m2d = proj.means2d.detach().T.index_select(1, order)  # [2, M]
    k = 2.0 * torch.log((opac.index_select(0, order) / ALPHA_MIN).clamp_min_(1.0))
    ext = (proj.cov_diag.T.index_select(1, order) * k).sqrt_().mul_(1.0001).add_(1e-3)
    lo = torch.ceil(m2d - ext - 0.5).clamp_min_(0).int()
    hi = torch.floor(m2d + ext - 0.5).int()
    return lo[0], hi[0].clamp_max_(width - 1), lo[1], hi[1].clamp_max_(height - 1)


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


def _expand(counts: Tensor, total: int, ramp: Tensor):
    """``(owner, rank)`` [total] (int32): ``counts[i]`` consecutive entries for each ``i``,
    with ``rank`` counting 0, 1, ... within each owner's run; ``ramp`` is 0, 1, 2, ..."""
    owner = torch.repeat_interleave(counts, output_size=total)
    start = (torch.cumsum(counts, 0, dtype=torch.int32) - counts).index_select(0, owner)
    return owner, ramp[:total] - start


def _layout(x0, x1, y0, y1, order: Tensor, n: int, width: int, height: int) -> _Layout:
    """The instance lists of the boxes ``[x0, x1] x [y0, y1]`` (int32) of the Gaussians
    ``order`` (indices into the ``n`` Gaussians, in depth order)."""
    device = x0.device
    tiles_x, tiles_y = -(-width // TILE), -(-height // TILE)
    ntiles = tiles_x * tiles_y
    tx0, ty0 = x0 // TILE, y0 // TILE
    empty = (x1 < x0) | (y1 < y0)
    ntx = (x1 // TILE - tx0 + 1).masked_fill_(empty, 0)
    nty = (y1 // TILE - ty0 + 1).masked_fill_(empty, 0)
    rows = int(nty.sum())
    total = int((ntx * nty).sum())
    ramp = torch.arange(max(rows, total), dtype=torch.int32, device=device)
    # the rows of tiles of each Gaussian, then the tiles of each row (no integer division)
    row_gid, row_rank = _expand(nty, rows, ramp)
    row_base = (ty0.index_select(0, row_gid) + row_rank) * tiles_x + tx0.index_select(0, row_gid)
    inst_row, inst_rank = _expand(ntx.index_select(0, row_gid), total, ramp)
    tile = row_base.index_select(0, inst_row) + inst_rank
    # stable: the instances of a tile stay in depth order (Gaussian-major = depth order)
    tile, perm = torch.sort(tile.short() if ntiles < 2**15 else tile, stable=True)
    gid = order.index_select(0, row_gid.index_select(0, inst_row.index_select(0, perm)))
    tile = tile.long()

    tcount = torch.bincount(tile, minlength=ntiles)
    nchunks = (tcount + CHUNK - 1) // CHUNK
    chunk_end = torch.cumsum(nchunks, 0)
    chunk_start = chunk_end - nchunks
    nc = int(chunk_end[-1])
    # slot of the k-th instance: its tile's first slot + its rank in the tile
    slot = ((chunk_start * CHUNK - (torch.cumsum(tcount, 0) - tcount)).index_select(0, tile)
            + ramp[:total])
    slot_gid = torch.full((nc * CHUNK,), n, dtype=torch.long, device=device)
    slot_gid.index_copy_(0, slot, gid)
    chunk_tile = torch.repeat_interleave(nchunks, output_size=nc)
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
    """Per-slot parameters ``[_NPARAM, C, CHUNK]`` from ``params [_NPARAM, N]`` (zeros in
    the padding)."""
    padded = torch.cat([params, params.new_zeros(_NPARAM, 1)], 1)  # [10, N + 1]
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
    # x if x >= ALPHA_MIN else 0: a single pass (``where`` is slow on CPU)
    torch.nn.functional.threshold_(alpha, _below(ALPHA_MIN, alpha.dtype), 0.0)
    return alpha, dx, dy


@functools.lru_cache(maxsize=16)
def _below(value: float, dtype) -> float:
    """The largest ``dtype`` number below ``value``: ``threshold(x, _below(v), 0)`` keeps
    exactly the ``x >= v``."""
    v = torch.tensor(value, dtype=dtype)
    return float(torch.nextafter(v, torch.zeros_like(v)))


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
    # the early stop: 0 where T_incl < T_MIN, in one pass (no bool masks: slow on CPU)
    t_incl = torch.nn.functional.threshold_(incl, _below(T_MIN, incl.dtype), 0.0)
    if not save:
        return alpha.div_(om).mul_(t_incl), None
    ratio = alpha / om
    w = ratio * t_incl
    live = torch.lt(alpha, ALPHA_MAX, out=om)  # 1.0 / 0.0, into om's buffer
    return w, (t_incl, ratio.mul_(live))


def _forward_blocks(params: Tensor, layout: _Layout, save: bool):
    """Per-chunk sums ``[C, 5, P]`` of ``w (r, g, b, 1, z)``, and what backward needs."""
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
    backward. ``params [10, N]`` (see ``_NPARAM``) -> ``[5, H, W]``: the per-pixel sums of
    ``w_i (r, g, b, 1, z)``, ``w_i = alpha_i T_i``."""

    @staticmethod
    def forward(ctx, params, layout, width, height):
        out, saved = _forward_blocks(params, layout, save=True)
        ctx.layout, ctx.m = layout, params.shape[1]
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
        cs = (h * w).cumsum_(-1)  # S_i = tail - cs_i
        total = cs[:, :, -1]
        acc = torch.cumsum(total.double(), 0)
        behind = (acc.index_select(0, layout.chunk_last) - acc).to(h.dtype)  # later chunks
        tail = (total + behind)[:, :, None]
        # d loss / d power = d loss / d alpha * alpha (nothing where alpha is clamped or cut)
        gp = h.mul_(t_incl).add_(cs).sub_(tail).mul_(live_ratio)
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
        return grad_params[:, :-1], None, None, None


def _render_torch(cloud: GaussianCloud, camera: Camera, background: Tensor,
                  viewmat: Tensor) -> RenderOutput:
    width, height = camera.width, camera.height
    proj = _project(cloud, camera, viewmat)
    means2d = proj.means2d
    if means2d.requires_grad:
        means2d.retain_grad()
    opac = torch.sigmoid(cloud.opacity_logits)

    with torch.no_grad():
        visible = torch.nonzero((proj.radii > 0) & (opac >= ALPHA_MIN))[:, 0]
        # depths of visible Gaussians are > 0: their bit patterns sort as the values do,
        # and an integer sort is faster
        z = proj.depths.detach().index_select(0, visible)
        key = z.view(torch.int32 if z.dtype == torch.float32 else torch.int64)
        order = visible.index_select(0, torch.argsort(key, stable=True))
        layout = _layout(*_extents(proj, opac.detach(), order, width, height), order,
                         len(cloud), width, height)

    params = torch.cat([means2d.T, proj.conics.T, opac[None], cloud.rgb.T,
                        proj.depths[None]])  # [10, N]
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
def _gsplat_usable(device: torch.device, dtype: torch.dtype) -> bool:
    if device.type != "cuda" or dtype != torch.float32:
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
        near_plane=NEAR_PLANE, eps2d=float(cloud.low_pass), packed=False,
        backgrounds=background[None], render_mode="RGB+D")
    means2d = meta["means2d"][0]  # [N, 2], a view of gsplat's [1, N, 2]
    if means2d.requires_grad:  # hand gsplat's gradient of its [1, N, 2] to the view
        meta["means2d"].register_hook(lambda g: setattr(means2d, "grad", g[0]))
    radii = meta["radii"][0]  # [N] (older gsplat) or [N, 2] (per axis, newer)
    if radii.dim() == 2:
        radii = radii.max(-1).values
    colors = colors[0].permute(2, 0, 1)  # [4, H, W]
    return RenderOutput(colors[:3], alphas[0].permute(2, 0, 1), colors[3:4],
                        means2d, radii.long())
