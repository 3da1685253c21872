"""Fine pose refinement: align a render of the cloud with a query image.

The camera stays at its starting pose ``w2c``; a rigid transform ``T`` is applied to the
whole cloud, which is the same as rendering with the view matrix ``w2c @ T`` (the
rasterizer's ``viewmat``). The refined camera is therefore ``world_to_cam = w2c @ T``.

Methods:

* ``paper``: the paper's and reference code's refinement. ``T = exp([S] theta)`` with the
  screw axis ``S = (omega, v)`` and ``theta`` near zero, Adam on 0.8 L1 + 0.2 (1 - SSIM)
  for k = 175 steps at full resolution, learning rate 0.01 decaying by 0.8 every 100 steps.
* ``lm``: Levenberg-Marquardt on the 6 twist parameters of a left perturbation
  ``T <- exp(delta) T`` (world frame, the object sits at the origin), coarse to fine in
  resolution, stopping when the step or the cost change is small. The residual is the
  per-pixel colour difference of Gaussian-blurred images. The 6-column Jacobian is, per
  level, either the *flow* Jacobian (image gradient of the render times the motion of each
  pixel's surface point, back-projected with the render's depth: no extra render, an
  approximation that ignores occlusion changes) or one-sided *finite differences* of
  renders without gradients (6 renders per iteration, the exact linearisation, so the
  optimum is the residual's own). The default takes flow at 32 and 64 px and finite
  differences at the working size (128 px: first on images blurred by 0.5 px, then
  unblurred): on lego that is more accurate than finite differences throughout (mean
  translation error 0.0094 vs 0.0097) with 90 renders instead of 199.

  Several hypotheses: each runs ``screen_iterations`` at the coarsest level; the
  ``finalists`` lowest then run the second level, and the lowest of them goes on (at
  32 px alone, a pose turned by 60-90 deg can fit a near-symmetric object better than the
  right one). From ``outlier_from_level`` on (the working size), each level first leaves
  out the blobs where the render and the query disagree (:meth:`_Level.mask_outliers`): a
  missing brick or a burr would otherwise pull the pose towards hiding it.

Every render is counted (``PoseResult.renders``).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch
import torch.nn.functional as F
from kornia.filters import gaussian_blur2d, spatial_gradient
from kornia.morphology import dilation, opening
from torch import Tensor

from .camera import Camera
from .gaussians import GaussianCloud
from .loss import photometric_loss
from .raster import RenderOutput, render
from .se3 import rotation_to_quaternion, screw_to_matrix, se3_exp, invert_rigid


@dataclass(frozen=True)
class RefineConfig:
    method: str = "lm"  # "lm" | "paper"
    # paper (Adam)
    steps: int = 175
    lr: float = 0.01
    lr_decay: float = 0.8
    lr_decay_every: int = 100
    # lm
    # longer image side per level, coarse to fine (the last two: the working size, the
    # second without blur); sides above the query's own are clamped to it and merged
    levels: tuple[int, ...] = (32, 64, 128, 128)
    iterations: tuple[int, ...] = (12, 8, 10, 4)  # most LM iterations per level
    # with several starting poses: iterations of each at the first level (instead of
    # iterations[0]), and how many of the lowest then run the second level
    screen_iterations: int = 3
    finalists: int = 2
    # from this level on (index into the levels left after clamping to the query's size),
    # blobs where render and query differ by more than outlier_threshold and that are at
    # least outlier_width (odd) px across are left out of the residual
    # (:meth:`_Level.mask_outliers`); None: never
    outlier_from_level: int | None = 2
    outlier_threshold: float = 0.2
    outlier_width: int = 3
    fd_step: float = 1e-3  # finite-difference step (radians / scene units)
    damping: float = 1e-3
    tolerance: float = 1e-5  # stop a level when the step is below this
    max_trials: int = 4  # damping increases per LM iteration before giving up
    max_renders: int = 320  # budget per query: bounds the latency of hard queries
    # per level: "flow" (image gradient x depth from the same render, no extra render) or
    # "fd" (finite differences, 6 more renders per iteration, the exact linearisation)
    jacobians: tuple[str, ...] = ("flow", "flow", "fd", "fd")
    min_decrease: float = 1e-4  # stop a level when the cost falls by less than this share
    blur_sigma: tuple[float, ...] = (1.0, 0.8, 0.5, 0.0)  # pixels, per level

    def __post_init__(self) -> None:
        if self.method not in ("lm", "paper"):
            raise ValueError(f"unknown refinement method {self.method!r}: 'lm' or 'paper'")
        if self.finalists < 1:
            raise ValueError(f"finalists must be at least 1, got {self.finalists}")
        if self.outlier_width < 1 or self.outlier_width % 2 == 0 or not self.outlier_threshold > 0:
            raise ValueError("outlier_width must be odd and positive and outlier_threshold "
                             f"positive, got {self.outlier_width} and {self.outlier_threshold}")
        if not (len(self.levels) == len(self.iterations) == len(self.blur_sigma)
                == len(self.jacobians)):
            raise ValueError("levels, iterations, blur_sigma and jacobians need one entry per "
                             "level")
        bad = set(self.jacobians) - {"flow", "fd"}
        if bad:
            raise ValueError(f"unknown Jacobian {sorted(bad)}: 'flow' or 'fd'")


@dataclass
class PoseResult:
    """The refined pose of the query camera."""

    world_to_cam: Tensor  # [4, 4] OpenCV axes
    loss: float  # final 0.8 L1 + 0.2 (1 - SSIM) at the query's working resolution
    renders: int
    converged: bool
    hypothesis: int = 0  # index of the starting pose that won
    extra: dict = field(default_factory=dict)

    @property
    def cam_to_world(self) -> Tensor:
        return invert_rigid(self.world_to_cam.double()).float()

    @property
    def quaternion_wxyz(self) -> Tensor:
        """Rotation of camera-to-world (OpenCV axes) as a unit quaternion, w >= 0."""
        q = rotation_to_quaternion(self.cam_to_world[:3, :3].double()).float()
        return -q if q[0] < 0 else q

    @property
    def translation(self) -> Tensor:
        """Camera centre in world coordinates (camera-to-world translation)."""
        return self.cam_to_world[:3, 3]


def resize_image(image: Tensor, width: int, height: int) -> Tensor:
    """``[3, H, W] -> [3, height, width]`` with antialiasing when shrinking."""
    if image.shape[-1] == width and image.shape[-2] == height:
        return image
    return F.interpolate(image[None], size=(height, width), mode="bilinear",
                         antialias=True, align_corners=False)[0]


def _cloud_at_scale(cloud: GaussianCloud, s: float) -> GaussianCloud:
    """``cloud`` to be rendered at ``s`` (<= 1) times the resolution it was trained at, with
    the low-pass that makes the render look like the full-size render shrunk the way the
    query is (:func:`resize_image`, a triangle filter of variance ~1/6 output px^2): in
    output pixels the trained low-pass scales by ``s^2`` and the filter adds
    ``(1 - s^2) / 6``. At ``s = 1`` the cloud is unchanged."""
    if s >= 1:
        return cloud
    return replace(cloud, low_pass=cloud.low_pass * s * s + (1 - s * s) / 6)


def _level_camera(camera: Camera, side: int) -> Camera:
    s = side / max(camera.width, camera.height)
    return camera.scaled(max(1, round(camera.width * s)), max(1, round(camera.height * s)))


def refine(cloud: GaussianCloud, starts: list[Camera], query: Tensor,
           config: RefineConfig | None = None, background: Tensor | None = None) -> PoseResult:
    """Refine the pose of ``query [3, H, W]`` from the starting cameras ``starts`` (their
    intrinsics must describe the query at its own resolution)."""
    config = config or RefineConfig()
    if not starts:
        raise ValueError("refine needs at least one starting camera")
    background = background if background is not None else torch.ones(3, device=cloud.device)
    query = query.to(cloud.device)
    if config.method == "paper":
        return _refine_adam(cloud, starts[0], query, config, background)
    return _refine_lm(cloud, starts, query, config, background)


# --- the paper's Adam refinement -----------------------------------------------------------
def _refine_adam(cloud, start: Camera, query, config: RefineConfig, background) -> PoseResult:
    cam = start.to(cloud.device)
    w2c = cam.world_to_cam
    g = torch.Generator().manual_seed(0)
    omega = (torch.randn(3, generator=g) * 1e-6).to(cloud.device).requires_grad_()
    v = (torch.randn(3, generator=g) * 1e-6).to(cloud.device).requires_grad_()
    theta = (torch.randn((), generator=g) * 1e-6).to(cloud.device).requires_grad_()
    opt = torch.optim.Adam([omega, v, theta], lr=config.lr, betas=(0.9, 0.999))
    sched = torch.optim.lr_scheduler.StepLR(opt, config.lr_decay_every, config.lr_decay)
    for _ in range(config.steps):
        T = screw_to_matrix(omega, v, theta)
        out = render(cloud, cam, background, viewmat=w2c @ T)
        loss = photometric_loss(out.image, query)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        final = w2c @ screw_to_matrix(omega, v, theta)
        loss = photometric_loss(render(cloud, cam, background, viewmat=final).image, query)
    return PoseResult(final.detach(), float(loss), config.steps + 1, converged=True)


# --- Levenberg-Marquardt ---------------------------------------------------------------------
class _Level:
    """One resolution level: the camera at that size, the blurred query and the per-pixel
    weights of the residual (1, or 0 where :meth:`mask_outliers` found a defect-like
    blob)."""

    def __init__(self, cloud, camera: Camera, query: Tensor, side: int, sigma: float, background):
        self.background, self.sigma = background, sigma
        self.camera = _level_camera(camera, side)
        self.cloud = _cloud_at_scale(cloud, self.camera.width / camera.width)
        q = resize_image(query, self.camera.width, self.camera.height)
        self.target = self._blur(q).reshape(-1)
        self.weight: Tensor | None = None  # [P] or None (all ones)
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
        out = render(self.cloud, self.camera, self.background, viewmat=viewmat)
        r = self._blur(out.image).reshape(-1) - self.target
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
        world-to-camera). Each pixel's surface point ``X`` (back-projected with the render's
        expected depth) moves by ``d X_world = omega x X + v``; its image point moves by
        ``d u = (d u / d X_cam) R_base d X_world``, and the blurred render changes by
        ``-grad(I) . d u`` (brightness constancy). Pixels with no surface nearby (blurred
        alpha below 1 %) get zero rows.
        """
        img = self._blur(out.image)
        ad = self._blur(torch.cat([out.alpha, out.depth]))
        alpha, z = ad[0], ad[1] / ad[0].clamp_min(1e-6)
        valid = alpha > 0.01
        z = torch.where(valid, z, torch.ones_like(z))
        cam = self.camera
        h, w = z.shape
        u = (torch.arange(w, device=z.device, dtype=z.dtype) + 0.5 - cam.cx) / cam.fx
        v = (torch.arange(h, device=z.device, dtype=z.dtype) + 0.5 - cam.cy) / cam.fy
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
        du = cam.fx * inv_z * (dxc[0] - xn * dxc[2])  # [6, H, W]
        dv = cam.fy * inv_z * (dxc[1] - yn * dxc[2])
        grad = spatial_gradient(img[None], mode="diff")[0]  # [3, 2, H, W]: d/du, d/dv
        jac = -(grad[:, 0, None] * du[None] + grad[:, 1, None] * dv[None])  # [3, 6, H, W]
        jac = (jac * valid).permute(0, 2, 3, 1).reshape(-1, 6)
        return jac if self.weight is None else jac * self.weight[:, None]


