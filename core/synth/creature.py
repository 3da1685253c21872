"""The object of a generated class: a creature of LEGO-like bricks (boxes of brick
proportions with cylindrical studs on top) in several colours, fitted into a sphere of
radius ~0.95 around the origin, world up = +z."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np

# Brick geometry in stud pitches (LEGO: pitch 8 mm, brick 9.6 mm, stud 4.8 x 1.7 mm).
BRICK_H = 1.2
STUD_R = 0.3
STUD_H = 0.2125
FOOTPRINTS = ((1, 1), (1, 2), (1, 3), (1, 4), (2, 2), (2, 3), (2, 4), (1, 6))

PALETTE: dict[str, tuple[float, float, float]] = {
    "red": (0.78, 0.10, 0.09), "blue": (0.05, 0.34, 0.70), "yellow": (0.96, 0.78, 0.06),
    "green": (0.12, 0.52, 0.22), "orange": (0.93, 0.45, 0.06), "lime": (0.60, 0.78, 0.12),
    "tan": (0.84, 0.74, 0.53), "dark grey": (0.36, 0.37, 0.39), "light grey": (0.64, 0.65, 0.67),
    "black": (0.13, 0.13, 0.14), "brown": (0.42, 0.23, 0.12), "azure": (0.26, 0.64, 0.85),
    "dark red": (0.46, 0.07, 0.09), "purple": (0.46, 0.26, 0.60), "pink": (0.90, 0.55, 0.70),
    "dark blue": (0.08, 0.17, 0.36), "sand green": (0.46, 0.60, 0.50),
}
ACCENTS = {"white": (0.93, 0.93, 0.91), "black": (0.10, 0.10, 0.11),
           "yellow": (0.96, 0.78, 0.06), "red": (0.78, 0.10, 0.09)}

BURR = -1  # tag of burr material (bricks are tagged with their index)


@dataclass(frozen=True)
class Brick:
    """A brick in grid units: footprint ``[x, x+w) x [y, y+d)`` studs, layer ``z``."""

    x: int
    y: int
    z: int
    w: int
    d: int
    rgb: tuple[float, float, float]

    def cells(self):
        return [(self.x + i, self.y + j, self.z) for i in range(self.w) for j in range(self.d)]


@dataclass(frozen=True)
class Creature:
    """Bricks plus the map grid -> object space (``(g * [1, 1, BRICK_H] - centre) * scale``)
    and the object's yaw (object -> world rotation about +z)."""

    bricks: tuple[Brick, ...]
    centre: tuple[float, float, float]
    scale: float
    yaw: float
    kind: str

    @property
    def rotation(self) -> np.ndarray:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def to_object(self, g: np.ndarray) -> np.ndarray:
        return (np.asarray(g, float) * [1.0, 1.0, BRICK_H] - self.centre) * self.scale

    def removable(self) -> list[int]:
        """Bricks whose removal leaves the others in one piece (bricks touching face to face
        count as joined), so that a Missing brick leaves nothing floating."""
        return list(_removable(self))


@lru_cache(maxsize=16)
def _removable(creature: Creature) -> tuple[int, ...]:
    bricks = creature.bricks
    occ = {c: i for i, b in enumerate(bricks) for c in b.cells()}
    nbrs: list[set[int]] = [set() for _ in bricks]
    for (x, y, z), i in occ.items():
        for dx, dy, dz in _SIX:
            j = occ.get((x + dx, y + dy, z + dz))
            if j is not None and j != i:
                nbrs[i].add(j)
    out = []
    for gone in range(len(bricks)):
        start = 1 if gone == 0 else 0
        seen, todo = {start}, [start]
        while todo:
            for j in nbrs[todo.pop()]:
                if j != gone and j not in seen:
                    seen.add(j)
                    todo.append(j)
        if len(seen) == len(bricks) - 1:
            out.append(gone)
    return tuple(out)


_SIX = ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1))


class _Cells:
    def __init__(self) -> None:
        self.part: dict[tuple[int, int, int], str] = {}

    def largest_piece(self) -> None:
        """Keep only the largest face-connected set of cells."""
        left, best = set(self.part), set()
        while left:
            seed = min(left)
            piece, todo = {seed}, [seed]
            while todo:
                x, y, z = todo.pop()
                for dx, dy, dz in _SIX:
                    n = (x + dx, y + dy, z + dz)
                    if n in left and n not in piece:
                        piece.add(n)
                        todo.append(n)
            left -= piece
            if len(piece) > len(best):
                best = piece
        self.part = {c: p for c, p in self.part.items() if c in best}

    def box(self, part: str, x0: int, x1: int, y0: int, y1: int, z0: int, z1: int) -> None:
        for x in range(x0, x1):
            for y in range(y0, y1):
                for z in range(z0, z1):
                    self.part.setdefault((x, y, z), part)


