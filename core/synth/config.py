"""Settings of the generator."""

from __future__ import annotations

from dataclasses import dataclass, replace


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
    vary_look: bool = True  # each class its own lights and surface grain (core.synth.look)
    kinds: tuple[str, ...] = ()  # creature kinds to draw from (empty: the four creatures);
    # "bar" (thin) and "totem" (near-symmetric) are the hard parts of core.synth.creature
    plain: bool = False  # one colour for the whole part, no surface grain
    # "white", or "texture": training views on textured backdrops with masks (masks/<i>.png),
    # test views on one station plate (background.png) (core.synth.backdrop)
    background: str = "white"

    def __post_init__(self) -> None:
        if self.background not in ("white", "texture"):
            raise ValueError(f"background must be 'white' or 'texture', got {self.background!r}")

    @staticmethod
    def cpu(**kw) -> SynthConfig:
        return replace(SynthConfig(), **{k: v for k, v in kw.items() if v is not None})

    @staticmethod
    def gpu(**kw) -> SynthConfig:
        base = SynthConfig(size=400, train_views=210)
        return replace(base, **{k: v for k, v in kw.items() if v is not None})

    @property
    def ss(self) -> int:
        return self.supersample or (3 if self.size <= 200 else 2)

    @property
    def min_defect_px(self) -> int:
        return max(4, round(self.min_defect_fraction * self.size * self.size))
