"""Fit a Gaussian cloud to posed views of a defect-free object (the 3DGS recipe, SH
degree 0, white background), sized to run on a CPU.

Differences from the reference recipe, all for a CPU budget: the cloud starts from points
sampled on the visual hull carved from the views' silhouettes (the white background gives
them) instead of 100k random points; the number of Gaussians is capped; training runs at a
reduced resolution; the schedule is shortened in proportion (``TrainConfig.cpu()``).
``TrainConfig.paper()`` is the reference schedule for a GPU.
"""


from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import torch
from torch import Tensor, nn

from ..geometry.camera import Camera
from ..io.images import resize_image
from ..io.views import View
from ..splat.cloud import GaussianCloud
from ..splat.loss import photometric_loss, psnr, ssim
from ..splat.raster import render
from .config import TrainConfig
from .densify import DensifyStrategy
from .init import initial_cloud


@dataclass(frozen=True)
class TrainProgress:
    iteration: int
    iterations: int
    loss: float
    holdout_psnr: float | None  # latest evaluation, None before the first
    gaussians: int
    elapsed_s: float
    eta_s: float
    stage: str = "train"  # "train", then "calibrate" (core.training.pipeline)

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


def _resize_views(views: list[View], size: int) -> list[View]:
    out = []
    for v in views:
        if max(v.camera.width, v.camera.height) == size:
            out.append(v)
            continue
        s = size / max(v.camera.width, v.camera.height)
        w, h = max(1, round(v.camera.width * s)), max(1, round(v.camera.height * s))
        img = resize_image(v.image, w, h).clamp(0, 1)
        out.append(replace(v, image=img, camera=v.camera.scaled(w, h)))
    return out


@torch.no_grad()
def render_quality(cloud: GaussianCloud, views: list[View], background: Tensor) -> tuple[float, float]:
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
                device: str | torch.device = "cpu",
                points: Tensor | None = None) -> TrainResult:
    """Fit a cloud to ``views`` (any resolution; resized to ``config.size``), starting from
    ``points [N, 3]`` when given (:func:`core.training.init.initial_cloud`).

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

    cloud = initial_cloud(train_views, config, generator, points).to(device)
    initial_psnr = render_quality(cloud, holdout, background)[0] if holdout else None
    params = {k: nn.Parameter(t.contiguous()) for k, t in cloud.tensors().items()}

    def as_cloud(p: dict) -> GaussianCloud:  # the parameters being trained, as a cloud
        return GaussianCloud(**p, low_pass=config.low_pass)

    lrs = {"means": config.lr_means * extent, "log_scales": config.lr_scales,
           "quats": config.lr_quats, "opacity_logits": config.lr_opacity,
           "colors": config.lr_colors}
    optimizer = torch.optim.Adam([{"params": [params[k]], "lr": lr, "name": k}
                                  for k, lr in lrs.items()], eps=1e-15)
    decay = (config.lr_means_final / config.lr_means) ** (1 / max(config.iterations, 1))
    strategy = DensifyStrategy(config.densify, extent, config.iterations)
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
            holdout_psnr = render_quality(as_cloud(params).detach(), holdout, background)[0]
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
    p, s = render_quality(alive, holdout, background) if holdout else (None, None)
    return TrainResult(alive, train_views, holdout, p, s, initial_psnr,
                       time.perf_counter() - start, config.iterations, history,
                       strategy.added, strategy.pruned + len(final) - len(alive))


def _drop_invisible(cloud: GaussianCloud) -> GaussianCloud:
    """Gaussians too transparent to ever pass the 1/255 alpha cut-off are dead weight."""
    keep = cloud.opacities >= 1 / 255
    return cloud.subset(keep) if keep.any() else cloud
