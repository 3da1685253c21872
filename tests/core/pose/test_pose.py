import math
from dataclasses import replace
from types import SimpleNamespace

import pytest
import torch

from core.anomaly import Detector
from core.geometry import Camera
from core.geometry.se3 import pose_errors, se3_exp
from core.io.images import resize_image
from core.pose import CoarseSearch, RefineConfig, refine
from core.pose.lm import Level, cloud_at_scale, irls_weights, robust_cost
from core.splat import GaussianCloud, render


def blob_scene(n=1500, seed=0):
    g = torch.Generator().manual_seed(seed)
    pts = torch.randn(n, 3, generator=g) * 0.35
    pts[:, 0] *= 1.6  # not symmetric: the pose is determined
    pts[:, 2] += 0.3 * (pts[:, 0] > 0).float()
    return GaussianCloud.from_points(pts, torch.rand(n, 3, generator=g), 0.05, opacity=0.8)


def test_a_shrunk_level_renders_like_the_full_render_shrunk():
    """Gaussians smaller than a coarse level's pixel are spread by the filter, not grown: at
    a quarter of the size the render matches the full-size render shrunk as the query is
    (without the opacity scaling, a real photo's model rendered too dark and thick there)."""
    g = torch.Generator().manual_seed(4)
    pts = torch.randn(3000, 3, generator=g) * 0.4
    cloud = GaussianCloud.from_points(pts, torch.rand(3000, 3, generator=g), 0.006, opacity=0.6)
    full = Camera.look_at([0, -4, 1], [0, 0, 0], [0, 0, 1], math.radians(40), 128, 128)
    small = full.scaled(32, 32)
    with torch.no_grad():
        shrunk = resize_image(render(cloud, full).image, 32, 32)
        spread = render(cloud_at_scale(cloud, 0.25, small), small).image
        grown = render(replace(cloud, low_pass=cloud_at_scale(cloud, 0.25, small).low_pass),
                       small).image
    err, naive = float((spread - shrunk).abs().mean()), float((grown - shrunk).abs().mean())
    assert err < 0.5 * naive and err < 0.02, (err, naive)
    assert cloud_at_scale(cloud, 1.0, full) is cloud


def test_a_supersampled_level_renders_the_full_render_shrunk():
    """A coarse level rendered at twice its side and shrunk is closer to the query shrunk
    from the full render than the shrunk cloud's own render; rendered at the query's size
    it is that shrunk render exactly; alpha and depth are shrunk to the level too."""
    g = torch.Generator().manual_seed(4)
    pts = torch.randn(3000, 3, generator=g) * 0.4
    cloud = GaussianCloud.from_points(pts, torch.rand(3000, 3, generator=g), 0.006, opacity=0.6)
    full = Camera.look_at([0, -4, 1], [0, 0, 0], [0, 0, 1], math.radians(40), 128, 128)
    with torch.no_grad():
        query = render(cloud, full).image
        errors = {}
        for k in (1, 2, 4):
            level = Level(cloud, full, query, 32, 0.0, torch.ones(3), supersample=k)
            r, out = level.evaluate(full.world_to_cam)
            assert out.image.shape[-2:] == out.alpha.shape[-2:] == out.depth.shape[-2:] == (32, 32)
            errors[k] = float(r.pow(2).mean())
    assert errors[4] < 1e-10 < errors[2] < 0.7 * errors[1], errors
    with pytest.raises(ValueError, match="supersample"):
        RefineConfig(supersample=0)


def perturbed_case():
    """(cloud, start camera, truth world_to_cam, query): the blob scene seen from a pose
    0.07 rad and 0.11 from ``start`` (twist: rotation first), 48 px."""
    torch.manual_seed(0)
    cloud = blob_scene()
    start = Camera.look_at([0, -4, 1], [0, 0, 0], [0, 0, 1], math.radians(40), 48, 48)
    truth = se3_exp(torch.tensor([0.04, -0.03, 0.05, 0.08, -0.05, 0.06])) @ start.world_to_cam
    with torch.no_grad():
        query = render(cloud, start.with_pose(truth)).image
    return cloud, start, truth, query


