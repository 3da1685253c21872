"""The procedural MAD-like generator: renderer against closed forms, objects, defects, files."""

import hashlib
import json
import math
from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch

from core.geometry import Camera
from core.synth import (
    Scene,
    SynthConfig,
    build_scene,
    class_name,
    draw_defect,
    generate_class,
    load_creature,
    load_look,
    make_creature,
    ray_cast,
    rings_for,
    training_cameras,
)
from core.synth.creature import BURR
from core.synth.look import AMBIENT, LIGHTS, Look, draw_look

TINY = SynthConfig(size=40, train_views=8, test_per_type=2)


@pytest.fixture(scope="module")
def tiny_class(tmp_path_factory):
    return generate_class(tmp_path_factory.mktemp("synth"), 0, seed=7, config=TINY)


def _scene(boxes=(), cyls=(), spheres=(), rgb=(0.8, 0.2, 0.1)) -> Scene:
    f = lambda a, n: np.asarray(a, float).reshape(-1, n)  # noqa: E731
    b, c, s = f(boxes, 6), f(cyls, 5), f(spheres, 4)
    return Scene(b, np.tile(rgb, (len(b), 1)), np.zeros(len(b), int),
                 c, np.tile(rgb, (len(c), 1)), np.zeros(len(c), int),
                 s, np.tile(rgb, (len(s), 1)), np.full(len(s), BURR, int),
                 np.zeros((0, 4)), np.zeros(3), np.eye(3))


def _shade(normal, rgb):
    n = np.asarray(normal, float)
    light = AMBIENT + sum(p * max(0.0, n @ (np.asarray(d) / np.linalg.norm(d))) for d, p in LIGHTS)
    return np.clip(np.asarray(rgb) * light, 0, 1)


def test_box_silhouette_and_flat_shading_match_closed_form():
    # camera on -y looking at a cube of side 1: the front face (normal -y) is a square
    cam = Camera.look_at([0, -4, 0], [0, 0, 0], [0, 0, 1], 0.6, 96, 96)
    out = ray_cast(_scene(boxes=[[-0.5, -0.5, -0.5, 0.5, 0.5, 0.5]]), cam, ss=4)
    side = cam.fx * 1.0 / 3.5  # the front face lies at depth 3.5
    assert abs(out.alpha.sum() - side ** 2) < 2 * 2 * side  # within a 1-pixel border
    centre = out.rgb[48, 48]
    assert np.allclose(centre, _shade([0, -1, 0], (0.8, 0.2, 0.1)), atol=1e-5)
    assert np.allclose(out.rgb[2, 2], 1.0)  # white background
    assert np.allclose(out.defect, 0.0)


def test_sphere_and_stud_areas_match_closed_form():
    cam = Camera.look_at([0, 0, 5], [0, 0, 0], [0, 1, 0], 0.5, 120, 120)  # from above
    sphere = ray_cast(_scene(spheres=[[0, 0, 0, 0.6]]), cam, ss=4)
    # a sphere of radius r at distance D projects to a circle of angular radius asin(r/D)
    rad = cam.fx * math.tan(math.asin(0.6 / 5))
    assert abs(sphere.alpha.sum() / (math.pi * rad ** 2) - 1) < 0.03
    assert np.allclose(sphere.defect, sphere.alpha)  # sphere = burr material
    assert np.allclose(sphere.rgb[60, 60], _shade([0, 0, 1], (0.8, 0.2, 0.1)), atol=0.02)
    stud = ray_cast(_scene(cyls=[[0, 0, -0.2, 0.2, 0.5]]), cam, ss=4)
    rad = cam.fx * 0.5 / 4.8  # top cap at depth 4.8
    assert abs(stud.alpha.sum() / (math.pi * rad ** 2) - 1) < 0.03
    assert np.allclose(stud.rgb[60, 60], _shade([0, 0, 1], (0.8, 0.2, 0.1)), atol=1e-5)


def test_nearest_primitive_wins():
    cam = Camera.look_at([0, -4, 0], [0, 0, 0], [0, 0, 1], 0.6, 32, 32)
    near = [-0.2, -1.0, -0.2, 0.2, -0.8, 0.2]
    far = [-0.5, 0.0, -0.5, 0.5, 0.5, 0.5]
    sc = _scene(boxes=[far, near])
    sc.box_rgb[1] = (0.1, 0.9, 0.1)
    out = ray_cast(sc, cam, ss=2)
    assert np.allclose(out.rgb[16, 16], _shade([0, -1, 0], (0.1, 0.9, 0.1)), atol=1e-5)


