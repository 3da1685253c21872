"""How a generated class looks: its light rig and the grain of its surface.

Each class draws its own :class:`Look` (:func:`draw_look`), so that a detector tuned on
some classes meets other lighting and materials on others. Shading stays view-independent
(Lambertian under world-space lights plus ambient, the albedo fixed to the surface), as a
3D Gaussian model with view-independent colour can represent it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

Light = tuple[tuple[float, float, float], float]  # direction towards the light (world), power

# The rig of the first generator version (world z up): key, fill, and a weak light below.
LIGHTS: tuple[Light, ...] = (((0.45, -0.55, 0.70), 0.60), ((-0.65, 0.45, 0.35), 0.28),
                             ((0.15, 0.35, -0.90), 0.12))
AMBIENT = 0.32


@dataclass(frozen=True)
class Look:
    """Lights, ambient, and a grain: the albedo times
    ``1 + grain * sin(f x + a) sin(f y + b) sin(f z + c)`` at the object-space surface point
    ``(x, y, z)`` (``f = grain_frequency``, phases ``grain_phase``); ``grain`` 0 is a plain
    moulded surface, 0.1-0.2 a mottled or cast one."""

    lights: tuple[Light, ...] = LIGHTS
    ambient: float = AMBIENT
    grain: float = 0.0
    grain_frequency: float = 8.0  # radians per object-space unit (the object radius ~0.95)
    grain_phase: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def shade(self, normals_world: np.ndarray) -> np.ndarray:
        """Light factor ``[n]`` of unit world-space normals ``[3, n]``."""
        out = np.full(normals_world.shape[1], self.ambient, np.float32)
        for direction, power in self.lights:
            d = np.asarray(direction, np.float32)
            out += np.float32(power) * np.maximum(0.0, (d / np.linalg.norm(d)) @ normals_world)
        return out

    def albedo_factor(self, points_object: list[np.ndarray]) -> np.ndarray | None:
        """Grain factor ``[n]`` at object-space points (three ``[n]`` columns); ``None`` when
        the surface is plain."""
        if not self.grain:
            return None
        f = np.float32(self.grain_frequency)
        wave = np.ones_like(points_object[0])
        for coord, phase in zip(points_object, self.grain_phase):
            wave = wave * np.sin(f * coord + np.float32(phase))
        return 1.0 + np.float32(self.grain) * wave

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> Look:
        lights = tuple((tuple(float(x) for x in dr), float(p)) for dr, p in d["lights"])
        return Look(lights, float(d["ambient"]), float(d["grain"]),
                    float(d["grain_frequency"]), tuple(float(x) for x in d["grain_phase"]))


def draw_look(rng: np.random.Generator) -> Look:
    """A random look: the default rig turned about the vertical by any angle and tilted,
    key 0.45-0.75, fill 0.15-0.35, ambient 0.22-0.42; half the classes plain, the others
    with a grain of 0.05-0.18."""
    yaw = float(rng.uniform(0, 2 * math.pi))
    tilt = float(rng.uniform(-0.35, 0.35))
    c, s = math.cos(yaw), math.sin(yaw)
    ct, st = math.cos(tilt), math.sin(tilt)
    powers = (rng.uniform(0.45, 0.75), rng.uniform(0.15, 0.35), rng.uniform(0.05, 0.15))
    lights = []
    for ((x, y, z), _), power in zip(LIGHTS, powers):
        x, y = c * x - s * y, s * x + c * y  # about z
        y, z = ct * y - st * z, st * y + ct * z  # about x
        lights.append(((round(x, 5), round(y, 5), round(z, 5)), round(float(power), 4)))
    plain = rng.random() < 0.5
    grain = 0.0 if plain else round(float(rng.uniform(0.05, 0.18)), 4)
    return Look(tuple(lights), round(float(rng.uniform(0.22, 0.42)), 4), grain,
                round(float(rng.uniform(5.0, 12.0)), 3),
                tuple(round(float(p), 4) for p in rng.uniform(0, 2 * math.pi, 3)))