@pytest.mark.parametrize("jacobians", [("flow", "fd"), ("flow", "flow"), ("fd", "fd")])
@pytest.mark.parametrize("supersample", [1, 2])
def test_lm_refinement_recovers_a_small_perturbation(jacobians, supersample):
    cloud, start, truth, query = perturbed_case()
    before = pose_errors(start.cam_to_world, torch.linalg.inv(truth))
    config = RefineConfig(levels=(24, 48), iterations=(10, 6), blur_sigma=(1.0, 0.5),
                          jacobians=jacobians, supersample=supersample)
    res = refine(cloud, [start], query, config)
    rot, trans = pose_errors(res.cam_to_world, torch.linalg.inv(truth))
    assert before[0] > 0.05
    assert rot < 2e-3 and trans < 1e-2, (rot, trans)
    assert res.renders > 0 and res.loss < 0.01


def test_a_failing_flow_jacobian_falls_back_to_finite_differences(monkeypatch):
    cloud = blob_scene()
    start = Camera.look_at([0, -4, 1], [0, 0, 0], [0, 0, 1], math.radians(40), 32, 32)
    truth = se3_exp(torch.tensor([0.03, -0.02, 0.03, 0.05, -0.03, 0.04])) @ start.world_to_cam
    with torch.no_grad():
        query = render(cloud, start.with_pose(truth)).image
    flow_jacobian = Level.flow_jacobian

    def uphill(self, out, base):  # a flow Jacobian whose steps never descend
        return -flow_jacobian(self, out, base)

    monkeypatch.setattr(Level, "flow_jacobian", uphill)
    config = RefineConfig(levels=(32,), iterations=(12,), blur_sigma=(1.0,), jacobians=("flow",))
    res = refine(cloud, [start], query, config)
    rot, trans = pose_errors(res.cam_to_world, torch.linalg.inv(truth))
    assert rot < 5e-3 and trans < 2e-2, (rot, trans)


def test_lm_picks_the_better_hypothesis():
    cloud = blob_scene(seed=1)
    good = Camera.look_at([0, -4, 1], [0, 0, 0], [0, 0, 1], math.radians(40), 32, 32)
    bad = Camera.look_at([4, 0, 1], [0, 0, 0], [0, 0, 1], math.radians(40), 32, 32)
    with torch.no_grad():
        query = render(cloud, good).image
    res = refine(cloud, [bad, good], query, RefineConfig(levels=(16, 32), iterations=(6, 3),
                                                         blur_sigma=(1.0, 0.5),
                                                         jacobians=("flow", "fd")))
    assert res.hypothesis == 1
    # the other start (90 deg round) screened worse: a positive margin to that basin
    assert res.diagnostics.basin_margin is not None and res.diagnostics.basin_margin > 0
    alone = refine(cloud, [good], query, RefineConfig(levels=(16, 32), iterations=(6, 3),
                                                      blur_sigma=(1.0, 0.5),
                                                      jacobians=("flow", "fd")))
    assert alone.diagnostics.basin_margin is None  # no other basin to compare with


def test_basin_margin_compares_the_winner_with_other_basins_only():
    from core.pose.lm import basin_margin

    base = Camera.look_at([0, -4, 1], [0, 0, 0], [0, 0, 1], math.radians(40), 32, 32)
    near = se3_exp(torch.tensor([0.0, 0.0, 0.02, 0.0, 0.0, 0.0])) @ base.world_to_cam
    turned = Camera.look_at([4, 0, 1], [0, 0, 0], [0, 0, 1], math.radians(40), 32, 32)
    screened = [(base.world_to_cam, 2.0), (near, 1.0), (turned.world_to_cam, 3.0)]
    # the near pose (same basin) screened better but does not count; the turned one does
    assert basin_margin(screened, 0) == pytest.approx(0.5)
    assert basin_margin(screened, 2) == pytest.approx(1.0 / 3.0 - 1.0)  # another was better
    assert basin_margin(screened[:2], 0) is None


