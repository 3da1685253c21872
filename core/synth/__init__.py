"""Procedural MAD-like benchmark data: brick creatures (``creature``), 3D defects
(``defects``), a ray caster of its own (``raycast``), cameras on a sphere (``cameras``) and
the writer of MAD-Sim class folders (``writer``)."""

from .cameras import camera_at, random_camera, rings_for, training_cameras
from .config import SynthConfig
from .creature import Brick, Creature, make_creature
from .defects import Defect, Scene, build_scene, draw_defect
from .look import Look, draw_look
from .raycast import RayImage, ray_cast
from .writer import class_name, generate, generate_class, load_creature, load_look

__all__ = ["camera_at", "random_camera", "rings_for", "training_cameras", "SynthConfig",
           "Brick", "Creature", "make_creature", "Defect", "Scene", "build_scene",
           "draw_defect", "RayImage", "ray_cast", "class_name", "generate", "generate_class",
           "load_creature", "Look", "draw_look", "load_look"]
