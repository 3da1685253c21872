"""Stage 2: tile intersection: the (tile, Gaussian) instance lists of the compositing blocks."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .projection import Projected
from .spec import ALPHA_MIN

# The image is cut into TILE x TILE tiles. Each (tile, Gaussian) instance whose Gaussian's
# alpha >= 1/255 ellipse may reach the tile is listed; instances are sorted by tile, then
# depth. A tile's list is padded to whole chunks of CHUNK slots, and the compositing works
# on dense [chunks, TILE * TILE, CHUNK] blocks: a cumulative product of (1 - alpha) along
# the slots of a chunk, a carry of transmittance from chunk to chunk of the same tile (a
# float64 cumulative sum of logs), batched matrix products for the sums. Only the instance
# list is sorted (not the pixels); no Python loop but over cache-sized pieces of the blocks.
TILE = 4
CHUNK = 16
MAX_SLOT_PIXELS = 1 << 20  # slot x pixel elements per compositing call: cache-sized pieces


def extents(proj: Projected, opac: Tensor, order: Tensor, width: int, height: int):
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
class Layout:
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


def build_layout(x0, x1, y0, y1, order: Tensor, n: int, width: int, height: int) -> Layout:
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
    return Layout(slot_gid, chunk_tile, chunk_start.index_select(0, chunk_tile),
                   chunk_end.index_select(0, chunk_tile) - 1, origin, tiles_x, tiles_y)


def split_layout(layout: Layout) -> list[Layout]:
    """The layout cut at tile boundaries into pieces of at most ``MAX_SLOT_PIXELS``."""
    nc = layout.chunk_tile.shape[0]
    per = max(1, MAX_SLOT_PIXELS // (CHUNK * TILE * TILE))
    if nc <= per:
        return [layout]
    pieces, lo = [], 0
    firsts = layout.chunk_first
    while lo < nc:
        hi = min(nc, lo + per)
        if hi < nc:  # back up to the first chunk of the tile that hi falls in
            cut = int(firsts[hi])
            hi = cut if cut > lo else int(layout.chunk_last[hi]) + 1
        pieces.append(Layout(layout.slot_gid[lo * CHUNK:hi * CHUNK], layout.chunk_tile[lo:hi],
                              layout.chunk_first[lo:hi] - lo, layout.chunk_last[lo:hi] - lo,
                              layout.origin[lo:hi], layout.tiles_x, layout.tiles_y))
        lo = hi
    return pieces


# Per-Gaussian parameters the compositing reads, one row per Gaussian: u, v, conic A, B, C,
# opacity, r, g, b, z.
