"""Levenberg-Marquardt refinement, coarse to fine (:class:`RefineConfig` ``method="lm"``;
the algorithm is described in :mod:`core.pose.refine`)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from kornia.filters import gaussian_blur2d, spatial_gradient
from kornia.morphology import dilation, opening
from torch import Tensor

from ..geometry.camera import Camera
from ..geometry.se3 import pose_errors, se3_exp
from ..io.images import resize_image
from ..splat.cloud import GaussianCloud
from ..splat.loss import photometric_loss
from ..splat.raster import RenderOutput, render
from ..splat.raster.projection import screen_covariances
from .config import RefineConfig
from .results import PoseDiagnostics, PoseResult

BASIN_ROTATION_RAD = 0.1  # screened poses at least this far apart lie in different basins


def basin_margin(screened: list[tuple[Tensor, float]], winner: int) -> float | None:
    """``cost / winner's cost - 1`` for the lowest-cost screened pose ``(world_to_cam [4, 4],
    cost)`` at least :data:`BASIN_ROTATION_RAD` from the winner's screened pose, or None
    when there is none (see :attr:`PoseDiagnostics.basin_margin`)."""
    w2c, cost = screened[winner]
    ref = torch.linalg.inv(w2c.double())
    others = [c for k, (m, c) in enumerate(screened) if k != winner
              and pose_errors(torch.linalg.inv(m.double()), ref)[0] >= BASIN_ROTATION_RAD]
    if not others:
        return None
    return float(min(others) / max(cost, 1e-12) - 1.0)


@dataclass
class LMState:
    """What one candidate's LM carries from level to level."""

    damping: float  # the current lambda
    renders_before: int = 0  # renders spent on the query before this level (the budget)


def cloud_at_scale(cloud: GaussianCloud, s: float, camera: Camera,
                   viewmat: Tensor | None = None) -> GaussianCloud:
    """``cloud`` to be rendered by ``camera`` (at ``viewmat``, default its own pose), at
    ``s`` (<= 1) times the resolution it was trained at, so that the render looks like the
    full-size render shrunk the way the query is (:func:`resize_image`, a triangle filter of
    variance ~1/6 output px^2). In output pixels the trained low-pass scales by ``s^2``; the
    filter adds ``(1 - s^2) / 6`` to every 2D covariance, and each opacity is scaled by
    ``sqrt(det(S) / det(S + f I))`` (``S`` the Gaussian's covariance at ``camera`` with the
    trained low-pass, ``f`` the filter) so that the Gaussian's weight is spread, not grown:
    a Gaussian convolved with the filter.
    Without the scaling every Gaussian smaller than an output pixel spreads at full
    opacity, and a 32 px render of a 200 px model came out darker and thicker than the
    photo shrunk: DTU's held-out views refined from their true cameras walked 0.07-0.16
    rad away at the first level (docs/RESULTS.md). The opacities are scaled for that one
    pose (a level's start; they change slowly with the pose). At ``s = 1`` the cloud is
    unchanged."""
    if s >= 1:
        return cloud
    trained, added = cloud.low_pass * s * s, (1 - s * s) / 6
    a, b, c, ok = screen_covariances(cloud, camera,
                                     camera.world_to_cam if viewmat is None else viewmat, trained)
    before = a * c - b * b
    after = (a + added) * (c + added) - b * b
    keep = torch.where(ok, (before / after).clamp(0, 1).sqrt(), torch.ones_like(a))
    opacity = (cloud.opacities * keep.to(cloud.opacities)).clamp(1e-6, 1 - 1e-6)
    return replace(cloud, opacity_logits=torch.logit(opacity), low_pass=trained + added)


def level_camera(camera: Camera, side: int) -> Camera:
    s = side / max(camera.width, camera.height)
    return camera.scaled(max(1, round(camera.width * s)), max(1, round(camera.height * s)))


