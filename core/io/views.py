"""Plain data types that every stage passes around: posed views and labelled test items.

Algorithms take these types; only :mod:`core.io.layouts` reads them from disk."""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

from ..geometry.camera import Camera

GOOD = "good"  # the defect type of a defect-free test image


@dataclass(eq=False)
class View:
    """A posed image: ``image`` ``[3, H, W]`` float32 in [0, 1] and its camera."""

    image: Tensor  # [3, H, W]
    camera: Camera
    name: str  # path relative to the dataset folder, e.g. "train/good/0.png"


@dataclass(eq=False)
class TestItem:
    """A test image with its label (0 good, 1 defective), defect type and ground-truth mask.

    ``camera`` is the true pose when it is known (NeRF test split, or the ``test_poses.json``
    that :mod:`core.synth` writes) and ``None`` otherwise; detection must not use it."""

    __test__ = False  # not a pytest test class

    image: Tensor  # [3, H, W] float32 in [0, 1]
    label: int
    defect_type: str  # the test/ sub-folder name: "good", "Burrs", ...
    mask: Tensor  # [1, H, W] bool, all False for good images
    name: str  # e.g. "test/Burrs/3.png"
    camera: Camera | None = None
