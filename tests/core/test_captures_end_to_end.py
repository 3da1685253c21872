"""A capture in a real rig's formats, trained and inspected end to end: the tiny generated
class cropped to portrait (the principal point moves with the crop) and written as a
COLMAP text model with an OPENCV lens, then as a scene model."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from core.anomaly import Detector
from core.anomaly.detect import NORMAL_ERROR
from core.evaluation.evaluate import pose_errors
from core.geometry.distortion import Distortion, distort_pixels
from core.io import load_test_items, load_train_views
from core.io.layouts import seed_points
from core.splat import render
from core.training import build_model
from core.training.train import psnr
from tests.conftest import tiny_train_config
from tests.core.io.test_capture import _quat_wxyz

CROP = 5  # px cut from each side: 40x40 -> 30x40
LENS = Distortion("OPENCV", (-0.08, 0.01, 0.0, 0.0))


@pytest.fixture(scope="module")
def colmap_capture(tiny_class, tmp_path_factory):
    return write_colmap_capture(tiny_class, tmp_path_factory.mktemp("colmap"))


def write_colmap_capture(tiny_class, root):
    """Every training view of the tiny class, cropped, distorted by LENS, as COLMAP text."""
    (root / "images").mkdir()
    (root / "sparse" / "0").mkdir(parents=True)
    views = load_train_views(tiny_class)
    cam = views[0].camera
    w, h = cam.width - 2 * CROP, cam.height
    cx, cy = cam.cx - CROP, cam.cy
    (root / "sparse/0/cameras.txt").write_text(
        f"1 OPENCV {w} {h} {cam.fx} {cam.fy} {cx} {cy} {' '.join(map(str, LENS.coeffs))}\n")
    # the distorted photo: sample the pinhole image where the lens sends each pixel
    from core.geometry.camera import Camera
    pin = Camera(cam.fx, cam.fy, cx, cy, w, h, torch.eye(4))
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64) + 0.5
    grid = np.stack([xx.ravel(), yy.ravel()], 1)
    # invert the lens numerically: find ideal pixels whose distorted position is each pixel
    ideal = grid.copy()
    for _ in range(20):
        ideal += grid - distort_pixels(ideal, pin, LENS)
    mx = (ideal[:, 0] - 0.5 + CROP).reshape(h, w).astype(np.float32)
    my = (ideal[:, 1] - 0.5).reshape(h, w).astype(np.float32)
    lines = []
    for i, v in enumerate(views):
        img = (v.image.permute(1, 2, 0).numpy()[:, :, ::-1] * 255).astype(np.uint8)
        photo = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        cv2.imwrite(str(root / "images" / f"{i:03d}.png"), photo)
        m = v.camera.world_to_cam.double().numpy()
        q, t = _quat_wxyz(m[:3, :3]), m[:3, 3]
        lines += [f"{i + 1} {' '.join(map(str, q))} {' '.join(map(str, t))} 1 {i:03d}.png", ""]
    (root / "sparse/0/images.txt").write_text("\n".join(lines) + "\n")
    (root / "sparse/0/points3D.txt").write_text("")
    return root


def test_a_portrait_colmap_capture_with_a_lens_trains_and_finds_its_held_out_poses(
        colmap_capture):
    views = load_train_views(colmap_capture, 30)
    assert tuple(views[0].image.shape) == (3, 40, 30)
    model = build_model(views, tiny_train_config(), points=seed_points(colmap_capture))
    assert model.metadata["training"]["holdout_psnr"] > 20
    # calibrated on the portrait held-out photos, pseudo-defects and normal-error field too
    assert model.metadata["calibration"]["pseudo_defects"] and NORMAL_ERROR in model.extras
    det = Detector(model)
    assert det.working_size == (30, 40)
    items = load_test_items(colmap_capture, det.working_size)
    # the geometry holds end to end (crop, lens, COLMAP's pose, normalisation): the model
    # renders the held-out photos at their given cameras (a principal point 5 px off, or
    # the lens left in, costs 5-10 dB here)
    quality = sorted(psnr(render(model.cloud, it.camera).image.clamp(0, 1), it.image)
                     for it in items[:6])
    assert quality[3] > 20, quality
    errors = []
    for it in items[:6]:
        res = det.detect(it.image)
        assert res.anomaly_map.shape == (40, 30) and res.background == "white"
        errors.append(pose_errors(res.cam_to_world, it.camera.cam_to_world)[0])
    # a 40 px model trained on 91 views finds about half of its held-out poses
    assert sum(r < 0.1 for r in errors) >= 3, errors


def test_a_scene_model_takes_the_whole_image(colmap_capture):
    cfg = tiny_train_config(mode="scene", iterations=400)
    views = load_train_views(colmap_capture, 30)
    model = build_model(views, cfg, calibrate_model=False)
    assert model.metadata["config"]["mode"] == "scene"
    assert model.metadata["training"]["background_rules"] == {"scene": len(views)}
    det = Detector(model)
    res = det.detect(load_test_items(colmap_capture, det.working_size)[0].image)
    assert res.background == "scene" and math.isfinite(res.score)
    with pytest.raises(ValueError, match="scene model has no background"):
        det.set_background(torch.ones(3, 40, 30))