@torch.no_grad()
def _lm_iterations(level: _Level, w2c: Tensor, T: Tensor, config: RefineConfig, max_iter: int,
                   state: dict, jacobian: str, mask_outliers: bool = False
                   ) -> tuple[Tensor, float, bool, float]:
    """Up to ``max_iter`` LM steps from ``T``; returns (T, cost, converged, share of the
    pixels masked). ``mask_outliers``: first mask the defect-like blobs of the residual at
    ``T`` (:meth:`_Level.mask_outliers`, from the same render).

    ``jacobian="flow"`` linearises at each accepted pose (no extra renders) and falls back to
    finite differences for one iteration when its step finds no descent (measured: it
    otherwise stopped 3-5 deg off on two generated queries); ``"fd"`` takes one-sided
    finite differences around each accepted pose (6 renders)."""
    flow = jacobian == "flow"
    lam = state.get("lambda", config.damping)
    r, out = level.evaluate(w2c @ T)
    masked = 0.0
    if mask_outliers:
        masked = level.mask_outliers(r, config.outlier_threshold, config.outlier_width)
        if level.weight is not None:
            r = r * level.weight
    J = level.flow_jacobian(out, w2c) if flow else None
    cost = float(r.pow(2).mean())
    eye6 = torch.eye(6, dtype=torch.float64, device=r.device)
    h = config.fd_step
    converged = False
    exact = not flow  # whether J is the finite-difference one
    for _ in range(max_iter):
        extra = 6 if J is None else 0  # renders for a finite-difference Jacobian
        if state.get("renders", 0) + level.renders + extra + config.max_trials > config.max_renders:
            break  # out of budget: keep the best pose so far
        if J is None:
            J = torch.stack([(level.residual(w2c @ se3_exp(h * eye6[k].to(T.dtype)) @ T) - r) / h
                             for k in range(6)], 1)  # [P, 6]
        Jd = J.double()
        JtJ = Jd.T @ Jd
        Jtr = Jd.T @ r.double()
        improved = False
        for _ in range(config.max_trials):  # raise the damping until a step lowers the cost
            A = JtJ + lam * torch.diag(JtJ.diagonal().clamp_min(1e-12))
            delta = -torch.linalg.solve(A, Jtr)
            T_new = se3_exp(delta.to(T.dtype)) @ T
            r_new, out_new = level.evaluate(w2c @ T_new)
            cost_new = float(r_new.pow(2).mean())
            if cost_new < cost:
                improved = True
                lam = max(lam / 3, 1e-7)
                rel = (cost - cost_new) / max(cost, 1e-12)
                T, r, cost = T_new, r_new, cost_new
                J = level.flow_jacobian(out_new, w2c) if flow else None
                exact = not flow
                break
            lam *= 4
        if not improved and not exact:
            # the flow Jacobian found no descent: retry with the exact one before stopping
            J, exact, lam = None, True, state.get("lambda", config.damping)
            continue
        if not improved or float(delta.norm()) < config.tolerance or rel < config.min_decrease:
            converged = True
            break
    state["lambda"] = lam
    return T, cost, converged, masked


