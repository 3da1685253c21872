"""Procedural MAD-like benchmark data: creatures built from LEGO-like bricks, ray cast.

``splatpose synth OUT --classes N`` writes N object classes in the MAD-Sim layout
(:mod:`core.datasets`), each a different creature of 15-60 bricks (boxes of brick
proportions with cylindrical studs on top) in several colours, fitted into a sphere of
radius ~0.95 around the origin, world up = +z.

The renderer is this module's own and knows nothing of Gaussians: exact ray casting of
axis-aligned boxes, vertical cylinders and spheres (vectorised in numpy: every primitive is
tested only against the rays inside its projected bounding rectangle), Lambertian shading
under fixed world-space lights plus ambient (so colour does not depend on the view), no
shadows, white background, anti-aliased by supersampling (box filter).

Cameras: training poses on a sphere (elevation rings x azimuths, like MAD-Sim's 14 x 15),
test poses drawn at random on the same sphere and elevation band, all looking at the
origin with the world's +z up. Written with :meth:`Camera.to_nerf` so that
:meth:`Camera.from_nerf` reads them back.

Defects are changes of the 3D object, never 2D pastes:

* ``Missing``: a brick is removed whose removal leaves the rest in one piece (the studs it
  covered appear); the mask is where the image differs from the intact object's render
  from the same pose (by more than ``missing_threshold``).
* ``Burrs``: one to three small blobs (spheres, sometimes a small box) of the brick's own
  material on an exposed surface; mask = pixels whose primary ray hits a blob.
* ``Stains``: a patch of changed albedo on an exposed surface (the surface points within a
  union of two to four balls centred on the surface); mask = pixels whose primary ray hits
  stained surface.

Mask pixels are those where at least half of the supersamples see the defect. A defect that
is not visible from the drawn pose (mask under ``min_defect_fraction`` of the image) is
drawn again, with a new pose. The true test poses go to ``<class>/test_poses.json`` (NeRF
format, like ``transforms.json``); ``<class>/synth.json`` records the bricks, the settings
and each test image's defect (:func:`load_creature` reads the object back). Everything is deterministic for a seed (class ``i`` uses ``numpy.random.default_rng([seed,
i])``, independent of the number of classes).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from .camera import Camera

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
DIRT = ((0.24, 0.15, 0.08), (0.07, 0.07, 0.07), (0.55, 0.26, 0.10), (0.78, 0.68, 0.32),
        (0.33, 0.45, 0.20), (0.88, 0.87, 0.82), (0.45, 0.10, 0.45))
NAMES = ("Brickling", "Studworm", "Blockhound", "Plinkbeast", "Stackroo", "Tilebird",
         "Clicklizard", "Snapmoth", "Bumpgoat", "Knobcrab", "Pegfox", "Cubeowl",
         "Slabrex", "Nubsnail", "Tenonbat", "Dowelboar", "Lugtoad", "Rivetyak",
         "Gridmole", "Pipcat")

# Lights in world space (z up): direction towards the light, intensity; plus ambient.
LIGHTS = ((np.array([0.45, -0.55, 0.70]), 0.60), (np.array([-0.65, 0.45, 0.35]), 0.28),
          (np.array([0.15, 0.35, -0.90]), 0.12))
AMBIENT = 0.32

BURR = -1  # tag of burr material (bricks are tagged with their index)


@dataclass(frozen=True)
class SynthConfig:
    """Generator settings; the defaults suit a 2-core CPU (``cpu()``), ``gpu()`` is the
    MAD-Sim-like 400 px / 210-view preset."""

    size: int = 128
    train_views: int = 105
    test_per_type: int = 10
    supersample: int = 0  # 0: 3 up to 200 px, else 2
    radius: float = 3.3
    fov_x: float = 0.6911
    elevation_deg: tuple[float, float] = (-20.0, 70.0)
    object_radius: float = 0.95
    min_defect_fraction: float = 4e-4  # of the image's pixels, at least 4 pixels
    missing_threshold: float = 0.04  # |defective - intact| (max over RGB) in [0, 1]
    types: tuple[str, ...] = ("Burrs", "Missing", "Stains")

    @staticmethod
    def cpu(**kw) -> "SynthConfig":
        return replace(SynthConfig(), **{k: v for k, v in kw.items() if v is not None})

    @staticmethod
    def gpu(**kw) -> "SynthConfig":
        base = SynthConfig(size=400, train_views=210)
        return replace(base, **{k: v for k, v in kw.items() if v is not None})

    @property
    def ss(self) -> int:
        return self.supersample or (3 if self.size <= 200 else 2)

    @property
    def min_defect_px(self) -> int:
        return max(4, round(self.min_defect_fraction * self.size * self.size))


# --- the object -------------------------------------------------------------------------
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


def _ri(rng, lo: int, hi: int) -> int:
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
    lh, L, W, H = _ri(rng, 1, 3), _ri(rng, 5, 9), _ri(rng, 2, 4), _ri(rng, 1, 2)
    c.box("body", 0, L, 0, W, lh, lh + H)
    for fx in (0, 1):
        for fy in (0, 1):
            lw, ld = _ri(rng, 1, 2), _ri(rng, 1, min(2, W))
            x = (L - lw - _ri(rng, 0, 1)) if fx else _ri(rng, 0, 1)
            y = (W - ld) if fy else 0
            c.box("legs", x, x + lw, y, y + ld, 0, lh)
    nh, ny = _ri(rng, 1, 2), _ri(rng, 0, max(0, W - 2))
    c.box("neck", L - 2, L, ny, ny + min(2, W), lh + H, lh + H + nh)
    hl, hw, hh = _ri(rng, 2, 4), _ri(rng, 2, 4), _ri(rng, 1, 2)
    hx, hy, hz = L - 2 + _ri(rng, 0, 1), ny + _ri(rng, -1, 1), lh + H + nh
    c.box("head", hx, hx + hl, hy, hy + hw, hz, hz + hh)
    sy = hy + _ri(rng, 0, hw - 1)
    c.box("snout", hx + hl, hx + hl + _ri(rng, 1, 2), sy, sy + 1, hz, hz + 1)
    for _ in range(_ri(rng, 1, 2)):  # ears / horns, often only one
        ex, ey = hx + _ri(rng, 0, hl - 1), hy + _ri(rng, 0, hw - 1)
        c.box("horn", ex, ex + 1, ey, ey + 1, hz + hh, hz + hh + _ri(rng, 1, 2))
    _tail(rng, c, -1, _ri(rng, 0, W - 1), lh + H - 1, _ri(rng, 2, 5), (-1, W))
    for _ in range(_ri(rng, 0, 3)):  # spikes on the back
        sx, sy2 = _ri(rng, 1, L - 3), _ri(rng, 0, W - 1)
        c.box("spike", sx, sx + 1, sy2, sy2 + 1, lh + H, lh + H + 1)


def _biped(rng, c: _Cells) -> None:
    lh, D, W, H = _ri(rng, 2, 3), _ri(rng, 2, 3), _ri(rng, 3, 5), _ri(rng, 2, 4)
    gap = _ri(rng, 0, 1)
    lw = max(1, (W - gap) // 2)
    for y in (0, W - lw):
        c.box("legs", 0, min(2, D), y, y + lw, 1, lh)
        c.box("feet", 0, min(2, D) + _ri(rng, 1, 2), y, y + lw, 0, 1)
    c.box("body", 0, D, 0, W, lh, lh + H)
    top = lh + H
    for side, y in ((-1, -1), (1, W)):  # arms, different on each side
        ln, az = _ri(rng, 1, 3), top - 1 - _ri(rng, 0, 1)
        ys = range(y, y + side * ln, side)
        for yy in ys:
            c.box("arms", 0, 1, yy, yy + 1, az, az + 1)
        if rng.random() < 0.6:  # a raised forearm
            yy = y + side * (ln - 1)
            c.box("arms", 0, 1, yy, yy + 1, az + 1, az + 1 + _ri(rng, 1, 2))
    hw, hd, hh = _ri(rng, 2, 3), _ri(rng, 2, 3), _ri(rng, 1, 2)
    hy = _ri(rng, 0, max(0, W - hw))
    c.box("head", 0, hd, hy, hy + hw, top, top + hh)
    for y in sorted({hy, hy + hw - 1}):  # eyes
        c.box("eyes", hd, hd + 1, y, y + 1, top + hh - 1, top + hh)
    if rng.random() < 0.6:
        ex = _ri(rng, 0, hd - 1)
        c.box("horn", ex, ex + 1, hy + _ri(rng, 0, hw - 1), hy + hw, top + hh, top + hh + 1)
    if rng.random() < 0.5:
        _tail(rng, c, -1, _ri(rng, 1, W - 2), lh, _ri(rng, 1, 4), (0, W - 1))


def _bird(rng, c: _Cells) -> None:
    lh, L, W, H = _ri(rng, 2, 3), _ri(rng, 4, 6), _ri(rng, 2, 3), _ri(rng, 1, 2)
    for y in (0, W - 1):
        x = _ri(rng, 1, 2)
        c.box("legs", x, x + 1, y, y + 1, 0, lh)
        c.box("feet", x, x + 2, y, y + 1, 0, 1)
    c.box("body", 0, L, 0, W, lh, lh + H)
    wz = lh + H - 1
    for side, y0 in ((-1, -1), (1, W)):  # wings, asymmetric span and height
        span, wl = _ri(rng, 2, 4), _ri(rng, 2, L - 1)
        x0 = _ri(rng, 0, L - wl)
        lift = int(rng.random() < 0.5)
        for k in range(span):
            yy, z = y0 + side * k, wz + lift * (k // 2)
            z_lo = wz + lift * ((k - 1) // 2) if k else z  # overlap the previous segment
            c.box("wings", x0, x0 + max(1, wl - k // 2), yy, yy + 1, min(z, z_lo), z + 1)
    nx = L - 1
    c.box("neck", nx, nx + 1, 0, W, lh + H, lh + H + 1)
    hd = _ri(rng, 2, 3)
    c.box("head", nx - 1, nx - 1 + hd, 0, W, lh + H + 1, lh + H + 2)
    by = _ri(rng, 0, W - 1)
    c.box("beak", nx - 1 + hd, nx + hd + _ri(rng, 0, 1), by, by + 1, lh + H + 1, lh + H + 2)
    for k in range(_ri(rng, 1, 3)):  # tail fan, rising
        c.box("tail", -1 - k, -k, _ri(rng, 0, W - 1), W, lh + H - 1, lh + H + k)


def _crawler(rng, c: _Cells) -> None:
    n, y, z = _ri(rng, 4, 7), 0, 1
    w = _ri(rng, 2, 3)
    for k in range(n):  # body segments wandering sideways and up and down
        x, z_prev = 2 * k, z
        if k:
            y += _ri(rng, -1, 1)
            z = int(np.clip(z + _ri(rng, -1, 1), 1, 3))
        # reach down to the previous segment's layer, so that the two touch
        c.box("body", x, x + 2, y, y + w, min(z, z_prev), max(z, z_prev) + 1 + int(k % 3 == 1))
        if k % 2 == 0:
            c.box("legs", x, x + 1, y - 1, y, 0, z + 1)
            c.box("legs", x + 1, x + 2, y + w, y + w + 1, 0, z + 1)
    hx = 2 * n
    c.box("head", hx, hx + _ri(rng, 2, 3), y - 1, y + w + 1, z, z + 2)
    c.box("eyes", hx + 1, hx + 2, y - 1, y, z + 2, z + 3)
    if rng.random() < 0.7:
        c.box("horn", hx, hx + 1, y + w, y + w + 1, z + 2, z + 3 + _ri(rng, 0, 1))
    c.box("tail", -2, 0, 0, 1, 1, 2)


_KINDS = {"quadruped": _quadruped, "biped": _biped, "bird": _bird, "crawler": _crawler}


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
                  min_bricks: int = 15, max_bricks: int = 60) -> Creature:
    """A random brick creature (quadruped, biped, bird or crawler) of 15-60 bricks."""
    for _ in range(200):
        kind = str(rng.choice(list(_KINDS)))
        cells = _Cells()
        _KINDS[kind](rng, cells)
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
        bricks = []
        for b, colour in tiled:
            if colour == main and rng.random() < 0.12:  # a few off-colour bricks
                colour = str(rng.choice([second, third]))
            base = ACCENTS[colour[2:]] if colour.startswith("a:") else PALETTE[colour]
            jitter = rng.uniform(0.93, 1.07)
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


# --- defects ----------------------------------------------------------------------------
@dataclass
class Defect:
    """A 3D change of the creature. ``kind`` is Burrs, Missing or Stains."""

    kind: str
    removed: tuple[int, ...] = ()  # Missing: brick indices
    spheres: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))  # [S, 4] xyz r
    boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))  # [B, 6] lo hi
    rgb: tuple[float, float, float] = (0.0, 0.0, 0.0)  # burr or stain colour
    stain: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))  # [K, 4] xyz r

    def describe(self) -> dict:
        d = {"type": self.kind}
        if self.removed:
            d["removed_bricks"] = list(self.removed)
        for k in ("spheres", "boxes", "stain"):
            a = getattr(self, k)
            if len(a):
                d[k] = np.round(a, 5).tolist()
        if self.kind != "Missing":
            d["rgb"] = [round(v, 4) for v in self.rgb]
        return d


@dataclass
class Scene:
    """Primitives in object space (axis-aligned), with albedo and a tag (brick index, or
    :data:`BURR`); ``rotation`` maps object to world."""

    boxes: np.ndarray  # [B, 6] lo xyz, hi xyz
    box_rgb: np.ndarray  # [B, 3]
    box_tag: np.ndarray  # [B]
    cyls: np.ndarray  # [C, 5] cx, cy, z0, z1, r (axis +z)
    cyl_rgb: np.ndarray
    cyl_tag: np.ndarray
    spheres: np.ndarray  # [S, 4] cx, cy, cz, r
    sph_rgb: np.ndarray
    sph_tag: np.ndarray
    stain: np.ndarray  # [K, 4] balls whose surface points take stain_rgb
    stain_rgb: np.ndarray  # [3]
    rotation: np.ndarray  # [3, 3]


@lru_cache(maxsize=16)
def _brick_scene(creature: Creature, removed: tuple[int, ...] = ()) -> Scene:
    """The bricks and their uncovered studs (cached: a class renders its object ~200 times;
    callers get copies)."""
    keep = [(i, b) for i, b in enumerate(creature.bricks) if i not in set(removed)]
    occ = {c for _, b in keep for c in b.cells()}
    boxes, box_rgb, box_tag, studs, cyl_rgb, cyl_tag = [], [], [], [], [], []
    for i, b in keep:
        boxes.append([b.x, b.y, b.z, b.x + b.w, b.y + b.d, b.z + 1])
        box_rgb.append(b.rgb)
        box_tag.append(i)
        for x, y, z in b.cells():
            if (x, y, z + 1) not in occ:  # a covered stud is hidden inside the brick above
                studs.append([x + 0.5, y + 0.5, z + 1])
                cyl_rgb.append(b.rgb)
                cyl_tag.append(i)
    boxes = np.asarray(boxes, float).reshape(-1, 6)
    boxes = np.concatenate([creature.to_object(boxes[:, :3]), creature.to_object(boxes[:, 3:])], 1)
    c = creature.to_object(np.asarray(studs, float).reshape(-1, 3))
    s = creature.scale
    cyls = np.stack([c[:, 0], c[:, 1], c[:, 2], c[:, 2] + STUD_H * s,
                     np.full(len(c), STUD_R * s)], 1)
    f = lambda a, n: np.asarray(a, float).reshape(-1, n)  # noqa: E731
    return Scene(boxes, f(box_rgb, 3), np.asarray(box_tag, int), cyls, f(cyl_rgb, 3),
                 np.asarray(cyl_tag, int), np.zeros((0, 4)), np.zeros((0, 3)),
                 np.zeros(0, int), np.zeros((0, 4)), np.zeros(3), creature.rotation)


def build_scene(creature: Creature, defect: Defect | None = None) -> Scene:
    """The creature's primitives in object space, with ``defect`` applied."""
    base = _brick_scene(creature, tuple(sorted(defect.removed)) if defect else ())
    sc = Scene(**{k: np.array(v, copy=True) for k, v in vars(base).items()})
    if defect is None:
        return sc
    if len(defect.boxes):
        n = len(defect.boxes)
        sc.boxes = np.concatenate([sc.boxes, np.asarray(defect.boxes, float)])
        sc.box_rgb = np.concatenate([sc.box_rgb, np.tile(defect.rgb, (n, 1))])
        sc.box_tag = np.concatenate([sc.box_tag, np.full(n, BURR, int)])
    if len(defect.spheres):
        sc.spheres = np.asarray(defect.spheres, float).reshape(-1, 4)
        sc.sph_rgb = np.tile(defect.rgb, (len(sc.spheres), 1))
        sc.sph_tag = np.full(len(sc.spheres), BURR, int)
    if len(defect.stain):
        sc.stain, sc.stain_rgb = np.asarray(defect.stain, float), np.asarray(defect.rgb, float)
    return sc