def surface_motion(camera: Camera, z: Tensor, base: Tensor) -> tuple[Tensor, Tensor]:
    """How each pixel's surface point moves in the image: ``(du, dv)``, each ``[6, H, W]``
    (pixels per unit of ``delta``), under ``viewmat = base @ exp(delta) @ T`` at
    ``delta = 0``, for the camera-space depths ``z [H, W]`` of the render at ``base @ T``
    (``camera``'s intrinsics at that size; OpenCV axes). The point ``X`` back-projected at
    ``z`` moves by ``d X_world = omega x X + v``, and its image point by
    ``d u = (d u / d X_cam) R_base d X_world``."""
    h, w = z.shape
    u = (torch.arange(w, device=z.device, dtype=z.dtype) + 0.5 - camera.cx) / camera.fx
    v = (torch.arange(h, device=z.device, dtype=z.dtype) + 0.5 - camera.cy) / camera.fy
    xc = torch.stack([u[None, :].expand(h, w) * z, v[:, None].expand(h, w) * z, z])
    rot = base[:3, :3].to(z.dtype)
    xw = torch.einsum("ji,jhw->ihw", rot, xc - base[:3, 3, None, None].to(z.dtype))
    # d X_world / d delta: omega part -[X]x, v part identity -> d X_cam = R (.)
    zero, one = torch.zeros_like(z), torch.ones_like(z)
    x0, x1, x2 = xw
    dxw = torch.stack([  # [3 (xyz), 6 (omega, v), H, W]
        torch.stack([zero, x2, -x1, one, zero, zero]),
        torch.stack([-x2, zero, x0, zero, one, zero]),
        torch.stack([x1, -x0, zero, zero, zero, one]),
    ])
    dxc = torch.einsum("ij,jkhw->ikhw", rot, dxw)
    inv_z = 1.0 / z
    xn, yn = xc[0] * inv_z, xc[1] * inv_z
    du = camera.fx * inv_z * (dxc[0] - xn * dxc[2])
    dv = camera.fy * inv_z * (dxc[1] - yn * dxc[2])
    return du, dv