def test_flow_jacobian_agrees_with_finite_differences():
    cloud = blob_scene(seed=3)
    cam = Camera.look_at([0, -4, 1], [0, 0, 0], [0, 0, 1], math.radians(40), 48, 48)
    with torch.no_grad():
        query = render(cloud, cam).image
        level = Level(cloud, cam, query, 48, 1.0, torch.ones(3))
        w2c = level.camera.world_to_cam
        T = se3_exp(torch.tensor([0.01, -0.02, 0.01, 0.02, 0.01, -0.03]))
        r, out = level.evaluate(w2c @ T)
        J = level.flow_jacobian(out, w2c)
        h = 1e-3
        for k in range(6):
            step = torch.zeros(6)
            step[k] = h
            fd = (level.residual(w2c @ se3_exp(step) @ T) - r) / h
            cos = torch.nn.functional.cosine_similarity(J[:, k], fd, 0)
            assert cos > 0.8, (k, float(cos))
            assert 0.5 < float(J[:, k].norm() / fd.norm()) < 1.5


def test_refine_config_checks_its_levels():
    with pytest.raises(ValueError, match="one entry per level"):
        RefineConfig(levels=(16, 32), iterations=(6, 3), blur_sigma=(1.0, 0.5))
    with pytest.raises(ValueError, match="unknown Jacobian"):
        RefineConfig(levels=(16,), iterations=(6,), blur_sigma=(1.0,), jacobians=("ad",))
    with pytest.raises(ValueError, match="finalists"):
        RefineConfig(finalists=0)
    with pytest.raises(ValueError, match="outlier_width"):
        RefineConfig(outlier_width=4)
    with pytest.raises(ValueError, match="robust_scale"):
        RefineConfig(robust_scale=0.0)
    assert RefineConfig(robust_scale=None).robust_scale is None


def test_paper_refinement_reduces_the_loss():
    cloud = blob_scene(seed=2)
    start = Camera.look_at([0, -4, 1], [0, 0, 0], [0, 0, 1], math.radians(40), 32, 32)
    truth = se3_exp(torch.tensor([0.02, 0.0, -0.02, 0.03, 0.0, 0.0])) @ start.world_to_cam
    with torch.no_grad():
        query = render(cloud, start.with_pose(truth)).image
    res = refine(cloud, [start], query, RefineConfig(method="paper", steps=60))
    before = pose_errors(start.cam_to_world, torch.linalg.inv(truth))[0]
    after = pose_errors(res.cam_to_world, torch.linalg.inv(truth))[0]
    assert res.renders == 61 and after < 0.5 * before


def test_coarse_search_finds_the_training_view(tiny_model):
    det = Detector.load(tiny_model)
    for k in (0, 7, 20):
        view = det.model.train_views[k]
        hyps = det.coarse.search(view.image)
        assert hyps[0].view_index == k
        rot, trans = pose_errors(hyps[0].camera.cam_to_world, view.camera.cam_to_world)
        assert rot < 0.02 and trans < 0.05


def test_pnp_starts_lie_closer_to_held_out_views_than_their_training_views(tiny_model):
    det = Detector.load(tiny_model)
    plain = det.coarse
    assert plain.config.pnp and plain.config.pnp_min_side > 40  # off at the test's 40 px
    lifted = CoarseSearch(plain.views, plain.descriptors, plain.extractor,
                          replace(plain.config, pnp_min_side=0), depth_of=det.view_depth)
    unlifted = CoarseSearch(plain.views, plain.descriptors, plain.extractor,
                            replace(plain.config, pnp=False), depth_of=det.view_depth)
    errors = {"plain": [], "pnp": []}
    for view in det.model.holdout_views:
        starts = {"plain": plain.search(view.image), "pnp": lifted.search(view.image)}
        assert all(torch.equal(a.camera.world_to_cam, b.camera.world_to_cam)  # no PnP below
                   for a, b in zip(starts["plain"], unlifted.search(view.image), strict=True))
        for name, hyps in starts.items():
            errors[name].append(min(pose_errors(h.camera.cam_to_world,
                                                view.camera.cam_to_world)[0] for h in hyps))
    # held-out views lie between training views: the nearest is 0.1-0.3 rad away, and the
    # 3D points of its render give the query's own pose
    assert sum(errors["pnp"]) < 0.5 * sum(errors["plain"]), errors
    assert min(errors["pnp"]) < 0.03, errors