def _surface_points(scene: Scene, rng, n: int = 256):
    """Random points on exposed brick faces (area-weighted): points [n, 3], normals, tags."""
    bricks = scene.box_tag >= 0
    lo, hi, tags = scene.boxes[bricks, :3], scene.boxes[bricks, 3:], scene.box_tag[bricks]
    ext = hi - lo
    # faces: axis a, sign s; area = product of the other two extents
    area = np.stack([ext[:, 1] * ext[:, 2], ext[:, 0] * ext[:, 2], ext[:, 0] * ext[:, 1]], 1)
    area = np.repeat(area, 2, axis=1)  # [B, 6]: (x-, x+, y-, y+, z-, z+)
    p = area.ravel() / area.sum()
    pick = rng.choice(p.size, n, p=p)
    bi, face = pick // 6, pick % 6
    axis, sign = face // 2, face % 2
    pts = lo[bi] + rng.random((n, 3)) * ext[bi]
    pts[np.arange(n), axis] = np.where(sign == 1, hi[bi, axis], lo[bi, axis])
    nrm = np.zeros((n, 3))
    nrm[np.arange(n), axis] = np.where(sign == 1, 1.0, -1.0)
    probe = pts + 1e-4 * nrm
    inside = ((probe[:, None, :] > lo[None] ) & (probe[:, None, :] < hi[None])).all(-1).any(1)
    if len(scene.cyls):
        c = scene.cyls
        dxy = np.linalg.norm(probe[:, None, :2] - c[None, :, :2], axis=-1)
        inside |= ((dxy < c[None, :, 4] * 1.6) & (probe[:, None, 2] >= c[None, :, 2] - 1e-6)
                   & (probe[:, None, 2] < c[None, :, 3])).any(1)
    ok = ~inside
    return pts[ok], nrm[ok], tags[bi[ok]]


