"""Fit a Gaussian cloud to posed views of a defect-free object (the 3DGS recipe, SH
degree 0, white background), sized to run on a CPU.

Differences from the reference recipe, all for a CPU budget: the cloud starts from points
sampled on the visual hull carved from the views' silhouettes (the white background gives
them) instead of 100k random points; the number of Gaussians is capped; training runs at a
reduced resolution; the schedule is shortened in proportion (``TrainConfig.cpu()``).
``TrainConfig.paper()`` is the reference schedule for a GPU.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Callable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .camera import Camera
from .datasets import View
from .densify import DensifyConfig, DensifyStrategy
from .gaussians import DEFAULT_LOW_PASS, GaussianCloud, rgb_to_sh
from .loss import photometric_loss, psnr, ssim
from .raster import render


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

    @staticmethod
    def cpu(**overrides) -> "TrainConfig":
        """Fits in minutes on 2 CPU cores at 128 px (lego, 100 views: 185 s, 30.2 dB on
        its 200 test views; with 3DGS's 0.3 px^2 low-pass 242 s and 29.2 dB; a 30k cap
        made every later render, so pose search, twice as slow)."""
        cfg = TrainConfig(densify=DensifyConfig(start=200, stop=2200, every=100,
                                                reset_every=1000, max_gaussians=15_000))
        return cfg.with_overrides(**overrides)

    @staticmethod
    def paper(**overrides) -> "TrainConfig":
        """The reference schedule: 30k iterations at full resolution (for a GPU)."""
        cfg = TrainConfig(iterations=30_000, size=800, max_gaussians=1_000_000,
                          init_points=100_000, eval_every=5000, low_pass=DEFAULT_LOW_PASS,
                          densify=DensifyConfig(max_gaussians=1_000_000))
        return cfg.with_overrides(**overrides)

    @staticmethod
    def preset(name: str, **overrides) -> "TrainConfig":
        presets = {"cpu": TrainConfig.cpu, "paper": TrainConfig.paper}
        if name not in presets:
            raise ValueError(f"unknown preset {name!r}; choose one of {sorted(presets)}")
        return presets[name](**overrides)

    def with_overrides(self, **overrides) -> "TrainConfig":
        overrides = {k: v for k, v in overrides.items() if v is not None}
        if "max_gaussians" in overrides:
            overrides["densify"] = replace(self.densify, max_gaussians=overrides["max_gaussians"])
        return replace(self, **overrides)

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "TrainConfig":
        d = dict(d)
        d["densify"] = DensifyConfig(**d.get("densify", {}))
        return TrainConfig(**d)


@dataclass(frozen=True)
class TrainProgress:
    iteration: int
    iterations: int
    loss: float
    holdout_psnr: float | None  # latest evaluation, None before the first
    gaussians: int
    elapsed_s: float
    eta_s: float
    stage: str = "train"  # "train", then "calibrate" (core.pipeline)

    @property
    def fraction(self) -> float:
        return self.iteration / max(self.iterations, 1)


class TrainingCancelled(Exception):
    """Raised by :func:`train_cloud` when ``should_stop()`` turned true."""


@dataclass
class TrainResult:
    cloud: GaussianCloud
    train_views: list[View]
    holdout_views: list[View]
    holdout_psnr: float | None
    holdout_ssim: float | None
    initial_psnr: float | None
    seconds: float
    iterations: int
    history: list[dict]
    added: int = 0  # Gaussians added by densification (clones and split pieces)
    pruned: int = 0  # Gaussians removed (pruned, split originals, invisible at the end)


def split_holdout(views: list[View], every: int) -> tuple[list[View], list[View]]:
    """Every ``every``-th view (0, every, 2 every, ...) is held out; 0 keeps them all."""
    if every <= 1 or len(views) < 2 * every:
        return list(views), []
    train = [v for i, v in enumerate(views) if i % every != 0]
    held = [v for i, v in enumerate(views) if i % every == 0]
    return train, held


def scene_extent(cameras: list[Camera]) -> float:
    """3DGS's 'radius': 1.1 x the largest distance of a camera from the cameras' mean."""
    centres = torch.stack([c.center for c in cameras])
    return float(1.1 * (centres - centres.mean(0)).norm(dim=-1).max().clamp_min(1e-3))


def foreground_mask(image: Tensor, threshold: float = 0.04) -> Tensor:
    """``[H, W]`` bool: pixels that differ from the white background."""
    return (1.0 - image).amax(0) > threshold


@torch.no_grad()
def visual_hull_points(views: list[View], n_points: int, grid: int = 64,
                       vote: float = 0.9, generator: torch.Generator | None = None
                       ) -> tuple[Tensor, Tensor, float]:
    """Points sampled on the surface of the visual hull of the views' silhouettes.

    Returns ``(points [n, 3], rgb [n, 3], voxel_size)``. A voxel is inside when it falls
    on the (dilated) foreground in at least ``vote`` of the views that see it, which
    tolerates a few bad silhouettes (white parts of the object)."""
    cams = [v.camera for v in views]
    half = max(float(c.center.norm()) * math.tan(0.5 * c.fov_x) for c in cams)
    axis = (torch.arange(grid) + 0.5) / grid * 2 * half - half
    voxel = 2 * half / grid
    pts = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    inside = torch.zeros(pts.shape[0])
    seen = torch.zeros(pts.shape[0])
    masks = []
    for v in views:
        m = foreground_mask(v.image).float()[None, None]
        masks.append(F.max_pool2d(m, 5, 1, 2)[0, 0] > 0)
    homo = torch.cat([pts, torch.ones(pts.shape[0], 1)], 1)
    for cam, mask in zip(cams, masks):
        pc = homo @ cam.world_to_cam.T
        z = pc[:, 2]
        u = (cam.fx * pc[:, 0] / z.clamp_min(1e-6) + cam.cx).floor().long()
        vv = (cam.fy * pc[:, 1] / z.clamp_min(1e-6) + cam.cy).floor().long()
        ok = (z > 0) & (u >= 0) & (u < cam.width) & (vv >= 0) & (vv < cam.height)
        seen += ok.float()
        hit = torch.zeros_like(ok)
        hit[ok] = mask[vv[ok], u[ok]]
        inside += hit.float()
    hull = (inside >= vote * seen) & (seen > 0)
    cube = hull.reshape(grid, grid, grid).float()[None, None]
    eroded = -F.max_pool3d(-F.pad(cube, (1,) * 6, value=0.0), 3, 1, 0)
    surface = (cube > 0) & (eroded < 1)
    idx = surface.reshape(-1).nonzero()[:, 0]
    if idx.numel() == 0:
        raise ValueError("the silhouettes carve an empty hull: are the backgrounds white?")
    pick = idx[torch.randint(idx.numel(), (n_points,), generator=generator)]
    points = pts[pick] + (torch.rand(n_points, 3, generator=generator) - 0.5) * voxel
    return points, _median_colour(points, views), voxel


def _median_colour(points: Tensor, views: list[View], max_views: int = 24) -> Tensor:
    """Median over a few views of the pixel each point projects to (occlusion ignored)."""
    step = max(1, len(views) // max_views)
    samples = []
    homo = torch.cat([points, torch.ones(points.shape[0], 1)], 1)
    for v in views[::step]:
        cam = v.camera
        pc = homo @ cam.world_to_cam.T
        z = pc[:, 2].clamp_min(1e-6)
        u = (cam.fx * pc[:, 0] / z + cam.cx).long().clamp(0, cam.width - 1)
        vv = (cam.fy * pc[:, 1] / z + cam.cy).long().clamp(0, cam.height - 1)
        samples.append(v.image[:, vv, u].T)
    return torch.stack(samples).median(0).values


def initial_cloud(views: list[View], config: TrainConfig, generator: torch.Generator) -> GaussianCloud:
    n = min(config.init_points, config.densify.max_gaussians)
    points, rgb, voxel = visual_hull_points(views, n, config.hull_grid, generator=generator)
    cloud = GaussianCloud.from_points(points, rgb.clamp(0.02, 0.98), 0.5 * voxel, opacity=0.1)
    return replace(cloud, low_pass=config.low_pass)


def _resize_views(views: list[View], size: int) -> list[View]:
    out = []
    for v in views:
        if max(v.camera.width, v.camera.height) == size:
            out.append(v)
            continue
        s = size / max(v.camera.width, v.camera.height)
        w, h = max(1, round(v.camera.width * s)), max(1, round(v.camera.height * s))
        img = F.interpolate(v.image[None], size=(h, w), mode="bilinear", antialias=True,
                            align_corners=False)[0].clamp(0, 1)
        out.append(replace(v, image=img, camera=v.camera.scaled(w, h)))
    return out


@torch.no_grad()
def evaluate(cloud: GaussianCloud, views: list[View], background: Tensor) -> tuple[float, float]:
    """Mean PSNR (dB) and SSIM of renders against ``views``."""
    if not views:
        return float("nan"), float("nan")
    p, s = [], []
    for v in views:
        img = render(cloud, v.camera.to(cloud.device), background).image.clamp(0, 1)
        target = v.image.to(cloud.device)
        p.append(psnr(img, target))
        s.append(float(ssim(img, target)))
    return sum(p) / len(p), sum(s) / len(s)


def train_cloud(views: list[View], config: TrainConfig | None = None, *,
                progress: Callable[[TrainProgress], None] | None = None,
                should_stop: Callable[[], bool] | None = None,
                device: str | torch.device = "cpu") -> TrainResult:
    """Fit a cloud to ``views`` (any resolution; resized to ``config.size``).

    ``progress`` is called every few iterations and after each evaluation;
    ``should_stop`` is polled every iteration and raises :class:`TrainingCancelled`."""
    config = config or TrainConfig.cpu()
    if len(views) < 4:
        raise ValueError(f"need at least 4 posed views to train, got {len(views)}")
    start = time.perf_counter()
    generator = torch.Generator().manual_seed(config.seed)
    torch.manual_seed(config.seed)
    views = _resize_views(views, config.size)
    train_views, holdout = split_holdout(views, config.holdout_every)
    background = torch.ones(3, device=device)
    extent = scene_extent([v.camera for v in views])

    cloud = initial_cloud(train_views, config, generator).to(device)
    initial_psnr = evaluate(cloud, holdout, background)[0] if holdout else None
    params = {k: nn.Parameter(t.contiguous()) for k, t in cloud.tensors().items()}

    def as_cloud(p: dict) -> GaussianCloud:  # the parameters being trained, as a cloud
        return GaussianCloud(**p, low_pass=config.low_pass)

    lrs = {"means": config.lr_means * extent, "log_scales": config.lr_scales,
           "quats": config.lr_quats, "opacity_logits": config.lr_opacity,
           "colors": config.lr_colors}
    optimizer = torch.optim.Adam([{"params": [params[k]], "lr": lr, "name": k}
                                  for k, lr in lrs.items()], eps=1e-15)
    decay = (config.lr_means_final / config.lr_means) ** (1 / max(config.iterations, 1))
    strategy = DensifyStrategy(config.densify, extent)
    cams = [v.camera.to(device) for v in train_views]
    images = [v.image.to(device) for v in train_views]

    history: list[dict] = []
    holdout_psnr = initial_psnr
    order: list[int] = []
    report_every = max(1, min(50, config.iterations // 100))
    for step in range(1, config.iterations + 1):
        if should_stop is not None and should_stop():
            raise TrainingCancelled(f"training cancelled at iteration {step - 1}")
        if not order:
            order = torch.randperm(len(cams), generator=generator).tolist()
        i = order.pop()
        out = render(as_cloud(params), cams[i], background)
        loss = photometric_loss(out.image, images[i], config.ssim_weight)
        loss.backward()
        # evaluate before this step's densification (an opacity reset would spoil it)
        evaluated = holdout and (step % config.eval_every == 0 or step == config.iterations)
        if evaluated:
            holdout_psnr = evaluate(as_cloud(params).detach(), holdout, background)[0]
            history.append({"iteration": step, "holdout_psnr": holdout_psnr,
                            "gaussians": params["means"].shape[0], "loss": float(loss.detach())})
        strategy.step_post_backward(params, optimizer, out, step, cams[i].width, cams[i].height)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        for group in optimizer.param_groups:
            if group["name"] == "means":
                group["lr"] = lrs["means"] * decay**step

        if progress is not None and (step % report_every == 0 or evaluated
                                     or step == config.iterations):
            elapsed = time.perf_counter() - start
            progress(TrainProgress(step, config.iterations, float(loss.detach()), holdout_psnr,
                                   params["means"].shape[0], elapsed,
                                   elapsed / step * (config.iterations - step)))

    final = as_cloud(params).detach()
    alive = _drop_invisible(final)
    p, s = evaluate(alive, holdout, background) if holdout else (None, None)
    return TrainResult(alive, train_views, holdout, p, s, initial_psnr,
                       time.perf_counter() - start, config.iterations, history,
                       strategy.added, strategy.pruned + len(final) - len(alive))


def _drop_invisible(cloud: GaussianCloud) -> GaussianCloud:
    """Gaussians too transparent to ever pass the 1/255 alpha cut-off are dead weight."""
    keep = cloud.opacities >= 1 / 255
    return cloud.subset(keep) if keep.any() else cloud