def test_detector_pose_on_a_held_out_view(tiny_model):
    det = Detector.load(tiny_model)
    view = det.model.holdout_views[1]
    pose, timings = det.estimate_pose(view.image)
    rot, trans = pose_errors(pose.cam_to_world, view.camera.cam_to_world)
    assert rot < 0.05 and trans < 0.15, (rot, trans)
    assert set(timings) == {"coarse", "refine"}


def test_levels_are_clamped_to_the_query_size():
    from core.pose.lm import levels_for

    config = RefineConfig()
    assert [lv[0] for lv in levels_for(config, 128)] == [32, 64, 128, 128]
    small = levels_for(config, 48)
    assert [lv[0] for lv in small] == [32, 48, 48, 48]
    # each level keeps its own steps, blur and Jacobian: the coarse-to-fine schedule runs
    # at the query's size
    assert [lv[1:] for lv in small] == list(zip(config.iterations, config.blur_sigma,
                                                config.jacobians))


def test_blobs_are_masked_only_at_levels_finer_than_the_unmasked_ones():
    from core.pose.lm import masked_levels, working_masked_levels

    working = working_masked_levels
    assert list(working(RefineConfig(), 128)) == [2, 3]
    assert list(working(RefineConfig(), 400)) == [2, 3]
    assert list(working(RefineConfig(), 96)) == [2, 3]  # 96 px is finer than 64
    assert list(working(RefineConfig(), 64)) == []  # all clamped to 64: not masked
    assert list(working(RefineConfig(), 48)) == []
    assert list(working(RefineConfig(outlier_from_level=1), 64)) == [1, 2, 3]
    assert list(working(RefineConfig(outlier_from_level=0), 48)) == [0, 1, 2, 3]
    assert list(working(RefineConfig(outlier_from_level=None), 128)) == []
    # with coarse_outliers, the coarse levels are masked too, where the working size is
    coarse = RefineConfig(coarse_outliers=True)
    assert list(masked_levels(coarse, 128)) == [0, 1, 2, 3]
    assert list(masked_levels(coarse, 64)) == []
    assert list(masked_levels(replace(coarse, outlier_from_level=None), 128)) == []
    assert list(masked_levels(RefineConfig(), 128)) == [2, 3]


def planted_starts():
    """A small cloud, four starts with their index planted in the translation's x (for
    fakes to read), and a three-level configuration with two finalists."""
    cloud = blob_scene(50)
    base = Camera.look_at([0, -4, 1], [0, 0, 0], [0, 0, 1], math.radians(40), 48, 48)
    starts = []
    for i in range(4):
        w2c = base.world_to_cam.clone()
        w2c[0, 3] = float(i)
        starts.append(base.with_pose(w2c))
    config = RefineConfig(levels=(16, 32, 48), iterations=(6, 4, 2), blur_sigma=(1, 1, 0),
                          jacobians=("flow", "flow", "fd"), finalists=2,
                          outlier_from_level=None)
    return cloud, starts, config


def test_finalists_are_chosen_at_the_second_level(monkeypatch):
    """Screening ranks the starts at the first level; the ``finalists`` lowest run the
    second level, and the lowest there goes on, even if it screened worse. The ranking is
    on the unmasked costs: a masked cost, in the reverse order here, would let a wrong
    pose hide its own disagreement."""
    import core.pose.lm as refine_module

    # cost per (level side, start index): start 2 screens best but is wrong at 32 px
    costs = {16: [0.3, 0.2, 0.1, 0.4], 32: [0.9, 0.5, 0.8, 0.0]}
    calls, scales = [], []

    def fake(level, w2c, T, config, max_iter, state, jacobian, mask_outliers=False):
        i = int(w2c[0, 3].item())  # the start's index, planted in its translation
        calls.append((level.camera.width, i))
        scales.append((level.camera.width, config.robust_scale))
        unmasked = costs.get(level.camera.width, [0.0] * 4)[i]
        return T, 1.0 - unmasked, unmasked, True, 0.0

    monkeypatch.setattr(refine_module, "lm_iterations", fake)
    cloud, starts, config = planted_starts()
    res = refine(cloud, starts, torch.ones(3, 48, 48), config)
    assert res.diagnostics.screen_costs == [0.3, 0.2, 0.1, 0.4]  # in the starts' order
    # screening of all four, then the two lowest (2, then 1) at 32 px, then 1 goes on
    assert calls == [(16, 0), (16, 1), (16, 2), (16, 3), (32, 2), (32, 1), (48, 1)]
    assert res.hypothesis == 1
    # the screening ranks on plain squares, the levels after it on the Cauchy loss
    assert set(scales) == {(16, None), (32, 0.1), (48, 0.1)}
    one = refine(cloud, starts, torch.ones(3, 48, 48), replace(config, finalists=1))
    assert one.hypothesis == 2  # the screening's choice when there is no second round