class Level:
    """One resolution level: the camera at that size, the blurred query and the per-pixel
    weights of the residual (1, or 0 where :meth:`mask_outliers` found a defect-like
    blob). ``pose``: the world-to-camera the level starts from (default ``camera``'s), at
    which the shrunk cloud's opacities are set (:func:`cloud_at_scale`). Each render is
    made at ``supersample`` times the level's side (at most ``camera``'s own) and shrunk
    to it like the query (:func:`resize_image`; alpha and depth too, for the flow
    Jacobian): the shrunk cloud alone renders a trained part at 32 px unlike its full
    render shrunk (:attr:`RefineConfig.supersample`)."""

    def __init__(self, cloud, camera: Camera, query: Tensor, side: int, sigma: float, background,
                 pose: Tensor | None = None, supersample: int = 1):
        self.background, self.sigma = background, sigma
        self.camera = level_camera(camera, side)
        full = max(camera.width, camera.height)
        self.render_camera = level_camera(camera, min(side * supersample, full))
        self.cloud = cloud_at_scale(cloud, self.render_camera.width / camera.width,
                                    self.render_camera, pose)
        q = resize_image(query, self.camera.width, self.camera.height)
        self.target = self._blur(q).reshape(-1)
        self.weight: Tensor | None = None  # [P] or None (all ones)
        self.unweighted: Tensor | None = None  # [P], the last evaluate's residual, no weights
        self.renders = 0

    def _blur(self, img: Tensor) -> Tensor:
        if self.sigma <= 0:
            return img
        k = 2 * int(3 * self.sigma) + 1
        return gaussian_blur2d(img[None], (k, k), (self.sigma, self.sigma))[0]

    def evaluate(self, viewmat: Tensor) -> tuple[Tensor, RenderOutput]:
        """Weighted residual ``[P]`` (blurred render minus blurred query) of one render at
        ``viewmat``, and that render."""
        self.renders += 1
        out = render(self.cloud, self.render_camera, self.background, viewmat=viewmat)
        if self.render_camera.width != self.camera.width:
            w, h = self.camera.width, self.camera.height
            out = replace(out, image=resize_image(out.image, w, h),
                          alpha=resize_image(out.alpha, w, h), depth=resize_image(out.depth, w, h))
        r = self._blur(out.image).reshape(-1) - self.target
        self.unweighted = r
        return (r if self.weight is None else r * self.weight), out

    def residual(self, viewmat: Tensor) -> Tensor:
        return self.evaluate(viewmat)[0]

    def mask_outliers(self, r: Tensor, threshold: float, width: int) -> float:
        """Give zero weight to blobs where render and query disagree (a defect: a missing
        brick, a burr, a stain), so that they do not pull the pose; ``r`` is an unweighted
        residual from :meth:`evaluate`.

        A pixel disagrees when its largest channel difference exceeds ``threshold``; a
        morphological opening with a ``width`` square keeps only the regions at least
        ``width`` px across (misaligned or soft edges give thinner lines), and the blobs
        are dilated by ``width`` px. Returns the share of pixels masked."""
        h, w = self.camera.height, self.camera.width
        bad = (r.view(3, h, w).abs().amax(0) > threshold).to(r.dtype)[None, None]
        square = torch.ones(width, width, dtype=r.dtype, device=r.device)
        grown = torch.ones(2 * width + 1, 2 * width + 1, dtype=r.dtype, device=r.device)
        blobs = dilation(opening(bad, square), grown)[0, 0] > 0
        self.weight = None
        if not blobs.any():
            return 0.0
        self.weight = (~blobs).to(r.dtype).reshape(1, -1).expand(3, -1).reshape(-1)
        return float(blobs.float().mean())

    def flow_jacobian(self, out: RenderOutput, base: Tensor) -> Tensor:
        """Flow Jacobian ``[P, 6]`` of the (weighted) residual at the render ``out`` (from
        :meth:`evaluate`), without another render.

        The perturbation is ``viewmat = base @ exp(delta) @ T`` (``base`` the starting
        world-to-camera). Each pixel's surface point (back-projected with the render's
        expected depth) moves by ``d u`` (:func:`surface_motion`), and the blurred render
        changes by ``-grad(I) . d u`` (brightness constancy). Pixels with no surface nearby
        (blurred alpha below 1 %) get zero rows.
        """
        img = self._blur(out.image)
        ad = self._blur(torch.cat([out.alpha, out.depth]))
        alpha, z = ad[0], ad[1] / ad[0].clamp_min(1e-6)
        valid = alpha > 0.01
        du, dv = surface_motion(self.camera, torch.where(valid, z, torch.ones_like(z)), base)
        grad = spatial_gradient(img[None], mode="diff")[0]  # [3, 2, H, W]: d/du, d/dv
        jac = -(grad[:, 0, None] * du[None] + grad[:, 1, None] * dv[None])  # [3, 6, H, W]
        jac = (jac * valid).permute(0, 2, 3, 1).reshape(-1, 6)
        return jac if self.weight is None else jac * self.weight[:, None]


def robust_cost(r: Tensor, scale: float | None) -> float:
    """Mean of ``r ** 2`` (``scale`` None) or of the Cauchy loss
    ``scale ** 2 * log(1 + (r / scale) ** 2)``, which is ``r ** 2`` for small residuals and
    grows only logarithmically for large ones (a defect's pixels pull less); ``r [P]``."""
    if scale is None:
        return float(r.pow(2).mean())
    return float((scale ** 2 * torch.log1p((r.double() / scale) ** 2)).mean())


def irls_weights(r: Tensor, scale: float) -> Tensor:
    """Per-residual weights ``[P]`` of the Cauchy loss's Gauss-Newton step:
    ``1 / (1 + (r / scale) ** 2)``."""
    return 1.0 / (1.0 + (r / scale) ** 2)


