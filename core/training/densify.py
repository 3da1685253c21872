"""Adaptive density control of 3DGS as a strategy object with hooks around the optimizer
step (the split gsplat makes): the trainer calls :meth:`DensifyStrategy.step_post_backward`
after ``loss.backward()`` and before ``optimizer.step()``.

Parameters live in a dict ``{name: nn.Parameter}`` keyed by the fields of
:class:`core.splat.GaussianCloud`; the optimizer is one Adam whose param groups each
hold one parameter and carry its ``name``. This module is the *policy* (when and which
Gaussians to clone, split, prune or reset); :mod:`core.training.densify_ops` is the tensor
surgery that edits the parameters, their param groups and Adam moments together.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import Tensor, nn

from ..geometry.se3 import quaternion_to_rotation
from ..splat.raster import RenderOutput
from .densify_ops import append_rows, keep_rows


@dataclass(frozen=True)
class DensifyConfig:
    start: int = 500  # first iteration that densifies
    stop: int = 15_000  # no densification from here on
    every: int = 100
    grad_threshold: float = 2e-4  # mean view-space (NDC) positional gradient
    percent_dense: float = 0.01  # clone below, split above this share of the scene extent
    reset_every: int = 3000  # opacity reset period
    # no reset this close to the end of training: the cloud needs these steps to regain
    # its opacities (a reset at the last step once saved a 15 dB model from a 28 dB run)
    reset_recovery: int = 500
    prune_opacity: float = 0.005
    max_screen_fraction: float = 0.15  # prune after the first reset: radius > 15% of the image
    max_world_fraction: float = 0.1  # ... or larger than this share of the extent
    max_gaussians: int = 1_000_000

    def scaled(self, factor: float) -> DensifyConfig:
        """The schedule for a run ``factor`` times as long: densification starts, stops and
        resets opacities at the same shares of the run (a shortened run that kept the long
        schedule densified up to its last step and saved Gaussians it never fitted)."""
        return replace(self, start=round(self.start * factor),
                       stop=max(1, round(self.stop * factor)),
                       reset_every=max(1, round(self.reset_every * factor)))


class DensifyStrategy:
    """Clone, split and prune Gaussians from accumulated screen-space gradients."""

    def __init__(self, config: DensifyConfig, scene_extent: float,
                 iterations: int | None = None):
        self.config = config
        self.extent = scene_extent
        self.iterations = iterations  # the run's length (None: unknown, reset on schedule)
        self.grad_sum: Tensor | None = None  # [N]
        self.count: Tensor | None = None  # [N]
        self.max_radii: Tensor | None = None  # [N]
        self.added = 0
        self.pruned = 0

    def _reset_stats(self, n: int, device) -> None:
        self.grad_sum = torch.zeros(n, device=device)
        self.count = torch.zeros(n, device=device)
        self.max_radii = torch.zeros(n, device=device)

    @torch.no_grad()
    def step_post_backward(self, params: dict[str, nn.Parameter], optimizer: torch.optim.Optimizer,
                           out: RenderOutput, step: int, width: int, height: int) -> None:
        """Accumulate statistics of this render; densify, prune and reset on schedule.
        ``step`` counts from 1."""
        cfg = self.config
        n = params["means"].shape[0]
        if step >= cfg.stop:
            return
        if self.grad_sum is None or self.grad_sum.shape[0] != n:
            self._reset_stats(n, params["means"].device)
        visible = out.radii > 0
        if out.means2d.grad is not None:
            # pixels -> NDC units, as 3DGS measures the threshold
            g = out.means2d.grad * torch.tensor([width / 2.0, height / 2.0],
                                                device=out.means2d.device)
            self.grad_sum[visible] += g[visible].norm(dim=-1).to(self.grad_sum.dtype)
            self.count[visible] += 1
        self.max_radii[visible] = torch.maximum(
            self.max_radii[visible], out.radii[visible].to(self.max_radii.dtype) / max(width, height))

        if step > cfg.start and step % cfg.every == 0:
            self._densify(params, optimizer, prune_large=step > cfg.reset_every)
            self._reset_stats(params["means"].shape[0], params["means"].device)
        if step % cfg.reset_every == 0 and (
                self.iterations is None or step + cfg.reset_recovery <= self.iterations):
            self._reset_opacity(params, optimizer)

    # --- the three operations ------------------------------------------------------------
    def _densify(self, params, optimizer, prune_large: bool) -> None:
        cfg = self.config
        n = params["means"].shape[0]
        avg = self.grad_sum / self.count.clamp_min(1)
        candidates = avg >= cfg.grad_threshold
        room = cfg.max_gaussians - n
        if int(candidates.sum()) > max(room, 0):  # keep only the strongest within the cap
            keep = torch.zeros_like(candidates)
            if room > 0:
                keep[torch.topk(torch.where(candidates, avg, -1.0), room).indices] = True
            candidates = keep
        big = params["log_scales"].exp().max(-1).values > cfg.percent_dense * self.extent
        clone, split = candidates & ~big, candidates & big

        new = {k: p[clone] for k, p in params.items()}
        if split.any():
            s = params["log_scales"][split].exp()
            rot = quaternion_to_rotation(params["quats"][split])
            for _ in range(2):
                offset = (rot @ (torch.randn_like(s) * s)[..., None])[..., 0]
                piece = {k: p[split] for k, p in params.items()}
                piece["means"] = piece["means"] + offset
                piece["log_scales"] = (s / 1.6).log()
                new = {k: torch.cat([new[k], piece[k]]) for k in new}
        added = int(new["means"].shape[0])
        if added:
            append_rows(params, optimizer, new)
        self.added += added

        opac = torch.sigmoid(params["opacity_logits"])
        prune = opac < cfg.prune_opacity
        prune[:n] |= split  # the split originals are replaced by their two pieces
        if prune_large:
            big_screen = torch.zeros_like(prune)
            big_screen[:n] = self.max_radii > cfg.max_screen_fraction
            big_world = params["log_scales"].exp().max(-1).values > cfg.max_world_fraction * self.extent
            prune |= big_screen | big_world
        if prune.all():  # never empty the cloud
            prune[torch.argmax(opac)] = False
        if prune.any():
            keep_rows(params, optimizer, ~prune)
        self.pruned += int(prune.sum())

    def _reset_opacity(self, params, optimizer) -> None:
        capped = torch.logit(torch.tensor(0.01)).item()
        p = params["opacity_logits"]
        p.data.clamp_(max=capped)
        state = optimizer.state.get(p, {})
        for key in ("exp_avg", "exp_avg_sq"):
            if key in state:
                state[key].zero_()

