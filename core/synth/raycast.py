"""The generator's own renderer, which knows nothing of Gaussians: exact ray casting of
axis-aligned boxes, vertical cylinders and spheres (vectorised in numpy: every primitive is
tested only against the rays inside its projected bounding rectangle), Lambertian shading
under the class's world-space lights plus ambient and an optional albedo grain
(:mod:`core.synth.look`; colour does not depend on the view), no shadows, white background,
anti-aliased by supersampling (box filter)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..geometry.camera import Camera
from .creature import BURR
from .defects import Scene
from .look import Look


@dataclass
class RayImage:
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


def ray_cast(scene: Scene, camera: Camera, ss: int = 3, look: Look | None = None) -> RayImage:
    """Ray cast ``scene`` from ``camera`` with ``ss x ss`` supersamples per pixel, lit and
    textured by ``look`` (default: the first generator's rig, plain surfaces).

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
        look = look or Look()
        d = rays(pix) if len(scene.stain) or look.grain else None
        if len(scene.stain):
            stained = np.zeros(len(t), bool)
            for cx, cy, cz, r in scene.stain:
                px, py, pz = o[0] + t * d[0] - cx, o[1] + t * d[1] - cy, o[2] + t * d[2] - cz
                stained |= px * px + py * py + pz * pz < r * r
            stained &= ~bad
            albedo = np.where(stained[:, None], scene.stain_rgb[None], albedo)
            bad = bad | stained
        grain = None if d is None else look.albedo_factor([o[k] + t * d[k] for k in range(3)])
        if grain is not None:
            albedo = albedo * grain[:, None]
        shade = look.shade(R @ nrm)  # world-space normals [3, n]
        rgb[pix] = np.clip(albedo * shade[:, None], 0.0, 1.0)
        hit[pix] = 1.0
        dfx[pix] = bad

    def down(a: np.ndarray) -> np.ndarray:  # box filter over each pixel's supersamples
        a = a.reshape(H, W, -1)
        if ss > 1:  # INTER_AREA with an integer factor is the exact block mean
            a = cv2.resize(a, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
        return a.reshape(camera.height, camera.width, -1).astype(np.float64)

    return RayImage(down(rgb), down(hit)[..., 0], down(dfx)[..., 0])