def random_int(rng, lo: int, hi: int) -> int:
    """Integer in [lo, hi]."""
    return int(rng.integers(lo, hi + 1))


def _tail(rng, c: _Cells, x: int, y: int, z: int, n: int, ylim: tuple[int, int],
          part: str = "tail") -> None:
    """A chain of ``n`` cells going -x, now and then stepping up or sideways (one axis per
    step, so that it stays face-connected)."""
    for _ in range(n):
        c.box(part, x, x + 1, y, y + 1, z, z + 1)
        r = rng.random()
        if r < 0.25:
            z += 1
        elif r < 0.45:
            y = int(np.clip(y + (1 if rng.random() < 0.5 else -1), *ylim))
        else:
            x -= 1


def _quadruped(rng, c: _Cells) -> None:
    lh, L, W, H = random_int(rng, 1, 3), random_int(rng, 5, 9), random_int(rng, 2, 4), random_int(rng, 1, 2)
    c.box("body", 0, L, 0, W, lh, lh + H)
    for fx in (0, 1):
        for fy in (0, 1):
            lw, ld = random_int(rng, 1, 2), random_int(rng, 1, min(2, W))
            x = (L - lw - random_int(rng, 0, 1)) if fx else random_int(rng, 0, 1)
            y = (W - ld) if fy else 0
            c.box("legs", x, x + lw, y, y + ld, 0, lh)
    nh, ny = random_int(rng, 1, 2), random_int(rng, 0, max(0, W - 2))
    c.box("neck", L - 2, L, ny, ny + min(2, W), lh + H, lh + H + nh)
    hl, hw, hh = random_int(rng, 2, 4), random_int(rng, 2, 4), random_int(rng, 1, 2)
    hx, hy, hz = L - 2 + random_int(rng, 0, 1), ny + random_int(rng, -1, 1), lh + H + nh
    c.box("head", hx, hx + hl, hy, hy + hw, hz, hz + hh)
    sy = hy + random_int(rng, 0, hw - 1)
    c.box("snout", hx + hl, hx + hl + random_int(rng, 1, 2), sy, sy + 1, hz, hz + 1)
    for _ in range(random_int(rng, 1, 2)):  # ears / horns, often only one
        ex, ey = hx + random_int(rng, 0, hl - 1), hy + random_int(rng, 0, hw - 1)
        c.box("horn", ex, ex + 1, ey, ey + 1, hz + hh, hz + hh + random_int(rng, 1, 2))
    _tail(rng, c, -1, random_int(rng, 0, W - 1), lh + H - 1, random_int(rng, 2, 5), (-1, W))
    for _ in range(random_int(rng, 0, 3)):  # spikes on the back
        sx, sy2 = random_int(rng, 1, L - 3), random_int(rng, 0, W - 1)
        c.box("spike", sx, sx + 1, sy2, sy2 + 1, lh + H, lh + H + 1)