def test_finalists_run_to_the_end_and_the_photometric_loss_chooses(monkeypatch):
    """With ``finalists_to_end`` every finalist runs every level, and the lowest photometric
    loss at the working size wins: here start 3 is lowest at the second level (where the
    default would choose it) and start 2 has the lowest loss."""
    import core.pose.lm as refine_module

    costs = {16: [0.3, 0.2, 0.1, 0.4], 32: [0.9, 0.5, 0.8, 0.0], 48: [0.9, 0.6, 0.2, 0.9]}
    losses = [0.5, 0.4, 0.1, 0.3]  # per start, read off the render's planted brightness
    calls = []

    def fake(level, w2c, T, config, max_iter, state, jacobian, mask_outliers=False):
        i = int(w2c[0, 3].item())
        calls.append((level.camera.width, i))
        c = costs[level.camera.width][i]
        return T, 1.0 - c, c, True, 0.0

    def fake_render(cloud, camera, background, viewmat=None):
        i = int((camera.world_to_cam if viewmat is None else viewmat)[0, 3].item())
        return SimpleNamespace(image=torch.full((3, 48, 48), float(i)))

    monkeypatch.setattr(refine_module, "lm_iterations", fake)
    monkeypatch.setattr(refine_module, "render", fake_render)
    monkeypatch.setattr(refine_module, "photometric_loss", lambda img, q: losses[int(img[0, 0, 0])])
    cloud, starts, config = planted_starts()
    config = replace(config, finalists=4)
    assert refine(cloud, starts, torch.ones(3, 48, 48), config).hypothesis == 3
    calls.clear()
    res = refine(cloud, starts, torch.ones(3, 48, 48), replace(config, finalists_to_end=True))
    assert res.hypothesis == 2 and res.loss == 0.1
    # screening, then each finalist in its screening order through both later levels
    assert calls == [(16, 0), (16, 1), (16, 2), (16, 3), (32, 2), (48, 2), (32, 1), (48, 1),
                     (32, 0), (48, 0), (32, 3), (48, 3)]


def test_outlier_mask_keeps_thin_edges_and_drops_blobs():
    cloud = blob_scene()
    cam = Camera.look_at([0, -4, 1], [0, 0, 0], [0, 0, 1], math.radians(40), 48, 48)
    with torch.no_grad():
        query = render(cloud, cam).image.clone()
    query[:, 10:16, 20:26] = 0.0  # a 6 px defect
    query[:, 30, 5:40] = 0.0  # a 1 px line: like an edge off by a pixel
    level = Level(cloud, cam, query, 48, 0.0, torch.ones(3))
    share = level.mask_outliers(level.residual(cam.world_to_cam), threshold=0.2, width=3)
    weight = level.weight.view(3, 48, 48)[0]
    assert weight[10:16, 20:26].eq(0).all()  # the blob, dilated by 3 px
    assert weight[7:19, 17:29].eq(0).all() and weight[6, 23] == 1
    assert weight[30, 5:40].eq(1).all()  # the line stays
    assert share == pytest.approx(float(weight.eq(0).float().mean()))
    r, _ = level.evaluate(cam.world_to_cam)
    assert r.view(3, 48, 48)[:, 10:16, 20:26].abs().max() == 0  # masked out of the residual
    clean = Level(cloud, cam, render(cloud, cam).image.detach(), 48, 0.0, torch.ones(3))
    assert clean.mask_outliers(clean.residual(cam.world_to_cam), 0.2, 3) == 0.0
    assert clean.weight is None


