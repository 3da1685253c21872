import math
from dataclasses import replace

import pytest
import torch

from core.geometry import Camera
from core.geometry.se3 import se3_exp
from core.splat import GaussianCloud, render
from core.splat.raster import composite, projection, tiles

FOV = math.radians(40)


def _camera(width=31, height=25, dist=4.0):
    # odd sizes: cx = width / 2 falls on a pixel centre, the one of pixel (width // 2)
    return Camera.look_at([0.0, 0.0, -dist], [0.0, 0.0, 0.0], [0.0, -1.0, 0.0], FOV,
                          width, height)


def _cloud(points, rgb, scale, opacity, dtype=torch.float32):
    return GaussianCloud.from_points(torch.as_tensor(points, dtype=dtype),
                                     torch.as_tensor(rgb, dtype=dtype), scale, opacity)


def _random_cloud(n, seed=0, dtype=torch.float32, spread=1.0, scale=0.05):
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=g, dtype=dtype) - 0.5) * 2 * spread
    log_scales = math.log(scale) + 0.4 * torch.randn(n, 3, generator=g, dtype=dtype)
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    logits = torch.randn(n, generator=g, dtype=dtype)
    colors = torch.randn(n, 3, generator=g, dtype=dtype)
    return GaussianCloud(means, log_scales, quats, logits, colors)


def _dense_reference(cloud, cam, background):
    """Every (pixel, Gaussian) pair at once, composited by a cumulative product: slow and
    simple, the semantics of the module docstring written out."""
    proj = projection.project(cloud, cam, cam.world_to_cam.to(cloud.means.dtype))
    opac = torch.sigmoid(cloud.opacity_logits)
    live = (proj.radii > 0).nonzero()[:, 0]
    live = live[torch.argsort(proj.depths[live])]
    ys, xs = torch.meshgrid(torch.arange(cam.height), torch.arange(cam.width), indexing="ij")
    px = xs.reshape(-1, 1).to(cloud.means.dtype) + 0.5
    py = ys.reshape(-1, 1).to(cloud.means.dtype) + 0.5
    m2d, con = proj.means2d[live], proj.conics[live]
    dx, dy = px - m2d[:, 0], py - m2d[:, 1]  # [HW, M]
    power = -0.5 * (con[:, 0] * dx * dx + con[:, 2] * dy * dy) - con[:, 1] * dx * dy
    alpha = (opac[live] * torch.exp(power)).clamp_max(0.99)
    alpha = torch.where(alpha >= 1 / 255, alpha, torch.zeros_like(alpha))
    incl = torch.cumprod(1 - alpha, 1)
    trans = incl / (1 - alpha)
    w = alpha * trans * (incl >= 1e-4)
    rgb = (w @ cloud.rgb[live]).T.reshape(3, cam.height, cam.width)
    acc = w.sum(1).reshape(1, cam.height, cam.width)
    depth = (w @ proj.depths[live]).reshape(1, cam.height, cam.width)
    return rgb + (1 - acc) * background[:, None, None], acc, depth


@pytest.mark.parametrize("low_pass", [0.3, 0.1, 0.0])
def test_single_isotropic_gaussian_closed_form(low_pass):
    cam = _camera()
    scale, opacity, colour = 0.06, 0.8, torch.tensor([0.9, 0.2, 0.1])
    bg = torch.tensor([0.1, 0.5, 1.0])
    cloud = replace(_cloud([[0.0, 0.0, 0.0]], colour[None], scale, opacity), low_pass=low_pass)
    out = render(cloud, cam, bg)
    assert out.image.shape == (3, 25, 31) and out.alpha.shape == out.depth.shape == (1, 25, 31)
    assert torch.allclose(out.means2d, torch.tensor([[15.5, 12.5]]))
    sigma2 = (cam.fx * scale / 4.0) ** 2 + low_pass
    # 3DGS: lambda_max = mid + sqrt(max(0.1, mid^2 - det)), so sigma2 + sqrt(0.1) here
    assert out.radii.tolist() == [math.ceil(3 * math.sqrt(sigma2 + math.sqrt(0.1)))]
    dy, dx = torch.meshgrid(torch.arange(25) - 12.0, torch.arange(31) - 15.0, indexing="ij")
    alpha = opacity * torch.exp(-0.5 * (dx**2 + dy**2) / sigma2)
    alpha = torch.where(alpha >= 1 / 255, alpha, 0.0)
    expected = colour[:, None, None] * alpha + (1 - alpha) * bg[:, None, None]
    assert torch.allclose(out.image, expected, atol=1e-5)
    # peak = opacity * c + (1 - opacity) * bg at the projected centre
    assert torch.allclose(out.image[:, 12, 15], opacity * colour + (1 - opacity) * bg, atol=1e-6)
    assert torch.allclose(out.alpha[0], alpha, atol=1e-6)
    assert torch.allclose(out.depth[0], 4.0 * alpha, atol=1e-5)
    assert out.image.dtype == torch.float32


