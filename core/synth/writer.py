"""Procedural MAD-like benchmark data: creatures built from LEGO-like bricks, ray cast.

``splatpose synth OUT --classes N`` writes N object classes in the MAD-Sim layout
(:mod:`core.io.layouts`), each a different creature of 15-60 bricks (boxes of brick
proportions with cylindrical studs on top) in several colours, fitted into a sphere of
radius ~0.95 around the origin, world up = +z.

The images come from the generator's own ray caster (:mod:`core.synth.raycast`), which
knows nothing of Gaussians. Each class has its own light rig and surface grain
(:mod:`core.synth.look`, drawn from ``default_rng([seed, i, 1])`` so that the objects
and defects of a seed do not depend on it; ``vary_look=False``: the first version's rig).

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
and each test image's defect (:func:`load_creature` reads the object back). Everything is
deterministic for a seed (class ``i`` uses ``numpy.random.default_rng([seed, i])``,
independent of the number of classes).
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from ..geometry.camera import Camera
from ..io.images import write_png
from ..io.jsonio import write_json_atomic
from .backdrop import backdrop, composite
from .cameras import random_camera, training_cameras
from .config import SynthConfig
from .creature import Brick, Creature, make_creature
from .defects import build_scene, draw_defect
from .look import Look, draw_look
from .raycast import ray_cast

GENERATOR_VERSION = 2  # 2: a look per class, wider defect sizes and contrasts
NAMES = ("Brickling", "Studworm", "Blockhound", "Plinkbeast", "Stackroo", "Tilebird",
         "Clicklizard", "Snapmoth", "Bumpgoat", "Knobcrab", "Pegfox", "Cubeowl",
         "Slabrex", "Nubsnail", "Tenonbat", "Dowelboar", "Lugtoad", "Rivetyak",
         "Gridmole", "Pipcat")



def _png(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_png(path, rgb)


def _frame(file_path: str, cam: Camera) -> dict:
    return {"file_path": file_path,
            "transform_matrix": [[float(x) for x in row] for row in cam.to_nerf().tolist()]}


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
    creature = make_creature(rng, config.object_radius, kinds=tuple(config.kinds),
                             plain=config.plain)
    intact = build_scene(creature)
    ss = config.ss
    look = draw_look(np.random.default_rng([seed, index, 1])) if config.vary_look else Look()
    if config.plain:
        look = replace(look, grain=0.0)

    textured = config.background == "texture"
    bg_rng = np.random.default_rng([seed, index, 2])  # apart: the objects stay the same
    plate = backdrop(bg_rng, config.size, config.size) if textured else None

    def cast(scene, cam):
        return ray_cast(scene, cam, ss, look)

    def photo(out):  # what the camera sees at the station (the test views)
        return composite(out.rgb, out.alpha, plate) if textured else out.rgb

    frames = []
    for i, cam in enumerate(training_cameras(config)):
        out = cast(intact, cam)
        rgb = out.rgb
        if textured:  # each view somewhere else, with its mask
            rgb = composite(out.rgb, out.alpha, backdrop(bg_rng, config.size, config.size))
            _png(root / "masks" / f"{i}.png", out.alpha)
        _png(root / "train" / "good" / f"{i}.png", rgb)
        frames.append(_frame(f"train/good/{i}.png", cam))
    if textured:
        _png(root / "background.png", plate)
    write_json_atomic(root / "transforms.json", {"camera_angle_x": config.fov_x, "frames": frames})

    test_frames, defects = [], {}
    for n in range(config.test_per_type):
        cam = random_camera(rng, config)
        name = f"test/good/{n}.png"
        _png(root / name, photo(cast(intact, cam)))
        test_frames.append(_frame(name, cam))
    for kind in config.types:
        for n in range(config.test_per_type):
            for attempt in range(200):  # noqa: B007 - reported below
                cam = random_camera(rng, config)
                defect = draw_defect(kind, creature, rng, facing=cam)
                out = cast(build_scene(creature, defect), cam)
                if kind == "Missing":
                    ref = cast(intact, cam)
                    mask = np.abs(out.rgb - ref.rgb).max(-1) > config.missing_threshold
                else:
                    mask = out.defect >= 0.5
                if mask.sum() >= config.min_defect_px:
                    break
            else:  # pragma: no cover
                raise RuntimeError(f"{root}: no visible {kind} defect after 200 draws")
            name = f"test/{kind}/{n}.png"
            _png(root / name, photo(out))
            _png(root / "ground_truth" / kind / f"{n}_mask.png", mask.astype(np.float64))
            test_frames.append(_frame(name, cam))
            defects[name] = {**defect.describe(), "attempts": attempt + 1,
                             "mask_pixels": int(mask.sum())}
    write_json_atomic(root / "test_poses.json", {"camera_angle_x": config.fov_x, "frames": test_frames})
    cfg = asdict(config)
    write_json_atomic(root / "synth.json", {
        "generator": "core.synth", "generator_version": GENERATOR_VERSION, "seed": seed,
        "class_index": index, "config": cfg,
        "kind": creature.kind, "scale": creature.scale, "yaw": creature.yaw,
        "centre": creature.centre, "look": look.to_dict(),
        "bricks": [[b.x, b.y, b.z, b.w, b.d, list(b.rgb)] for b in creature.bricks],
        "defects": defects})
    return root


def load_look(class_dir: str | Path) -> Look:
    """The look of a generated class (the first version's rig for classes without one)."""
    meta = json.loads((Path(class_dir) / "synth.json").read_text())
    return Look.from_dict(meta["look"]) if "look" in meta else Look()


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