def painted_defect_case():
    """(cloud, start, truth world_to_cam, query, config): the query at a small offset
    from ``start`` with a dark 10 px blob painted on it, and a three-level config with
    neither a mask nor the Cauchy residual."""
    cloud = blob_scene()
    start = Camera.look_at([0, -4, 1], [0, 0, 0], [0, 0, 1], math.radians(40), 48, 48)
    truth = se3_exp(torch.tensor([0.02, -0.01, 0.02, 0.03, -0.02, 0.02])) @ start.world_to_cam
    with torch.no_grad():
        query = render(cloud, start.with_pose(truth)).image.clone()
    query[:, 16:26, 14:24] = torch.tensor([0.05, 0.05, 0.4])[:, None, None]
    config = RefineConfig(levels=(24, 48, 48), iterations=(8, 8, 4), blur_sigma=(1.0, 0.5, 0.0),
                          jacobians=("flow", "fd", "fd"), outlier_from_level=None,
                          robust_scale=None)
    return cloud, start, truth, query, config


def test_masking_a_defect_keeps_the_pose():
    """A dark blob painted on the query pulls the unmasked optimum away from the truth."""
    cloud, start, truth, query, plain_config = painted_defect_case()
    masked = refine(cloud, [start], query, replace(plain_config, outlier_from_level=1))
    plain = refine(cloud, [start], query, plain_config)
    err_masked = pose_errors(masked.cam_to_world, torch.linalg.inv(truth))
    err_plain = pose_errors(plain.cam_to_world, torch.linalg.inv(truth))
    assert masked.diagnostics.masked_share > 0.03
    assert err_masked[0] < 2e-3 and err_masked[1] < 1e-2, err_masked
    assert err_plain[1] > 2 * err_masked[1], (err_plain, err_masked)


def test_the_cauchy_residual_keeps_the_pose_where_a_defect_pulls_the_squared_one():
    """The same painted defect without any mask: the squared residual follows the blob, the
    Cauchy residual (IRLS) counts its pixels only logarithmically and stays at the truth."""
    cloud, start, truth, query, plain_config = painted_defect_case()
    robust = refine(cloud, [start], query,
                    replace(plain_config, robust_scale=0.1, robust_from_level=0))
    plain = refine(cloud, [start], query, plain_config)
    err_robust = pose_errors(robust.cam_to_world, torch.linalg.inv(truth))
    err_plain = pose_errors(plain.cam_to_world, torch.linalg.inv(truth))
    assert err_robust[0] < 3e-3 and err_robust[1] < 1.5e-2, err_robust
    assert err_plain[1] > 2 * err_robust[1], (err_plain, err_robust)


def test_the_cauchy_cost_is_the_squared_one_for_small_residuals():
    r = torch.tensor([1e-3, -2e-3, 5e-3])
    assert robust_cost(r, 0.1) == pytest.approx(robust_cost(r, None), rel=3e-3)
    big = torch.tensor([1.0])
    assert robust_cost(big, 0.1) < 0.1 * robust_cost(big, None)
    assert irls_weights(torch.tensor([0.0, 0.1]), 0.1).tolist() == pytest.approx([1.0, 0.5])