def test_background_where_nothing_is():
    cam = _camera()
    bg = torch.tensor([0.2, 0.3, 0.4])
    out = render(_cloud([[0.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]], 0.03, 0.9), cam, bg)
    assert torch.equal(out.image[:, :3, :3], bg[:, None, None].expand(3, 3, 3))
    assert torch.equal(out.alpha[:, :3, :3], torch.zeros(1, 3, 3))
    empty = render(_cloud(torch.zeros(0, 3), torch.zeros(0, 3), 0.1, 0.5), cam, bg)
    assert torch.equal(empty.image, bg[:, None, None].expand(3, 25, 31))
    assert empty.radii.shape == (0,) and empty.means2d.shape == (0, 2)
    white = render(_cloud(torch.zeros(0, 3), torch.zeros(0, 3), 0.1, 0.5), cam)
    assert torch.equal(white.image, torch.ones(3, 25, 31))


def test_depth_order_nearer_dominates_regardless_of_input_order():
    cam = _camera()
    points = [[0.0, 0.0, -0.5], [0.0, 0.0, 0.5]]  # the first is nearer the camera
    colours = [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    a = render(_cloud(points, colours, 0.08, 0.7), cam)
    b = render(_cloud(points[::-1], colours[::-1], 0.08, 0.7), cam)
    assert torch.allclose(a.image, b.image, atol=1e-6)
    centre = a.image[:, 12, 15]
    near, far = torch.tensor(colours[0]), torch.tensor(colours[1])
    expected = 0.7 * near + 0.3 * 0.7 * far + 0.3 * 0.3 * torch.ones(3)
    assert torch.allclose(centre, expected, atol=1e-5)
    assert centre[0] > centre[2]
    assert torch.allclose(a.depth[0, 12, 15], torch.tensor(0.7 * 3.5 + 0.3 * 0.7 * 4.5),
                          atol=1e-4)


@pytest.mark.parametrize("tile,chunk", [(4, 16), (8, 4), (1, 8)])
def test_matches_dense_reference_and_early_stop(monkeypatch, tile, chunk):
    for stage in (tiles, composite):  # both read the block shape
        monkeypatch.setattr(stage, "TILE", tile)
        monkeypatch.setattr(stage, "CHUNK", chunk)
    cam = _camera(40, 30)
    cloud = _random_cloud(300, seed=1, spread=0.6, scale=0.06)
    cloud.opacity_logits = cloud.opacity_logits + 2.0  # opaque: pixels stop early
    bg = torch.tensor([0.3, 0.6, 0.9])
    out = render(cloud, cam, bg)
    image, acc, depth = _dense_reference(cloud, cam, bg)
    assert (acc > 1 - 1e-3).any()  # some pixels saturate, so the early stop matters
    assert torch.allclose(out.image, image, atol=1e-5)
    assert torch.allclose(out.alpha, acc, atol=1e-5)
    assert torch.allclose(out.depth, depth, atol=1e-4)


@pytest.mark.parametrize("tile,chunk", [(4, 16), (2, 2)])  # (2, 2): many chunks per tile
def test_gradcheck_float64_parameters_and_pose(monkeypatch, tile, chunk):
    for stage in (tiles, composite):  # both read the block shape
        monkeypatch.setattr(stage, "TILE", tile)
        monkeypatch.setattr(stage, "CHUNK", chunk)
    cam = _camera(12, 10)
    cloud = _random_cloud(6, seed=3, dtype=torch.float64, spread=0.5, scale=0.12)
    w2c = cam.world_to_cam.double()
    bg = torch.tensor([0.2, 0.4, 0.6], dtype=torch.float64)

    def f(means, log_scales, quats, logits, colors, xi):
        out = render(GaussianCloud(means, log_scales, quats, logits, colors), cam, bg,
                     viewmat=w2c @ se3_exp(xi))
        return out.image, out.alpha, out.depth

    inputs = [t.clone().requires_grad_() for t in cloud.tensors().values()]
    inputs.append(torch.tensor([0.01, -0.02, 0.015, 0.02, 0.01, -0.03], dtype=torch.float64,
                               requires_grad=True))
    assert f(*inputs)[1].max() > 0.3  # the Gaussians are on screen
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)