@torch.no_grad()
def lm_iterations(level: Level, w2c: Tensor, T: Tensor, config: RefineConfig, max_iter: int,
                   state: LMState, jacobian: str, mask_outliers: bool = False
                   ) -> tuple[Tensor, float, float, bool, float]:
    """Up to ``max_iter`` LM steps from ``T``; returns (T, cost, the cost there without the
    mask, converged, share of the pixels masked). ``mask_outliers``: first mask the
    defect-like blobs of the residual at ``T`` (:meth:`Level.mask_outliers`, from the same
    render); the steps then ignore them, but the unmasked cost is what ranks one pose
    against another (a wrong pose masks its own disagreement).

    ``jacobian="flow"`` linearises at each accepted pose (no extra renders) and falls back to
    finite differences for one iteration when its step finds no descent (measured: it
    otherwise stopped 3-5 deg off on two generated queries); ``"fd"`` takes one-sided
    finite differences around each accepted pose (6 renders)."""
    flow = jacobian == "flow"
    lam = state.damping
    r, out = level.evaluate(w2c @ T)
    raw = level.unweighted
    masked = 0.0
    if mask_outliers:
        masked = level.mask_outliers(r, config.outlier_threshold, config.outlier_width)
        if level.weight is not None:
            r = r * level.weight
    J = level.flow_jacobian(out, w2c) if flow else None
    scale = config.robust_scale
    cost = robust_cost(r, scale)
    eye6 = torch.eye(6, dtype=torch.float64, device=r.device)
    h = config.fd_step
    converged = False
    exact = not flow  # whether J is the finite-difference one
    for _ in range(max_iter):
        extra = 6 if J is None else 0  # renders for a finite-difference Jacobian
        if state.renders_before + level.renders + extra + config.max_trials > config.max_renders:
            break  # out of budget: keep the best pose so far
        if J is None:
            J = torch.stack([(level.residual(w2c @ se3_exp(h * eye6[k].to(T.dtype)) @ T) - r) / h
                             for k in range(6)], 1)  # [P, 6]
        Jd, rd = J.double(), r.double()
        if scale is not None:  # IRLS: the Cauchy weights at the current residual
            w = irls_weights(rd, scale)
            JtJ, Jtr = Jd.T @ (Jd * w[:, None]), Jd.T @ (w * rd)
        else:
            JtJ, Jtr = Jd.T @ Jd, Jd.T @ rd
        improved = False
        for _ in range(config.max_trials):  # raise the damping until a step lowers the cost
            A = JtJ + lam * torch.diag(JtJ.diagonal().clamp_min(1e-12))
            delta = -torch.linalg.solve(A, Jtr)
            T_new = se3_exp(delta.to(T.dtype)) @ T
            r_new, out_new = level.evaluate(w2c @ T_new)
            cost_new = robust_cost(r_new, scale)
            if cost_new < cost:
                improved = True
                lam = max(lam / 3, 1e-7)
                rel = (cost - cost_new) / max(cost, 1e-12)
                T, r, cost, raw = T_new, r_new, cost_new, level.unweighted
                J = level.flow_jacobian(out_new, w2c) if flow else None
                exact = not flow
                break
            lam *= 4
        if not improved and not exact:
            # the flow Jacobian found no descent: retry with the exact one before stopping
            J, exact, lam = None, True, state.damping
            continue
        if not improved or float(delta.norm()) < config.tolerance or rel < config.min_decrease:
            converged = True
            break
    state.damping = lam
    return T, cost, cost if level.weight is None else robust_cost(raw, scale), converged, masked


def levels_for(config: RefineConfig, side: int) -> list[tuple[int, int, float, str]]:
    """(side, iterations, blur, Jacobian) per level, each side clamped to the query's own
    (the query is never upsampled), so that a small query runs the whole coarse-to-fine
    schedule, blur and Jacobians included, at its own size. (Merging the clamped levels into
    one 30-step finite-difference level, as before, spent the render budget at 64 px:
    docs/RESULTS.md, twentieth session.)"""
    return [(min(lv, side), it, sg, jac) for lv, it, sg, jac in
            zip(config.levels, config.iterations, config.blur_sigma, config.jacobians)]


def working_masked_levels(config: RefineConfig, side: int) -> range:
    """Indices of the levels from ``outlier_from_level`` on (the working size), masked for
    a query of longer side ``side`` where that level is finer than the one before it. A
    query no larger than that level before (64 px by default) has no masked level: its
    finer levels are clamped to the same size, and masks there cost the 64 px tuning classes
    F1 (docs/RESULTS.md, sixteenth and twentieth sessions). Empty without masks. These are
    the levels that a look again at a pose goes through (:mod:`core.pose.long_axis`)."""
    k = config.outlier_from_level
    if k is None:
        return range(0)
    levels = levels_for(config, side)
    if k >= len(levels) or (k > 0 and levels[k][0] <= levels[k - 1][0]):
        return range(0)
    return range(k, len(levels))


