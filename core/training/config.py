"""Training settings: :class:`TrainConfig` and its named presets (``cpu``, ``paper``)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

from ..splat.cloud import DEFAULT_LOW_PASS
from .densify import DensifyConfig

MODES = ("object", "scene")


@dataclass(frozen=True)
class TrainConfig:
    """Training settings. Learning rates are the reference's; ``lr_means`` is multiplied by
    the scene extent and decays exponentially to ``lr_means_final`` over the run."""

    iterations: int = 3000
    size: int = 128  # working resolution (longer side), views are resized to it
    max_gaussians: int = 15_000
    init_points: int = 6000
    hull_grid: int = 64
    lr_means: float = 1.6e-4
    lr_means_final: float = 1.6e-6
    lr_colors: float = 2.5e-3
    lr_opacity: float = 0.05
    lr_scales: float = 5e-3
    lr_quats: float = 1e-3
    ssim_weight: float = 0.2
    # px^2 added to each projected covariance (GaussianCloud.low_pass). 3DGS's 0.3 blurs
    # every edge more than anti-aliased images are blurred (an area average over the
    # pixel has a variance of 1/12 px^2). At 128 px it cost ~3.5 dB on a generated class,
    # and the model's silhouettes came out off by a view-dependent ~0.2 px, which biased
    # pose refinement by ~0.007 rad even on training views (docs/RESULTS.md)
    low_pass: float = 0.03
    densify: DensifyConfig = field(default_factory=DensifyConfig)
    holdout_every: int = 10  # every n-th view is held out for PSNR/SSIM and calibration
    eval_every: int = 500
    seed: int = 0
    # "object": the part alone, isolated on white (silhouettes, a visual-hull start);
    # "scene": everything in view is the product (no silhouettes; the pose search is
    # camera relocalisation in it)
    mode: str = "object"

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")

    @staticmethod
    def cpu(**overrides) -> TrainConfig:
        """Fits in minutes on 2 CPU cores at 128 px: 6000 iterations, densifying from 400 to
        4400 with an opacity reset every 2000. On two generated tuning classes that took
        6.5-7.2 min, against 3.6-4.1 min at 3000, and gained 0.4 and 0.7 dB held out
        (docs/RESULTS.md, thirteenth session). At 3000, lego (100 views) took 185 s for
        30.2 dB on its 200 test views; 3DGS's 0.3 px^2 low-pass gave 242 s and 29.2 dB; a
        30k cap made every later render, so pose search, twice as slow."""
        cfg = TrainConfig(iterations=6000,
                          densify=DensifyConfig(start=400, stop=4400, every=100,
                                                reset_every=2000, max_gaussians=15_000))
        return cfg.with_overrides(**overrides)

    @staticmethod
    def paper(**overrides) -> TrainConfig:
        """The reference schedule: 30k iterations at full resolution (for a GPU)."""
        cfg = TrainConfig(iterations=30_000, size=800, max_gaussians=1_000_000,
                          init_points=100_000, eval_every=5000, low_pass=DEFAULT_LOW_PASS,
                          densify=DensifyConfig(max_gaussians=1_000_000))
        return cfg.with_overrides(**overrides)

    @staticmethod
    def preset(name: str, **overrides) -> TrainConfig:
        presets = {"cpu": TrainConfig.cpu, "paper": TrainConfig.paper}
        if name not in presets:
            raise ValueError(f"unknown preset {name!r}; choose one of {sorted(presets)}")
        return presets[name](**overrides)

    def with_overrides(self, **overrides) -> TrainConfig:
        overrides = {k: v for k, v in overrides.items() if v is not None}
        its = overrides.get("iterations")
        if its is not None and its != self.iterations and "densify" not in overrides:
            overrides["densify"] = self.densify.scaled(its / self.iterations)
        if "max_gaussians" in overrides:
            overrides["densify"] = replace(overrides.get("densify", self.densify),
                                           max_gaussians=overrides["max_gaussians"])
        return replace(self, **overrides)

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> TrainConfig:
        d = dict(d)
        d["densify"] = DensifyConfig(**d.get("densify", {}))
        return TrainConfig(**d)