def _tangents(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    t1 = np.cross(n, a)
    t1 /= np.linalg.norm(t1)
    return t1, np.cross(n, t1)


def draw_defect(kind: str, creature: Creature, rng: np.random.Generator,
                facing: Camera | None = None) -> Defect:
    """A random 3D defect of ``kind`` on ``creature``. With ``facing``, Burrs and Stains go
    on a surface that faces that camera (it may still be hidden: the caller checks)."""
    s = creature.scale
    if kind == "Missing":
        return Defect(kind, removed=(int(rng.choice(creature.removable())),))
    scene = build_scene(creature)
    eye = None
    if facing is not None:  # the camera centre in object space
        eye = creature.rotation.T @ facing.center.double().numpy()
    for _ in range(100):
        pts, nrm, tags = _surface_points(scene, rng)
        if eye is not None:
            front = ((eye - pts) * nrm).sum(1) > 0
            pts, nrm, tags = pts[front], nrm[front], tags[front]
        if len(pts):
            break
    else:  # pragma: no cover - a closed object always has exposed faces
        raise RuntimeError("no exposed surface found")
    p, n, tag = pts[0], nrm[0], int(tags[0])
    t1, t2 = _tangents(n)
    base = np.asarray(creature.bricks[tag].rgb)
    if kind == "Burrs":
        spheres, boxes = [], []
        r0 = rng.uniform(0.40, 0.70) * s
        for k in range(_ri(rng, 1, 3)):
            r = r0 * (1.0 if k == 0 else rng.uniform(0.5, 0.85))
            off = np.zeros(3) if k == 0 else (rng.uniform(-0.9, 0.9) * t1
                                              + rng.uniform(-0.9, 0.9) * t2) * r0
            c = p + off + n * rng.uniform(0.1, 0.4) * r
            if k == 0 and rng.random() < 0.3:  # a small box of flash instead of a blob
                half = rng.uniform(0.55, 0.9, 3) * r
                boxes.append(np.concatenate([c - half, c + half]))
            else:
                spheres.append([*c, r])
        rgb = np.clip(base * rng.uniform(0.92, 1.08), 0, 1)
        return Defect(kind, spheres=np.asarray(spheres, float).reshape(-1, 4),
                      boxes=np.asarray(boxes, float).reshape(-1, 6), rgb=tuple(map(float, rgb)))
    if kind == "Stains":
        R = rng.uniform(0.45, 0.85) * s
        balls = [[*p, R]]
        for _ in range(_ri(rng, 1, 3)):
            off = (rng.uniform(-0.8, 0.8) * t1 + rng.uniform(-0.8, 0.8) * t2) * R
            balls.append([*(p + off), R * rng.uniform(0.45, 0.8)])
        for _ in range(20):
            dirt = np.asarray(DIRT[int(rng.integers(len(DIRT)))])
            mix = rng.uniform(0.6, 0.85)
            rgb = (1 - mix) * base + mix * dirt
            if np.abs(rgb - base).max() > 0.22:
                break
        return Defect(kind, stain=np.asarray(balls, float), rgb=tuple(map(float, rgb)))
    raise ValueError(f"unknown defect kind {kind!r}")


# --- the renderer -----------------------------------------------------------------------
@dataclass
class Render:
    rgb: np.ndarray  # [H, W, 3] float in [0, 1]
    alpha: np.ndarray  # [H, W] fraction of supersamples that hit the object
    defect: np.ndarray  # [H, W] fraction of supersamples that hit defect material


def _pairs(rects: np.ndarray, width: int):
    """(primitive, pixel) pairs for every pixel in each primitive's ``[x0, x1) x [y0, y1)``."""
    w = rects[:, 1] - rects[:, 0]
    h = rects[:, 3] - rects[:, 2]
    area = np.maximum(w, 0) * np.maximum(h, 0)
    prim = np.repeat(np.arange(len(rects)), area)
    start = np.repeat(np.cumsum(area) - area, area)
    local = np.arange(prim.size) - start
    wp = w[prim]
    px = rects[prim, 0] + local % wp
    py = rects[prim, 2] + local // wp
    return prim, py * width + px


def _rects(corners_obj: np.ndarray, R: np.ndarray, w2c: np.ndarray, K: np.ndarray,
           W: int, H: int) -> np.ndarray:
    """Pixel rectangles covering the projection of each primitive's bounding box."""
    cam = corners_obj @ (w2c[:3, :3] @ R).T + w2c[:3, 3]  # [P, 8, 3]
    z = cam[..., 2]
    if np.any(z <= 1e-6):  # a box behind the camera: test it against every pixel
        bad = (z <= 1e-6).any(1)
    else:
        bad = np.zeros(len(cam), bool)
    z = np.maximum(z, 1e-6)
    u = K[0, 0] * cam[..., 0] / z + K[0, 2]
    v = K[1, 1] * cam[..., 1] / z + K[1, 2]
    r = np.stack([np.floor(u.min(1) - 0.5), np.ceil(u.max(1) - 0.5) + 1,
                  np.floor(v.min(1) - 0.5), np.ceil(v.max(1) - 0.5) + 1], 1)
    r[bad] = [0, W, 0, H]
    r[:, :2] = np.clip(r[:, :2], 0, W)
    r[:, 2:] = np.clip(r[:, 2:], 0, H)
    return r.astype(np.int64)


def _box_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    sel = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], float)
    return lo[:, None, :] + sel[None] * (hi - lo)[:, None, :]