def test_projection_gradcheck_with_clamped_and_culled_gaussians():
    cam = _camera(12, 10)
    cloud = _random_cloud(8, seed=3, dtype=torch.float64, spread=0.8, scale=0.12)
    cloud.means[0, 0] = 3.0  # far outside the field of view: x/z clamped in the Jacobian
    cloud.means[1, 2] = -4.5  # behind the camera
    intr = (cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height)
    w2c = cam.world_to_cam.double()

    def f(means, log_scales, quats, xi):
        out = projection.ProjectFn.apply(means, log_scales, quats, w2c @ se3_exp(xi), intr, 0.1)
        return out[:3]  # means2d, conics, depths

    inputs = [t.clone().requires_grad_() for t in (cloud.means, cloud.log_scales, cloud.quats)]
    inputs.append(torch.tensor([0.01, -0.02, 0.015, 0.02, 0.01, -0.03], dtype=torch.float64,
                               requires_grad=True))
    assert torch.autograd.gradcheck(f, inputs)


def test_pose_only_gradient_matches_full_gradient():
    cam = _camera(40, 30)
    cloud = _random_cloud(100, seed=8, spread=0.6)

    def pose_grad(cl):
        xi = torch.zeros(6, requires_grad=True)
        out = render(cl, cam, viewmat=cam.world_to_cam @ se3_exp(xi))
        (out.image.square().sum() + out.depth.sum()).backward()
        return xi.grad

    only = pose_grad(cloud)
    full = pose_grad(cloud.map(lambda t: t.clone().requires_grad_()))
    assert only.abs().sum() > 0
    assert torch.allclose(only, full, rtol=1e-5, atol=1e-5)


def test_viewmat_equals_transformed_cloud():
    cam = _camera(40, 30)
    cloud = _random_cloud(200, seed=2, spread=0.6)
    T = se3_exp(torch.tensor([0.1, -0.2, 0.15, 0.05, 0.1, -0.1]))
    a = render(cloud.transform(T), cam)
    b = render(cloud, cam, viewmat=cam.world_to_cam @ T)
    assert torch.allclose(a.image, b.image, atol=1e-4)
    assert torch.allclose(a.depth, b.depth, atol=1e-3)


def test_means2d_grad_and_radii():
    cam = _camera(40, 30)
    cloud = _random_cloud(50, seed=4, spread=0.6).map(lambda t: t.requires_grad_())
    out = render(cloud, cam)
    out.image.sum().backward()
    assert out.means2d.grad is not None and out.means2d.grad.shape == (50, 2)
    visible = out.radii > 0
    assert out.means2d.grad[visible].abs().sum() > 0
    assert cloud.means.grad is not None and cloud.colors.grad.abs().sum() > 0
    assert out.radii.dtype in (torch.int32, torch.int64)


