"""Defects as changes of the 3D object (never 2D pastes), and the scene of primitives the
ray caster draws: Missing (a brick removed), Burrs (blobs of the brick's material on an
exposed surface), Stains (a patch of changed albedo)."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from ..geometry.camera import Camera
from .creature import BURR, STUD_H, STUD_R, Creature, random_int

DIRT = ((0.24, 0.15, 0.08), (0.07, 0.07, 0.07), (0.55, 0.26, 0.10), (0.78, 0.68, 0.32),
        (0.33, 0.45, 0.20), (0.88, 0.87, 0.82), (0.45, 0.10, 0.45))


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
def brick_scene(creature: Creature, removed: tuple[int, ...] = ()) -> Scene:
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
    base = brick_scene(creature, tuple(sorted(defect.removed)) if defect else ())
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


def surface_points(scene: Scene, rng, n: int = 256):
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
        pts, nrm, tags = surface_points(scene, rng)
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
        r0 = rng.uniform(0.30, 0.75) * s
        for k in range(random_int(rng, 1, 3)):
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
        R = rng.uniform(0.35, 0.90) * s
        balls = [[*p, R]]
        for _ in range(random_int(rng, 1, 3)):
            off = (rng.uniform(-0.8, 0.8) * t1 + rng.uniform(-0.8, 0.8) * t2) * R
            balls.append([*(p + off), R * rng.uniform(0.45, 0.8)])
        for _ in range(20):
            dirt = np.asarray(DIRT[int(rng.integers(len(DIRT)))])
            mix = rng.uniform(0.4, 0.85)
            rgb = (1 - mix) * base + mix * dirt
            if np.abs(rgb - base).max() > 0.16:
                break
        return Defect(kind, stain=np.asarray(balls, float), rgb=tuple(map(float, rgb)))
    raise ValueError(f"unknown defect kind {kind!r}")