def test_rings_and_training_cameras():
    assert rings_for(100) == (7, 15) and rings_for(105) == (7, 15)
    assert rings_for(210) == (14, 15)
    r, a = rings_for(8)
    assert abs(r * a - 8) <= 1
    cfg = SynthConfig(size=64, train_views=105)
    cams = training_cameras(cfg)
    assert len(cams) == 105
    for cam in cams[::13]:
        assert abs(cam.center.norm().item() - cfg.radius) < 1e-4
        p = cam.world_to_cam @ torch.tensor([0.0, 0.0, 0.0, 1.0])
        uv = cam.K @ p[:3] / p[2]
        assert torch.allclose(uv[:2], torch.tensor([32.0, 32.0]), atol=1e-3)
        # world +z points up in the image (camera x axis horizontal: no roll)
        assert abs(cam.cam_to_world[2, 0].item()) < 1e-5
        assert cam.cam_to_world[2, 1].item() < 0  # image y (down) points to world -z


@pytest.mark.parametrize("seed", range(6))
def test_creatures_are_brick_built_connected_and_fit_the_unit_sphere(seed):
    cr = make_creature(np.random.default_rng([seed, 3]))
    assert 15 <= len(cr.bricks) <= 60
    assert len({b.rgb for b in cr.bricks}) >= 3  # several colours
    sc = build_scene(cr)
    corners = np.concatenate([sc.boxes[:, :3], sc.boxes[:, 3:],
                              sc.cyls[:, [0, 1, 3]] + [sc.cyls[0, 4], 0, 0]])
    assert np.linalg.norm(corners, axis=1).max() <= 0.95 + 1e-6
    occ = {c for b in cr.bricks for c in b.cells()}
    exposed = sum((x, y, z + 1) not in occ for b in cr.bricks for x, y, z in b.cells())
    assert len(sc.cyls) == exposed > 0  # a stud on every uncovered top cell
    # one piece: every brick reachable through face contacts
    assert len(cr.removable()) >= 1
    mirrored = {(x, -y, z) for x, y, z in occ}
    shift = min(y for _, y, _ in mirrored) - min(y for _, y, _ in occ)
    assert {(x, y - shift, z) for x, y, z in mirrored} != occ  # not mirror symmetric


def test_defects_change_the_3d_object():
    rng = np.random.default_rng(11)
    cr = make_creature(rng)
    intact = build_scene(cr)
    miss = draw_defect("Missing", cr, rng)
    assert len(build_scene(cr, miss).boxes) == len(intact.boxes) - 1
    burr = draw_defect("Burrs", cr, rng)
    sc = build_scene(cr, burr)
    assert 1 <= len(sc.spheres) + len(burr.boxes) <= 3
    # each blob sits on the surface: its centre is within its radius of some brick
    lo, hi = intact.boxes[:, :3], intact.boxes[:, 3:]
    for x, y, z, r in sc.spheres:
        gap = np.linalg.norm(np.maximum(0, np.maximum(lo - [x, y, z], [x, y, z] - hi)), axis=1)
        assert gap.min() < r
    stain = draw_defect("Stains", cr, rng)
    assert len(stain.stain) >= 2 and len(build_scene(cr, stain).boxes) == len(intact.boxes)
    with pytest.raises(ValueError):
        draw_defect("Scratches", cr, rng)


def test_class_layout_and_cameras_round_trip(tiny_class):
    d = tiny_class
    assert d.name == class_name(0) == "00Brickling"
    meta = json.loads((d / "transforms.json").read_text())
    assert meta["camera_angle_x"] == pytest.approx(TINY.fov_x)
    assert len(meta["frames"]) == len(list((d / "train" / "good").glob("*.png"))) == 8
    for fr, cam in zip(meta["frames"], training_cameras(TINY)):
        back = Camera.from_nerf(fr["transform_matrix"], meta["camera_angle_x"], 40, 40)
        assert torch.allclose(back.world_to_cam, cam.world_to_cam, atol=1e-5)
        assert (d / fr["file_path"]).is_file()
    poses = json.loads((d / "test_poses.json").read_text())
    names = [fr["file_path"] for fr in poses["frames"]]
    for kind in ("good", "Burrs", "Missing", "Stains"):
        for n in range(TINY.test_per_type):
            assert f"test/{kind}/{n}.png" in names
            assert (d / "test" / kind / f"{n}.png").is_file()
            if kind != "good":
                m = cv2.imread(str(d / "ground_truth" / kind / f"{n}_mask.png"),
                               cv2.IMREAD_UNCHANGED)
                assert m.shape == (40, 40) and set(np.unique(m)) <= {0, 255}
    img = cv2.imread(str(d / "train" / "good" / "0.png"), cv2.IMREAD_UNCHANGED)
    assert img.shape == (40, 40, 3)
    # synth.json gives the object back exactly
    again = ray_cast(build_scene(load_creature(d)), training_cameras(TINY)[0], TINY.ss,
                     load_look(d)).rgb
    assert np.array_equal((np.clip(again, 0, 1) * 255 + 0.5).astype(np.uint8), img[:, :, ::-1])