def _biped(rng, c: _Cells) -> None:
    lh, D, W, H = random_int(rng, 2, 3), random_int(rng, 2, 3), random_int(rng, 3, 5), random_int(rng, 2, 4)
    gap = random_int(rng, 0, 1)
    lw = max(1, (W - gap) // 2)
    for y in (0, W - lw):
        c.box("legs", 0, min(2, D), y, y + lw, 1, lh)
        c.box("feet", 0, min(2, D) + random_int(rng, 1, 2), y, y + lw, 0, 1)
    c.box("body", 0, D, 0, W, lh, lh + H)
    top = lh + H
    for side, y in ((-1, -1), (1, W)):  # arms, different on each side
        ln, az = random_int(rng, 1, 3), top - 1 - random_int(rng, 0, 1)
        ys = range(y, y + side * ln, side)
        for yy in ys:
            c.box("arms", 0, 1, yy, yy + 1, az, az + 1)
        if rng.random() < 0.6:  # a raised forearm
            yy = y + side * (ln - 1)
            c.box("arms", 0, 1, yy, yy + 1, az + 1, az + 1 + random_int(rng, 1, 2))
    hw, hd, hh = random_int(rng, 2, 3), random_int(rng, 2, 3), random_int(rng, 1, 2)
    hy = random_int(rng, 0, max(0, W - hw))
    c.box("head", 0, hd, hy, hy + hw, top, top + hh)
    for y in sorted({hy, hy + hw - 1}):  # eyes
        c.box("eyes", hd, hd + 1, y, y + 1, top + hh - 1, top + hh)
    if rng.random() < 0.6:
        ex = random_int(rng, 0, hd - 1)
        c.box("horn", ex, ex + 1, hy + random_int(rng, 0, hw - 1), hy + hw, top + hh, top + hh + 1)
    if rng.random() < 0.5:
        _tail(rng, c, -1, random_int(rng, 1, W - 2), lh, random_int(rng, 1, 4), (0, W - 1))


def _bird(rng, c: _Cells) -> None:
    lh, L, W, H = random_int(rng, 2, 3), random_int(rng, 4, 6), random_int(rng, 2, 3), random_int(rng, 1, 2)
    for y in (0, W - 1):
        x = random_int(rng, 1, 2)
        c.box("legs", x, x + 1, y, y + 1, 0, lh)
        c.box("feet", x, x + 2, y, y + 1, 0, 1)
    c.box("body", 0, L, 0, W, lh, lh + H)
    wz = lh + H - 1
    for side, y0 in ((-1, -1), (1, W)):  # wings, asymmetric span and height
        span, wl = random_int(rng, 2, 4), random_int(rng, 2, L - 1)
        x0 = random_int(rng, 0, L - wl)
        lift = int(rng.random() < 0.5)
        for k in range(span):
            yy, z = y0 + side * k, wz + lift * (k // 2)
            z_lo = wz + lift * ((k - 1) // 2) if k else z  # overlap the previous segment
            c.box("wings", x0, x0 + max(1, wl - k // 2), yy, yy + 1, min(z, z_lo), z + 1)
    nx = L - 1
    c.box("neck", nx, nx + 1, 0, W, lh + H, lh + H + 1)
    hd = random_int(rng, 2, 3)
    c.box("head", nx - 1, nx - 1 + hd, 0, W, lh + H + 1, lh + H + 2)
    by = random_int(rng, 0, W - 1)
    c.box("beak", nx - 1 + hd, nx + hd + random_int(rng, 0, 1), by, by + 1, lh + H + 1, lh + H + 2)
    for k in range(random_int(rng, 1, 3)):  # tail fan, rising
        c.box("tail", -1 - k, -k, random_int(rng, 0, W - 1), W, lh + H - 1, lh + H + k)


def _crawler(rng, c: _Cells) -> None:
    n, y, z = random_int(rng, 4, 7), 0, 1
    w = random_int(rng, 2, 3)
    for k in range(n):  # body segments wandering sideways and up and down
        x, z_prev = 2 * k, z
        if k:
            y += random_int(rng, -1, 1)
            z = int(np.clip(z + random_int(rng, -1, 1), 1, 3))
        # reach down to the previous segment's layer, so that the two touch
        c.box("body", x, x + 2, y, y + w, min(z, z_prev), max(z, z_prev) + 1 + int(k % 3 == 1))
        if k % 2 == 0:
            c.box("legs", x, x + 1, y - 1, y, 0, z + 1)
            c.box("legs", x + 1, x + 2, y + w, y + w + 1, 0, z + 1)
    hx = 2 * n
    c.box("head", hx, hx + random_int(rng, 2, 3), y - 1, y + w + 1, z, z + 2)
    c.box("eyes", hx + 1, hx + 2, y - 1, y, z + 2, z + 3)
    if rng.random() < 0.7:
        c.box("horn", hx, hx + 1, y + w, y + w + 1, z + 2, z + 3 + random_int(rng, 0, 1))
    c.box("tail", -2, 0, 0, 1, 1, 2)


def _bar(rng, c: _Cells) -> None:
    """A thin part: a bar one stud wide and one brick high, 10-16 long, with one or two
    right-angle bends (a bracket) or none (a shaft), and sometimes a one-stud tab."""
    x, y, z = 0, 0, 0
    bends = int(rng.integers(0, 3))
    length = random_int(rng, 10, 16)
    cuts = sorted(rng.choice(np.arange(3, length - 2), bends, replace=False)) if bends else []
    dx, dy = 1, 0
    for k in range(length):
        c.box("body", x, x + 1, y, y + 1, z, z + 1)
        if k in cuts:
            dx, dy = (0, 1) if dx else (1, 0)
        x, y = x + dx, y + dy
    if rng.random() < 0.5:
        c.box("tab", 0, 1, 0, 1, 1, 2)


def _totem(rng, c: _Cells) -> None:
    """A near-symmetric part: square layers, centred on one axis (fourfold symmetric about
    the vertical), narrowing upwards, with one stud-sized nub that breaks the symmetry."""
    w = random_int(rng, 4, 6)
    z = 0
    while w >= 2 and z < 7:
        off = (6 - w) // 2
        c.box("body", off, off + w, off, off + w, z, z + random_int(rng, 1, 2))
        z = max(z + 1, max(k[2] for k in c.part) + 1)
        w -= int(rng.integers(0, 2)) or (1 if z > 3 else 0)
    c.box("nub", 6 - (6 - 4) // 2, 6 - (6 - 4) // 2 + 1, 3, 4, 0, 1)


_KINDS = {"quadruped": _quadruped, "biped": _biped, "bird": _bird, "crawler": _crawler}
# Parts that are hard for the pose search (issue 17): thin, near-symmetric. Asked for by
# name (SynthConfig.kinds), never drawn among the creatures above.
HARD_KINDS = {"bar": _bar, "totem": _totem}


def _tile(cells: dict, colour_of: dict, rng) -> list[Brick]:
    """Tile the cells of each (layer, colour) with bricks of random footprints."""
    bricks = []
    free = set(cells)
    groups: dict[tuple[int, str], list] = {}
    for cell, part in cells.items():
        groups.setdefault((cell[2], colour_of[part]), []).append(cell)
    for (z, colour), group in sorted(groups.items()):
        major = 0 if z % 2 == 0 else 1  # alternate the raster axis: staggered joints
        group.sort(key=lambda c: (c[major], c[1 - major]))
        for c0 in group:
            if c0 not in free:
                continue
            opts = []
            for a, b in FOOTPRINTS:
                for w, d in dict.fromkeys(((a, b), (b, a))):
                    cs = [(c0[0] + i, c0[1] + j, z) for i in range(w) for j in range(d)]
                    if all(c in free and colour_of[cells[c]] == colour for c in cs):
                        opts.append((w, d))
            wts = np.array([w * d for w, d in opts], float) ** 1.5
            w, d = opts[int(rng.choice(len(opts), p=wts / wts.sum()))]
            b = Brick(c0[0], c0[1], z, w, d, (0.0, 0.0, 0.0))
            free.difference_update(b.cells())
            bricks.append((b, colour))
    return bricks


def make_creature(rng: np.random.Generator, object_radius: float = 0.95,
                  min_bricks: int = 15, max_bricks: int = 60, kinds: tuple[str, ...] = (),
                  plain: bool = False) -> Creature:
    """A random brick creature (quadruped, biped, bird or crawler) of 15-60 bricks, or one
    of ``kinds`` (any of those and :data:`HARD_KINDS`; hard parts may have fewer bricks);
    ``plain``: every brick the same colour."""
    builders = {**_KINDS, **HARD_KINDS}
    unknown = [k for k in kinds if k not in builders]
    if unknown:
        raise ValueError(f"unknown creature kind(s) {unknown}; one of {sorted(builders)}")
    if any(k in HARD_KINDS for k in kinds):
        min_bricks = min(min_bricks, 3)
    for _ in range(200):
        kind = str(rng.choice(list(kinds or _KINDS)))
        cells = _Cells()
        builders[kind](rng, cells)
        cells.largest_piece()
        names = list(PALETTE)
        main, second, third = (names[i] for i in rng.choice(len(names), 3, replace=False))
        accent = str(rng.choice([a for a in ACCENTS if a not in (main, second)]))
        parts = sorted(set(cells.part.values()))
        colour_of = {}
        for p in parts:
            if p in ("eyes",):
                colour_of[p] = "a:" + accent
            elif p in ("horn", "spike", "beak", "feet"):
                colour_of[p] = str(rng.choice([second, third, "a:" + accent]))
            elif p in ("legs", "arms", "wings", "tail", "snout"):
                colour_of[p] = str(rng.choice([main, second], p=[0.4, 0.6]))
            else:
                colour_of[p] = main
        tiled = _tile(cells.part, colour_of, rng)
        if not (min_bricks <= len(tiled) <= max_bricks):
            continue
        if plain:
            tiled = [(b, main) for b, _ in tiled]
        bricks = []
        for b, colour in tiled:
            if not plain and colour == main and rng.random() < 0.12:  # a few off-colour bricks
                colour = str(rng.choice([second, third]))
            base = ACCENTS[colour[2:]] if colour.startswith("a:") else PALETTE[colour]
            jitter = 1.0 if plain else rng.uniform(0.93, 1.07)
            bricks.append(replace(b, rgb=tuple(float(min(1.0, v * jitter)) for v in base)))
        lo = np.array([min(b.x for b in bricks), min(b.y for b in bricks),
                       min(b.z for b in bricks) * BRICK_H], float)
        hi = np.array([max(b.x + b.w for b in bricks), max(b.y + b.d for b in bricks),
                       max(b.z + 1 for b in bricks) * BRICK_H + STUD_H], float)
        centre = 0.5 * (lo + hi)
        corners = []
        for b in bricks:
            for dx in (0, b.w):
                for dy in (0, b.d):
                    for dz in (0.0, BRICK_H + STUD_H):
                        corners.append([b.x + dx, b.y + dy, b.z * BRICK_H + dz])
        reach = np.linalg.norm(np.array(corners) - centre, axis=1).max()
        return Creature(tuple(bricks), tuple(float(v) for v in centre),
                        float(object_radius / reach), float(rng.uniform(0, 2 * math.pi)), kind)
    raise RuntimeError("could not build a creature within the brick limits")