def _min3(a, b, c):
    return np.minimum(np.minimum(a, b), c)


def _max3(a, b, c):
    return np.maximum(np.maximum(a, b), c)


def _hit_boxes(B, prim, o, d):
    """Slab test of rays ``d`` (3 columns) from ``o`` against boxes ``B[prim]``."""
    mn, mx = [], []
    for a in range(3):
        inv = 1.0 / d[a]
        t0 = (B[prim, a] - o[a]) * inv
        t1 = (B[prim, a + 3] - o[a]) * inv
        mn.append(np.minimum(t0, t1))
        mx.append(np.maximum(t0, t1))
    tn, tf = _max3(*mn), _min3(*mx)
    ok = (tn <= tf) & (tn > 1e-6)
    tn = tn[ok]
    axis = np.where(mn[0][ok] == tn, 0, np.where(mn[1][ok] == tn, 1, 2))
    n = np.zeros((3, tn.size), np.float32)
    for a in range(3):
        sel = axis == a
        n[a, sel] = -np.sign(d[a][ok][sel])
    return ok, tn, n


def _hit_cylinders(C, prim, o, d):
    """Vertical cylinders ``C[prim]`` (cx, cy, z0, z1, r): side, top and bottom caps."""
    cx, cy, z0, z1, r = (C[prim, k] for k in range(5))
    ox, oy = o[0] - cx, o[1] - cy
    a = d[0] * d[0] + d[1] * d[1]
    b = ox * d[0] + oy * d[1]
    c = ox * ox + oy * oy - r * r
    disc = b * b - a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        ts = (-b - np.sqrt(np.maximum(disc, 0))) / a
        zs = o[2] + ts * d[2]
        ts = np.where((disc >= 0) & (a > 1e-12) & (zs >= z0) & (zs <= z1) & (ts > 1e-6),
                      ts, np.inf)
        caps = []
        for zc in (z1, z0):
            tc = (zc - o[2]) / d[2]
            qx, qy = ox + tc * d[0], oy + tc * d[1]
            caps.append(np.where((qx * qx + qy * qy <= r * r) & (tc > 1e-6), tc, np.inf))
    t = _min3(ts, *caps)
    ok = np.isfinite(t)
    t = t[ok]
    side, top = ts[ok] == t, caps[0][ok] == t
    n = np.zeros((3, t.size), np.float32)
    n[0] = np.where(side, (ox[ok] + t * d[0][ok]) / r[ok], 0.0)
    n[1] = np.where(side, (oy[ok] + t * d[1][ok]) / r[ok], 0.0)
    n[2] = np.where(side, 0.0, np.where(top, 1.0, -1.0))
    return ok, t, n