def test_gaussians_behind_the_camera_are_culled():
    cam = _camera()
    cloud = _cloud([[0.0, 0.0, 0.0], [0.0, 0.0, -5.0], [0.0, 0.0, -4.0], [50.0, 0.0, 0.0]],
                   [[1.0, 0.0, 0.0]] * 4, 0.5, 0.9)
    out = render(cloud, cam)
    assert out.radii[0] > 0
    assert out.radii[1:].tolist() == [0, 0, 0]  # behind, at the centre, off screen
    alone = render(cloud.subset(torch.tensor([0])), cam)
    assert torch.equal(out.image, alone.image)


def test_everything_culled_with_gradients():
    cam = _camera()
    cloud = _cloud([[0.0, 0.0, -5.0], [0.0, 0.0, -4.5]], [[1.0, 0.0, 0.0]] * 2, 0.1, 0.9)
    cloud = cloud.map(lambda t: t.requires_grad_())
    out = render(cloud, cam)
    assert torch.equal(out.image.detach(), torch.ones(3, 25, 31))
    assert out.radii.tolist() == [0, 0]
    out.image.sum().backward()
    assert torch.equal(cloud.means.grad, torch.zeros(2, 3))


def test_no_grad_render_equals_grad_render():
    cam = _camera(64, 48)
    cloud = _random_cloud(500, seed=5, spread=0.7)
    with torch.no_grad():
        fast = render(cloud, cam)
    slow = render(cloud.map(lambda t: t.clone().requires_grad_()), cam)
    assert torch.allclose(fast.image, slow.image, atol=1e-6)
    assert torch.allclose(fast.alpha, slow.alpha, atol=1e-6)
    assert torch.allclose(fast.depth, slow.depth, atol=1e-5)
    assert torch.equal(fast.radii, slow.radii)


def test_row_bands_give_the_same_render(monkeypatch):
    cam = _camera(40, 30)
    cloud = _random_cloud(300, seed=6, spread=0.6).map(lambda t: t.requires_grad_())
    whole = render(cloud, cam)
    (whole.image.sum() + whole.depth.sum()).backward()
    grads = {k: v.grad.clone() for k, v in cloud.tensors().items()}
    for t in cloud.tensors().values():
        t.grad = None
    monkeypatch.setattr(tiles, "MAX_SLOT_PIXELS", 3 * tiles.CHUNK * tiles.TILE ** 2)
    banded = render(cloud, cam)
    (banded.image.sum() + banded.depth.sum()).backward()
    assert torch.allclose(whole.image, banded.image, atol=1e-6)
    for k, v in cloud.tensors().items():
        assert torch.allclose(v.grad, grads[k], atol=1e-4), k


def test_float64_and_bad_input():
    cam = _camera()
    out = render(_cloud([[0.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]], 0.06, 0.8, torch.float64), cam)
    assert out.image.dtype == torch.float64
    with pytest.raises(ValueError):
        render(_cloud([[0.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]], 0.06, 0.8), cam, backend="nope")
    with pytest.raises(ValueError):
        render(_cloud([[0.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]], 0.06, 0.8), cam,
               viewmat=torch.eye(3))


def _has_gsplat():
    try:
        import gsplat  # noqa: F401
    except ImportError:
        return False
    return torch.cuda.is_available()


@pytest.mark.skipif(not _has_gsplat(), reason="needs CUDA and gsplat")
def test_gsplat_backend_matches_torch():
    cam = _camera(64, 48).to("cuda")
    cloud = _random_cloud(500, seed=7, spread=0.7).to("cuda").map(lambda t: t.requires_grad_())
    a = render(cloud, cam, backend="gsplat")
    b = render(cloud, cam, backend="torch")
    # gsplat's footprint follows its 16 px tiles and its alpha clamp may differ: close, not equal
    assert (a.image - b.image).abs().mean() < 5e-3 and (a.image - b.image).abs().max() < 0.05
    assert (a.alpha - b.alpha).abs().mean() < 5e-3
    a.image.sum().backward()
    assert a.means2d.grad is not None and a.means2d.grad.shape == (500, 2)