def test_masks_are_visible_defects_on_the_object(tiny_class):
    d = tiny_class
    cr = load_creature(d)
    intact = build_scene(cr)
    poses = json.loads((d / "test_poses.json").read_text())
    for fr in poses["frames"]:
        kind = fr["file_path"].split("/")[1]
        if kind == "good":
            continue
        n = fr["file_path"].split("/")[2].split(".")[0]
        mask = cv2.imread(str(d / "ground_truth" / kind / f"{n}_mask.png"), 0) > 0
        img = cv2.imread(str(d / fr["file_path"]))[:, :, ::-1] / 255.0
        assert mask.sum() >= TINY.min_defect_px
        cam = Camera.from_nerf(fr["transform_matrix"], poses["camera_angle_x"], 40, 40)
        ref = ray_cast(intact, cam, TINY.ss, load_look(d))
        if kind == "Missing":  # where the brick was: on the intact object, image changed
            assert (ref.alpha[mask] > 0).all()
            assert (np.abs(img - ref.rgb).max(-1)[mask] > 0.02).all()
        else:  # burr material or stain: on the object in the test image
            assert (img[mask].min(-1) < 0.99).mean() > 0.9
        if kind == "Stains":  # the same geometry, a different colour
            assert (np.abs(img - ref.rgb).max(-1)[mask] > 0.05).mean() > 0.8


def test_each_class_has_its_own_look_and_a_grain_varies_the_albedo(tmp_path):
    looks = [draw_look(np.random.default_rng([s, 0, 1])) for s in range(12)]
    assert len({lk.lights for lk in looks}) == 12
    assert 0 < sum(lk.grain > 0 for lk in looks) < 12  # some plain, some grained
    assert all(0.22 <= lk.ambient <= 0.42 for lk in looks)
    assert Look.from_dict(looks[3].to_dict()) == looks[3]
    cam = Camera.look_at([0, -4, 0], [0, 0, 0], [0, 0, 1], 0.6, 64, 64)
    cube = _scene(boxes=[[-0.5, -0.5, -0.5, 0.5, 0.5, 0.5]])
    plain = ray_cast(cube, cam, ss=2).rgb[24:40, 24:40]
    grained = ray_cast(cube, cam, ss=2, look=Look(grain=0.2, grain_frequency=9.0,
                                                  grain_phase=(0.3, 0.0, 1.1))).rgb[24:40, 24:40]
    assert np.ptp(plain[..., 0]) < 1e-6  # a flat face under directional light: one colour
    assert np.ptp(grained[..., 0]) > 0.05  # the grain mottles it
    # the look is written with the class and is the first version's rig when switched off
    d = generate_class(tmp_path, 0, seed=7, config=TINY)
    assert load_look(d) == draw_look(np.random.default_rng([7, 0, 1]))
    e = generate_class(tmp_path / "flat", 0, seed=7,
                       config=replace(TINY, vary_look=False))
    assert load_look(e) == Look()


def test_hard_parts_are_thin_near_symmetric_and_plain():
    from core.synth.creature import make_creature

    for seed in range(3):
        bar = make_creature(np.random.default_rng([seed, 0]), kinds=("bar",), plain=True)
        assert bar.kind == "bar" and len({b.rgb for b in bar.bricks}) == 1  # one colour
        cells = {c for b in bar.bricks for c in b.cells()}
        assert len({c[2] for c in cells}) <= 2 and len(cells) >= 10  # one layer (and a tab)
        # thin: every cell has at most two neighbours in its layer (a chain, one stud wide)
        assert all(sum((x + dx, y + dy, z) in cells for dx, dy in ((1, 0), (-1, 0), (0, 1),
                                                                     (0, -1))) <= 2
                   for x, y, z in cells)
        totem = make_creature(np.random.default_rng([seed, 0]), kinds=("totem",))
        cells = {c for b in totem.bricks for c in b.cells()}
        mirrored = {(5 - x, y, z) for x, y, z in cells}
        assert len(cells & mirrored) >= 0.8 * len(cells)  # near-symmetric, not exactly
    with pytest.raises(ValueError, match="unknown creature kind"):
        make_creature(np.random.default_rng(0), kinds=("dragon",))


def _digest(folder):
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(p.relative_to(folder).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def test_deterministic_for_a_seed(tmp_path, tiny_class):
    cfg = SynthConfig(size=40, train_views=4, test_per_type=1)
    a = generate_class(tmp_path / "a", 1, seed=5, config=cfg)
    b = generate_class(tmp_path / "b", 1, seed=5, config=cfg)
    c = generate_class(tmp_path / "c", 1, seed=6, config=cfg)
    assert _digest(a) == _digest(b)
    assert _digest(a) != _digest(c)
    with pytest.raises(FileExistsError):
        generate_class(tmp_path / "a", 1, seed=5, config=cfg)
    generate_class(tmp_path / "a", 1, seed=5, config=cfg, overwrite=True)
    assert _digest(a) == _digest(b)


def test_gpu_preset():
    gpu = SynthConfig.gpu()
    assert (gpu.size, len(training_cameras(gpu)), gpu.ss) == (400, 210, 2)