def _hit_spheres(S, prim, o, d):
    ox, oy, oz = (o[k] - S[prim, k] for k in range(3))
    r = S[prim, 3]
    b = ox * d[0] + oy * d[1] + oz * d[2]
    disc = b * b - (ox * ox + oy * oy + oz * oz - r * r)
    t = -b - np.sqrt(np.maximum(disc, 0))
    ok = (disc >= 0) & (t > 1e-6)
    t, r = t[ok], r[ok]
    n = np.stack([(ox[ok] + t * d[0][ok]) / r, (oy[ok] + t * d[1][ok]) / r,
                  (oz[ok] + t * d[2][ok]) / r])
    return ok, t, n


def render(scene: Scene, camera: Camera, ss: int = 3) -> Render:
    """Ray cast ``scene`` from ``camera`` with ``ss x ss`` supersamples per pixel.

    Each primitive is tested only against the supersamples inside the bounding rectangle
    of its projected bounding box; the nearest hit per supersample wins."""
    W, H = camera.width * ss, camera.height * ss
    cam = camera.scaled(W, H)
    w2c = cam.world_to_cam.double().cpu().numpy()
    c2w = np.linalg.inv(w2c)
    K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1]])
    R = scene.rotation
    # rays in object space: a shared origin o, directions computed for the pixels needed
    M = (R.T @ c2w[:3, :3]).astype(np.float32)  # camera -> object rotation
    o = (R.T @ c2w[:3, 3]).astype(np.float32)
    f32 = np.float32

    def rays(pix: np.ndarray) -> list[np.ndarray]:  # normalised directions, 3 columns
        x = ((pix % W).astype(f32) + f32(0.5 - cam.cx)) * f32(1.0 / cam.fx)
        y = ((pix // W).astype(f32) + f32(0.5 - cam.cy)) * f32(1.0 / cam.fy)
        d = [x * M[k, 0] + y * M[k, 1] + M[k, 2] for k in range(3)]
        inv = 1.0 / np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        return [np.where(np.abs(c * inv) < 1e-9, f32(1e-9), c * inv) for c in d]

    groups = []  # (primitives [P, k] float32, their bounding boxes lo, hi, hit function)
    if len(scene.boxes):
        B = scene.boxes
        groups.append((B, B[:, :3], B[:, 3:], _hit_boxes))
    if len(scene.cyls):
        C = scene.cyls
        groups.append((C, np.stack([C[:, 0] - C[:, 4], C[:, 1] - C[:, 4], C[:, 2]], 1),
                       np.stack([C[:, 0] + C[:, 4], C[:, 1] + C[:, 4], C[:, 3]], 1),
                       _hit_cylinders))
    if len(scene.spheres):
        S = scene.spheres
        groups.append((S, S[:, :3] - S[:, 3:], S[:, :3] + S[:, 3:], _hit_spheres))
    hits_t, hits_pix, hits_n, hits_id = [], [], [], []
    offset = 0
    for prims, lo, hi, hit_fn in groups:
        prim, pix = _pairs(_rects(_box_corners(lo, hi), R, w2c, K, W, H), W)
        ok, t, n = hit_fn(prims.astype(f32), prim, o, rays(pix))
        hits_t.append(t), hits_pix.append(pix[ok]), hits_n.append(n)
        hits_id.append(prim[ok] + offset)
        offset += len(prims)

    rgb = np.ones((H * W, 3), f32)
    hit = np.zeros(H * W, f32)
    dfx = np.zeros(H * W, f32)
    if hits_t:
        t = np.concatenate(hits_t)
        pix = np.concatenate(hits_pix)
        nrm = np.concatenate(hits_n, axis=1)
        pid = np.concatenate(hits_id)
        order = np.lexsort((t, pix))
        pix_s = pix[order]
        first = order[np.r_[True, pix_s[1:] != pix_s[:-1]]]
        t, pix, nrm, pid = t[first], pix[first], nrm[:, first], pid[first]
        albedo = np.concatenate([scene.box_rgb, scene.cyl_rgb, scene.sph_rgb])[pid]
        tag = np.concatenate([scene.box_tag, scene.cyl_tag, scene.sph_tag])[pid]
        bad = tag == BURR
        if len(scene.stain):
            d = rays(pix)
            stained = np.zeros(len(t), bool)
            for cx, cy, cz, r in scene.stain:
                px, py, pz = o[0] + t * d[0] - cx, o[1] + t * d[1] - cy, o[2] + t * d[2] - cz
                stained |= px * px + py * py + pz * pz < r * r
            stained &= ~bad
            albedo = np.where(stained[:, None], scene.stain_rgb[None], albedo)
            bad = bad | stained
        nw = R @ nrm  # world-space normals [3, n]
        shade = np.full(len(t), AMBIENT, f32)
        for ldir, power in LIGHTS:
            shade += power * np.maximum(0.0, (ldir / np.linalg.norm(ldir)) @ nw)
        rgb[pix] = np.clip(albedo * shade[:, None], 0.0, 1.0)
        hit[pix] = 1.0
        dfx[pix] = bad

    def down(a: np.ndarray) -> np.ndarray:  # box filter over each pixel's supersamples
        a = a.reshape(H, W, -1)
        if ss > 1:  # INTER_AREA with an integer factor is the exact block mean
            a = cv2.resize(a, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
        return a.reshape(camera.height, camera.width, -1).astype(np.float64)

    return Render(down(rgb), down(hit)[..., 0], down(dfx)[..., 0])


# --- cameras ----------------------------------------------------------------------------
def rings_for(n_views: int) -> tuple[int, int]:
    """(elevation rings, azimuths) with a product close to ``n_views`` (15 azimuths as in
    MAD-Sim when there are 30 views or more)."""
    if n_views < 1:
        raise ValueError("need at least one training view")
    az = 15 if n_views >= 30 else max(1, round(math.sqrt(2 * n_views)))
    return max(1, round(n_views / az)), az


def camera_at(elevation: float, azimuth: float, config: SynthConfig) -> Camera:
    """A camera on the sphere (angles in radians) looking at the origin, world +z up."""
    ce = math.cos(elevation)
    eye = config.radius * np.array([ce * math.cos(azimuth), ce * math.sin(azimuth),
                                    math.sin(elevation)])
    return Camera.look_at(eye.tolist(), [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], config.fov_x,
                          config.size, config.size)


def training_cameras(config: SynthConfig) -> list[Camera]:
    rings, az = rings_for(config.train_views)
    e0, e1 = (math.radians(e) for e in config.elevation_deg)
    elevations = np.linspace(e0, e1, rings) if rings > 1 else [0.5 * (e0 + e1)]
    return [camera_at(float(e), 2 * math.pi * k / az, config)
            for e in elevations for k in range(az)]


def random_camera(rng: np.random.Generator, config: SynthConfig) -> Camera:
    """A camera at a random direction (uniform on the sphere's elevation band)."""
    e0, e1 = (math.radians(e) for e in config.elevation_deg)
    elevation = math.asin(rng.uniform(math.sin(e0), math.sin(e1)))
    return camera_at(elevation, rng.uniform(0.0, 2 * math.pi), config)


# --- writing a class --------------------------------------------------------------------
def _png(path: Path, rgb: np.ndarray) -> None:
    img = (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img[:, :, ::-1] if img.ndim == 3 else img):
        raise OSError(f"could not write {path}")


def _frame(file_path: str, cam: Camera) -> dict:
    return {"file_path": file_path,
            "transform_matrix": [[float(x) for x in row] for row in cam.to_nerf().tolist()]}


def _write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=1) + "\n")


def class_name(index: int) -> str:
    return f"{index:02d}{NAMES[index % len(NAMES)]}"


def generate_class(out: str | Path, index: int, seed: int = 0,
                   config: SynthConfig | None = None, overwrite: bool = False) -> Path:
    """Write class ``index`` (its object from ``seed``) under ``out``; returns its folder."""
    config = config or SynthConfig()
    root = Path(out) / class_name(index)
    if root.exists() and any(root.iterdir()):
        if not overwrite:
            raise FileExistsError(f"{root} exists and is not empty (use overwrite)")
        shutil.rmtree(root)
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng([seed, index])
    creature = make_creature(rng, config.object_radius)
    intact = build_scene(creature)
    ss = config.ss

    frames = []
    for i, cam in enumerate(training_cameras(config)):
        _png(root / "train" / "good" / f"{i}.png", render(intact, cam, ss).rgb)
        frames.append(_frame(f"train/good/{i}.png", cam))
    _write_json(root / "transforms.json", {"camera_angle_x": config.fov_x, "frames": frames})

    test_frames, defects = [], {}
    for n in range(config.test_per_type):
        cam = random_camera(rng, config)
        name = f"test/good/{n}.png"
        _png(root / name, render(intact, cam, ss).rgb)
        test_frames.append(_frame(name, cam))
    for kind in config.types:
        for n in range(config.test_per_type):
            for attempt in range(200):
                cam = random_camera(rng, config)
                defect = draw_defect(kind, creature, rng, facing=cam)
                out = render(build_scene(creature, defect), cam, ss)
                if kind == "Missing":
                    ref = render(intact, cam, ss)
                    mask = np.abs(out.rgb - ref.rgb).max(-1) > config.missing_threshold
                else:
                    mask = out.defect >= 0.5
                if mask.sum() >= config.min_defect_px:
                    break
            else:  # pragma: no cover
                raise RuntimeError(f"{root}: no visible {kind} defect after 200 draws")
            name = f"test/{kind}/{n}.png"
            _png(root / name, out.rgb)
            _png(root / "ground_truth" / kind / f"{n}_mask.png", mask.astype(np.float64))
            test_frames.append(_frame(name, cam))
            defects[name] = {**defect.describe(), "attempts": attempt + 1,
                             "mask_pixels": int(mask.sum())}
    _write_json(root / "test_poses.json", {"camera_angle_x": config.fov_x, "frames": test_frames})
    cfg = asdict(config)
    _write_json(root / "synth.json", {
        "generator": "core.synth", "seed": seed, "class_index": index, "config": cfg,
        "kind": creature.kind, "scale": creature.scale, "yaw": creature.yaw,
        "centre": creature.centre,
        "bricks": [[b.x, b.y, b.z, b.w, b.d, list(b.rgb)] for b in creature.bricks],
        "defects": defects})
    return root


def load_creature(class_dir: str | Path) -> Creature:
    """The intact creature of a generated class, from its ``synth.json``."""
    meta = json.loads((Path(class_dir) / "synth.json").read_text())
    bricks = tuple(Brick(x, y, z, w, d, tuple(rgb)) for x, y, z, w, d, rgb in meta["bricks"])
    return Creature(bricks, tuple(meta["centre"]), meta["scale"], meta["yaw"], meta["kind"])


def generate(out: str | Path, classes: int = 3, seed: int = 0,
             config: SynthConfig | None = None, overwrite: bool = False,
             progress=print) -> list[Path]:
    config = config or SynthConfig()
    dirs = []
    for i in range(classes):
        t0 = time.perf_counter()
        d = generate_class(out, i, seed, config, overwrite)
        dirs.append(d)
        if progress:
            meta = json.loads((d / "synth.json").read_text())
            progress(f"[{i + 1}/{classes}] {d.name}: {meta['kind']}, {len(meta['bricks'])} "
                     f"bricks, {len(training_cameras(config))} train + "
                     f"{config.test_per_type * (1 + len(config.types))} test images at "
                     f"{config.size} px in {time.perf_counter() - t0:.1f} s")
    return dirs


# --- command line: ``splatpose synth OUT`` ----------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("out", help="output folder (one MAD-Sim class folder per class)")
    p.add_argument("--classes", type=int, default=3)
    p.add_argument("--preset", choices=["cpu", "gpu"], default="cpu",
                   help="cpu: 128 px, 105 views; gpu: 400 px, 210 views (14 x 15)")
    p.add_argument("--size", type=int, default=None, help="image size in pixels")
    p.add_argument("--train-views", type=int, default=None,
                   help="about this many training views (rings x azimuths)")
    p.add_argument("--test-per-type", type=int, default=None,
                   help="test images per defect type, and as many good ones")
    p.add_argument("--supersample", type=int, default=None, help="supersamples per axis")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--overwrite", action="store_true", help="replace existing class folders")


def run(args: argparse.Namespace) -> int:
    make = SynthConfig.gpu if args.preset == "gpu" else SynthConfig.cpu
    config = make(size=args.size, train_views=args.train_views,
                  test_per_type=args.test_per_type, supersample=args.supersample)
    try:
        generate(args.out, args.classes, args.seed, config, args.overwrite,
                 progress=lambda s: print(s, flush=True))
    except FileExistsError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0