def test_a_wrong_top_retrieval_on_a_near_symmetric_part_keeps_the_right_basin():
    """A part that looks the same turned half-way round, but for a small red knob: the
    retrieval ranks the turned twin first (planted: its descriptor matches the query best),
    and still the right view is among the coarse starts and refinement ends there; the
    twin, refined alone, ends with a higher residual (a lower confidence) and its basin is
    the winner's rival in the margin."""
    from core.io.views import View
    from core.pose.coarse import CoarseConfig, CoarseSearch

    g = torch.Generator().manual_seed(3)
    half = torch.randn(700, 3, generator=g) * torch.tensor([0.45, 0.3, 0.35])
    colours = torch.rand(700, 3, generator=g)
    twin = half * torch.tensor([-1.0, -1.0, 1.0])  # turned 180 deg about z
    knob = torch.tensor([0.55, 0.0, 0.25]) + 0.04 * torch.randn(40, 3, generator=g)
    red = torch.tensor([[0.9, 0.1, 0.1]]).expand(40, 3)
    cloud = GaussianCloud.from_points(torch.cat([half, twin, knob]),
                                      torch.cat([colours, colours, red]), 0.05, opacity=0.8)

    def cam(azimuth):
        eye = [4 * math.cos(azimuth), 4 * math.sin(azimuth), 1.0]
        return Camera.look_at(eye, [0, 0, 0], [0, 0, 1], math.radians(40), 48, 48)

    azimuths = [2 * math.pi * k / 12 for k in range(12)]
    with torch.no_grad():
        views = [View(render(cloud, cam(a)).image, cam(a), str(k)) for k, a in enumerate(azimuths)]
        truth = cam(azimuths[0] + 0.06)
        query = render(cloud, truth).image
    descriptors = torch.eye(12)

    class PlantedRetrieval:  # the query looks most like the twin (view 6), then view 0
        def global_descriptor(self, images):
            d = torch.zeros(len(images), 12)
            d[:, 6], d[:, 0] = 1.0, 0.9
            return d

    search = CoarseSearch(views, descriptors, PlantedRetrieval(), CoarseConfig(top_k=4))
    hyps = search.search(query)
    assert int(torch.argmax(descriptors @ PlantedRetrieval().global_descriptor(query[None])[0])) == 6
    near = [pose_errors(h.camera.cam_to_world, truth.cam_to_world)[0] < 0.1 for h in hyps]
    assert any(near), [h.view_index for h in hyps]

    config = RefineConfig(levels=(24, 48), iterations=(8, 6), blur_sigma=(1.0, 0.5),
                          jacobians=("flow", "fd"))
    res = refine(cloud, [h.camera for h in hyps], query, config)
    rot, trans = pose_errors(res.cam_to_world, truth.cam_to_world)
    assert rot < 0.01 and trans < 0.04, (rot, trans, hyps[res.hypothesis].view_index)
    assert res.diagnostics.basin_margin is not None and res.diagnostics.basin_margin > 0
    turned = refine(cloud, [views[6].camera], query, config)
    assert pose_errors(turned.cam_to_world, truth.cam_to_world)[0] > 2.5  # the twin's basin
    assert turned.loss > res.loss


def test_a_refinement_stopped_at_its_iteration_limit_goes_on_through_the_masked_levels():
    """With one LM step per working-size level the refinement stops short of the truth
    (not converged); ``repeat_unconverged`` runs those levels again until it converges, and
    changes nothing where it converged."""
    cloud, start, truth, query = perturbed_case()
    short = RefineConfig(levels=(24, 48, 48), iterations=(2, 1, 1), blur_sigma=(1.0, 0.5, 0.0),
                         jacobians=("flow", "fd", "fd"), outlier_from_level=1,
                         repeat_unconverged=0)
    once = refine(cloud, [start], query, short)
    again = refine(cloud, [start], query, replace(short, repeat_unconverged=20))
    err_once = pose_errors(once.cam_to_world, torch.linalg.inv(truth))
    err_again = pose_errors(again.cam_to_world, torch.linalg.inv(truth))
    assert not once.converged and again.converged
    assert err_again[0] < 0.5 * err_once[0] and err_again[0] < 3e-3, (err_once, err_again)
    assert again.renders > once.renders
    # converged refinements are left alone
    full = RefineConfig(levels=(24, 48), iterations=(10, 6), blur_sigma=(1.0, 0.5),
                        jacobians=("flow", "fd"), outlier_from_level=1)
    a = refine(cloud, [start], query, replace(full, repeat_unconverged=0))
    b = refine(cloud, [start], query, replace(full, repeat_unconverged=3))
    assert a.converged and torch.equal(a.world_to_cam, b.world_to_cam) and a.renders == b.renders
    with pytest.raises(ValueError, match="repeat_unconverged"):
        RefineConfig(repeat_unconverged=-1)