def _levels_for(config: RefineConfig, side: int) -> list[tuple[int, int, float, str]]:
    """(side, iterations, blur, Jacobian) per level; the first level at or above the
    query's own size is clamped to it and the larger ones after it are merged into it (the
    query is never upsampled)."""
    levels: list[tuple[int, int, float, str]] = []
    clamped = False
    for lv, it, sg, jac in zip(config.levels, config.iterations, config.blur_sigma,
                               config.jacobians):
        if lv > side and clamped:
            levels[-1] = (side, levels[-1][1] + it, sg, jac)
            continue
        clamped = lv >= side
        levels.append((min(lv, side), it, sg, jac))
    return levels


@dataclass
class _Candidate:
    """A starting pose being refined: its index, camera, transform so far and LM state."""

    index: int
    camera: Camera
    T: Tensor  # [4, 4], the refined world_to_cam is camera.world_to_cam @ T
    state: dict
    cost: float = float("inf")
    converged: bool = False


def _refine_lm(cloud, starts: list[Camera], query, config: RefineConfig, background) -> PoseResult:
    starts = [c.to(cloud.device) for c in starts]
    levels = _levels_for(config, max(starts[0].width, starts[0].height))
    renders = 0

    masked: list[float] = []  # share of pixels masked, per level run

    def advance(c: _Candidate, level_index: int, iters: int) -> None:
        """Up to ``iters`` LM iterations of ``c`` at ``levels[level_index]``."""
        nonlocal renders
        if iters <= 0:
            return
        side, _, sigma, jac = levels[level_index]
        level = _Level(cloud, c.camera, query, side, sigma, background)
        mask = (config.outlier_from_level is not None
                and level_index >= config.outlier_from_level)
        c.state["renders"] = renders
        c.T, c.cost, c.converged, share = _lm_iterations(
            level, c.camera.world_to_cam, c.T, config, iters, c.state, jac, mask)
        masked.append(share)
        renders += level.renders

    # screen every hypothesis briefly at the coarsest level
    candidates = [_Candidate(i, cam, torch.eye(4, device=cloud.device,
                                               dtype=cam.world_to_cam.dtype), {})
                  for i, cam in enumerate(starts)]
    several = len(candidates) > 1
    for c in candidates:
        advance(c, 0, config.screen_iterations if several else levels[0][1])
    screen_costs = [c.cost for c in candidates]
    candidates.sort(key=lambda c: c.cost)
    next_level = 1
    if several and len(levels) == 1:  # no second level to compare at: finish this one
        advance(candidates[0], 0, levels[0][1] - config.screen_iterations)
    elif several:  # the finalists run the second level; the best of them goes on
        candidates = candidates[:config.finalists]
        for c in candidates:
            advance(c, 1, levels[1][1])
        candidates.sort(key=lambda c: c.cost)
        next_level = 2
    best = candidates[0]
    for li in range(next_level, len(levels)):
        advance(best, li, levels[li][1])
    cam, T, converged = best.camera, best.T, best.converged
    final = cam.world_to_cam @ T
    with torch.no_grad():
        img = render(cloud, cam, background, viewmat=final).image
        loss = photometric_loss(img, query)
    return PoseResult(final, float(loss), renders + 1, converged, hypothesis=best.index,
                      extra={"screen_costs": screen_costs,
                             "masked_share": max(masked, default=0.0)})