def masked_levels(config: RefineConfig, side: int) -> range:
    """Indices of the levels whose defect blobs :func:`refine_lm` masks for a query of
    longer side ``side``: the working-size ones (:func:`working_masked_levels`) and, with
    ``coarse_outliers``, every level before them too (none where those are none)."""
    working = working_masked_levels(config, side)
    if config.coarse_outliers and len(working):
        return range(0, working.stop)
    return working


@dataclass
class _Candidate:
    """A starting pose being refined: its index, camera, transform so far and LM state."""

    index: int
    camera: Camera
    T: Tensor  # [4, 4], the refined world_to_cam is camera.world_to_cam @ T
    state: LMState
    cost: float = float("inf")  # the last level's, without its mask, or with
    # finalists_to_end at the end the photometric loss: what ranks candidates
    converged: bool = False


def refine_lm(cloud, starts: list[Camera], query, config: RefineConfig, background) -> PoseResult:
    starts = [c.to(cloud.device) for c in starts]
    side = max(starts[0].width, starts[0].height)
    levels, masking = levels_for(config, side), masked_levels(config, side)
    renders = 0

    masked: list[float] = []  # share of pixels masked, per level run

    def advance(c: _Candidate, level_index: int, iters: int) -> None:
        """Up to ``iters`` LM iterations of ``c`` at ``levels[level_index]``."""
        nonlocal renders
        if iters <= 0:
            return
        side, _, sigma, jac = levels[level_index]
        level = Level(cloud, c.camera, query, side, sigma, background,
                      c.camera.world_to_cam @ c.T, config.supersample)
        mask = level_index in masking
        c.state.renders_before = renders
        robust = level_index >= config.robust_from_level
        c.T, _, c.cost, c.converged, share = lm_iterations(
            level, c.camera.world_to_cam, c.T,
            config if robust else replace(config, robust_scale=None), iters, c.state, jac, mask)
        masked.append(share)
        renders += level.renders

    # screen every hypothesis briefly at the coarsest level
    candidates = [_Candidate(i, cam, torch.eye(4, device=cloud.device,
                                               dtype=cam.world_to_cam.dtype),
                             LMState(config.damping))
                  for i, cam in enumerate(starts)]
    several = len(candidates) > 1
    for c in candidates:
        advance(c, 0, config.screen_iterations if several else levels[0][1])
    screen_costs = [c.cost for c in candidates]
    screened = [(c.camera.world_to_cam @ c.T, c.cost) for c in candidates]
    candidates.sort(key=lambda c: c.cost)
    next_level = 1
    finish = 1  # the best candidate goes on from this level
    if several and len(levels) == 1:  # no second level to compare at: finish this one
        advance(candidates[0], 0, levels[0][1] - config.screen_iterations)
    elif several:  # the finalists run the second level (or all); the best of them goes on
        candidates = candidates[:config.finalists]
        finish = len(levels) if config.finalists_to_end else 2
        for c in candidates:
            for li in range(1, finish):
                advance(c, li, levels[li][1])
        if config.finalists_to_end:  # the photometric loss at the working size chooses
            with torch.no_grad():
                for c in candidates:
                    c.cost = float(photometric_loss(render(
                        cloud, c.camera, background, viewmat=c.camera.world_to_cam @ c.T).image,
                        query))
            renders += len(candidates)
        candidates.sort(key=lambda c: c.cost)
        next_level = 2
    best = candidates[0]
    for li in range(finish, len(levels)):
        advance(best, li, levels[li][1])
    masked_from = config.outlier_from_level  # the working size, masked or not
    for _ in range(config.repeat_unconverged if masked_from is not None else 0):
        if best.converged:
            break
        for li in range(max(masked_from, next_level), len(levels)):
            advance(best, li, levels[li][1])
    cam, T, converged = best.camera, best.T, best.converged
    final = cam.world_to_cam @ T
    with torch.no_grad():
        img = render(cloud, cam, background, viewmat=final).image
        loss = photometric_loss(img, query)
    return PoseResult(final, float(loss), renders + 1, converged, hypothesis=best.index,
                      diagnostics=PoseDiagnostics(screen_costs=screen_costs,
                                                  masked_share=max(masked, default=0.0),
                                                  basin_margin=basin_margin(screened,
                                                                            best.index)))
