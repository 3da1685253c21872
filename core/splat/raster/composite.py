"""Stage 3: front-to-back compositing of the tile blocks into pixels, with a hand-written
backward; and the torch backend that runs the three stages."""

from __future__ import annotations

import functools

import torch
from torch import Tensor

from ...geometry.camera import Camera
from ..cloud import GaussianCloud
from .projection import project
from .spec import ALPHA_MAX, ALPHA_MIN, T_MIN, RenderOutput
from .tiles import CHUNK, TILE, Layout, build_layout, extents, split_layout

_NPARAM = 10


def _offsets(layout: Layout, dtype):
    """Pixel-centre coordinates of the chunks' tiles: ``(px [C, TILE, 1], py [C, TILE, 1])``."""
    k = torch.arange(TILE, device=layout.origin.device, dtype=dtype) + 0.5
    org = layout.origin.to(dtype)
    return (org[:, 0:1] + k)[:, :, None], (org[:, 1:2] + k)[:, :, None]


def _slots(params: Tensor, layout: Layout) -> Tensor:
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


def _weights(alpha: Tensor, layout: Layout, save: bool):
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


def _forward_blocks(params: Tensor, layout: Layout, save: bool):
    """Per-chunk sums ``[C, 5, P]`` of ``w (r, g, b, 1, z)``, and what backward needs."""
    sp = _slots(params, layout)
    px, py = _offsets(layout, params.dtype)
    alpha, dx, dy = _alpha(sp, px, py)
    feats = _features(sp)
    w, extra = _weights(alpha, layout, save)
    out = torch.bmm(feats, w.transpose(1, 2))  # [C, 5, P]
    return out, ((sp, w, feats) + extra if save else None)


def _scatter_tiles(chunk_out: Tensor, layout: Layout, width: int, height: int) -> Tensor:
    """Per-chunk sums ``[C, K, P]`` -> image ``[K, H, W]``."""
    k = chunk_out.shape[1]
    ntiles = layout.tiles_x * layout.tiles_y
    tiles = chunk_out.new_zeros(ntiles, k * TILE * TILE)
    tiles.index_add_(0, layout.chunk_tile, chunk_out.reshape(-1, k * TILE * TILE))
    img = tiles.reshape(layout.tiles_y, layout.tiles_x, k, TILE, TILE).permute(2, 0, 3, 1, 4)
    return img.reshape(k, layout.tiles_y * TILE, layout.tiles_x * TILE)[:, :height, :width]


def _gather_tiles(grad_img: Tensor, layout: Layout) -> Tensor:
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


def render_torch(cloud: GaussianCloud, camera: Camera, background: Tensor,
                  viewmat: Tensor) -> RenderOutput:
    width, height = camera.width, camera.height
    proj = project(cloud, camera, viewmat)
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
        layout = build_layout(*extents(proj, opac.detach(), order, width, height), order,
                         len(cloud), width, height)

    params = torch.cat([means2d.T, proj.conics.T, opac[None], cloud.rgb.T,
                        proj.depths[None]])  # [10, N]
    grad = torch.is_grad_enabled() and params.requires_grad
    out = None
    for piece in split_layout(layout):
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


