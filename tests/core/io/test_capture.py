"""Real-capture readers: nerfstudio / instant-ngp, COLMAP (text, through pycolmap), NeuS.

Each format is written here from one camera (portrait, off-centre principal point, fx != fy)
and must give back the same camera: a world point projects to the same pixel through every
reader. Undistortion is checked by where dots end up."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from core.geometry.camera import GL_TO_CV, Camera
from core.geometry.distortion import Distortion, distort_pixels, opencv_K, undistort
from core.io import DatasetError, detect_layout, load_test_items, load_train_views
from core.io.capture import CaptureFrame, load_capture_view
from core.io.layouts import capture_similarity

W, H = 30, 40  # portrait
FX, FY, CX, CY = 41.0, 43.5, 14.2, 21.7
DTU = Path(__file__).resolve().parents[3] / ".." / "shared" / "data" / "dtu_scan37"


def _rotation(axis, angle) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(axis, np.float64) * angle)[0]


def _w2c(i: int) -> np.ndarray:
    """A camera looking roughly at the origin from distance ~4."""
    R = _rotation([0.2, 1.0, 0.1], 0.4 * i) @ _rotation([1.0, 0.0, 0.0], 0.1)
    m = np.eye(4)
    m[:3, :3] = R
    m[:3, 3] = [0.05 * i, -0.03, 4.0]
    return m


def _project(cam: Camera, x: np.ndarray) -> np.ndarray:
    p = cam.world_to_cam.double() @ torch.tensor([*x, 1.0], dtype=torch.float64)
    return np.array([cam.fx * p[0] / p[2] + cam.cx, cam.fy * p[1] / p[2] + cam.cy])


def _image(i: int) -> np.ndarray:
    img = np.full((H, W, 3), 255, np.uint8)
    cv2.circle(img, (10 + i, 15), 5, (0, 0, 200), -1)
    return img


def _quat_wxyz(R: np.ndarray) -> list[float]:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return [w, x, y, z]


def write_nerfstudio(root: Path, n: int = 3, **extra) -> Path:
    (root / "images").mkdir(parents=True)
    frames = []
    for i in range(n):
        cv2.imwrite(str(root / "images" / f"f{i}.png"), _image(i))
        c2w_gl = np.linalg.inv(_w2c(i)) @ GL_TO_CV.numpy()
        frames.append({"file_path": f"images/f{i}.png", "transform_matrix": c2w_gl.tolist()})
    meta = {"fl_x": FX, "fl_y": FY, "cx": CX, "cy": CY, "w": W, "h": H,
            "camera_model": "OPENCV", "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
            "aabb_scale": 16, "applied_transform": np.eye(4)[:3].tolist(), "frames": frames,
            **extra}
    (root / "transforms.json").write_text(json.dumps(meta))
    return root


def write_colmap(root: Path, n: int = 3) -> Path:
    (root / "images").mkdir(parents=True)
    (root / "sparse" / "0").mkdir(parents=True)
    (root / "sparse/0/cameras.txt").write_text(f"1 PINHOLE {W} {H} {FX} {FY} {CX} {CY}\n")
    lines = []
    for i in range(n):
        cv2.imwrite(str(root / "images" / f"f{i}.png"), _image(i))
        m = _w2c(i)
        q, t = _quat_wxyz(m[:3, :3]), m[:3, 3]
        lines += [f"{i + 1} {' '.join(map(str, q))} {' '.join(map(str, t))} 1 f{i}.png", ""]
    (root / "sparse/0/images.txt").write_text("\n".join(lines) + "\n")
    (root / "sparse/0/points3D.txt").write_text("1 0.1 0.2 0.3 255 0 0 0.5\n")
    return root


SCALE = np.array([[2.0, 0, 0, 0.3], [0, 2.0, 0, -0.1], [0, 0, 2.0, 0.2], [0, 0, 0, 1]])


def write_neus(root: Path, n: int = 3, masks: bool = True) -> Path:
    """The same cameras in NeuS's normalised world: X_world = SCALE @ X_norm."""
    (root / "image").mkdir(parents=True)
    if masks:
        (root / "mask").mkdir()
    K = np.array([[FX, 0, CX - 0.5], [0, FY, CY - 0.5], [0, 0, 1.0]])
    arrays = {}
    for i in range(n):
        cv2.imwrite(str(root / "image" / f"{i:06d}.png"), _image(i))
        if masks:
            m = np.zeros((H, W), np.uint8)
            m[5:30, 3:25] = 255
            cv2.imwrite(str(root / "mask" / f"{i:03d}.png"), m)
        P = np.eye(4)
        P[:3, :4] = K @ _w2c(i)[:3, :4]
        arrays[f"world_mat_{i}"] = P
        arrays[f"scale_mat_{i}"] = SCALE
    np.savez(root / "cameras_sphere.npz", **arrays)
    return root


@pytest.mark.parametrize("writer,layout", [(write_nerfstudio, "capture"),
                                           (write_colmap, "colmap"), (write_neus, "neus")])
def test_a_world_point_projects_to_the_same_pixel_through_every_reader(tmp_path, writer,
                                                                      layout):
    root = writer(tmp_path / layout, n=9)
    assert detect_layout(root) == layout
    train, test = load_train_views(root), load_test_items(root)
    assert len(train) == 7 and len(test) == 2  # views 0 and 8 held out
    assert [Path(t.name).stem.lstrip("f0") or "0" for t in test] == ["0", "8"]
    x_world = np.array([0.2, -0.3, 0.1])
    if layout == "neus":  # NeuS's own normalised world
        x = np.linalg.solve(SCALE, [*x_world, 1.0])[:3]
    else:  # re-centred on what the cameras look at, median camera distance 3
        sim = capture_similarity(root)
        assert np.linalg.norm(sim.centre) < 0.3 and sim.scale == pytest.approx(0.75, rel=0.05)
        x = sim.points(x_world[None])[0]
    for i, cam in ((1, train[0].camera), (0, test[0].camera)):
        assert (cam.width, cam.height) == (W, H)
        truth = Camera(FX, FY, CX, CY, W, H, torch.tensor(_w2c(i), dtype=torch.float32))
        np.testing.assert_allclose(_project(cam, x), _project(truth, x_world), atol=2e-3)
    assert test[0].image.shape == (3, H, W) and test[0].label == 0


def test_resizing_keeps_the_portrait_aspect_and_scales_the_intrinsics(tmp_path):
    root = write_nerfstudio(tmp_path / "ns")
    v = load_train_views(root, 15)[0]
    assert tuple(v.image.shape) == (3, 20, 15)
    c = v.camera
    assert (c.width, c.height) == (15, 20)
    assert c.fx == pytest.approx(FX / 2) and c.cy == pytest.approx(CY / 2)


def test_neus_masks_put_the_part_on_white_unless_the_model_is_a_scene(tmp_path):
    root = write_neus(tmp_path / "n")
    for i in range(3):  # a grey station around the part
        img = _image(i)
        img[:4] = 90
        cv2.imwrite(str(root / "image" / f"{i:06d}.png"), img)
    v = load_train_views(root)[0]
    assert torch.all(v.image[:, :5, :] == 1.0)  # outside the mask
    assert v.image[:, 15, 10:14].min() < 0.5  # the red dot inside it
    whole = load_train_views(root, masks=False)[0]
    assert torch.allclose(whole.image[:, :4, :], torch.tensor(90 / 255))


def test_nerfstudio_per_frame_intrinsics_override_the_file(tmp_path):
    root = write_nerfstudio(tmp_path / "ns", n=2)
    meta = json.loads((root / "transforms.json").read_text())
    meta["frames"][1]["fl_x"] = 50.0
    meta["frames"][1]["mask_path"] = "masks/f1.png"
    (root / "masks").mkdir()
    cv2.imwrite(str(root / "masks/f1.png"), np.zeros((H, W), np.uint8))
    (root / "transforms.json").write_text(json.dumps(meta))
    v = load_train_views(root)[0]  # view 1 (view 0 is held out)
    assert v.camera.fx == 50.0 and v.camera.fy == FY
    assert torch.all(v.image == 1.0)  # an empty mask: nothing of the part


def _dots(points: np.ndarray, w: int, h: int) -> np.ndarray:
    """An image ``[h, w]`` with a small Gaussian dot at each (sub-pixel) point."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64) + 0.5
    img = np.zeros((h, w))
    for px, py in points:
        img += np.exp(-((xx - px) ** 2 + (yy - py) ** 2) / (2 * 1.2**2))
    return img.astype(np.float32)


@pytest.mark.parametrize("distortion", [Distortion("OPENCV", (-0.25, 0.08, 0.002, -0.001)),
                                        Distortion("OPENCV_FISHEYE", (0.1, -0.05, 0.01, 0.0))])
def test_undistortion_puts_each_dot_back_where_a_pinhole_sees_it(distortion):
    w, h = 160, 120
    cam = Camera(120.0, 118.0, 83.0, 58.0, w, h, torch.eye(4))
    ideal = np.array([[x, y] for x in (20, 50, 80, 110, 140) for y in (20, 60, 100)], float)
    photo = _dots(distort_pixels(ideal, cam, distortion), w, h)
    assert np.abs(distort_pixels(ideal, cam, distortion) - ideal).max() > 2  # a real lens
    flat = undistort(photo, cam, distortion)
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    for px, py in ideal:
        win = (np.abs(xx - px) < 4) & (np.abs(yy - py) < 4)
        wts = flat * win
        centre = np.array([(wts * xx).sum(), (wts * yy).sum()]) / wts.sum()
        np.testing.assert_allclose(centre, [px, py], atol=0.25)
    assert opencv_K(cam)[0, 2] == 82.5


def test_nerfstudio_distortion_is_removed_at_load(tmp_path):
    root = write_nerfstudio(tmp_path / "ns", n=2, k1=-0.3)
    frame_cam = load_train_views(root)[0].camera
    plain = load_train_views(write_nerfstudio(tmp_path / "plain", n=2))[0]
    assert frame_cam.fx == plain.camera.fx  # K is kept
    assert not torch.equal(load_train_views(root)[0].image, plain.image)


# --- bad input: the message names the file ------------------------------------------------
def test_intrinsics_that_disagree_with_the_image_name_it(tmp_path):
    root = write_nerfstudio(tmp_path / "ns", w=64)
    with pytest.raises(DatasetError, match=r"f0\.png: image is 30x40 but its camera's w, h say 64x40"):
        load_train_views(root)


def test_a_mask_of_another_size_names_the_mask(tmp_path):
    root = write_neus(tmp_path / "n")
    cv2.imwrite(str(root / "mask" / "001.png"), np.zeros((10, 10), np.uint8))
    with pytest.raises(DatasetError, match=r"mask/001\.png: mask is 10x10 but its image is 30x40"):
        load_train_views(root)


@pytest.mark.parametrize("writer,victim,message", [
    (write_nerfstudio, "images/f1.png", r"images/f1\.png.*image not found"),
    (write_colmap, "images/f1.png", r"image 'f1\.png' not found"),
    (write_neus, "image/000001.png", r"cameras_sphere\.npz: view 1 has no image")])
def test_a_missing_image_is_named(tmp_path, writer, victim, message):
    root = writer(tmp_path / "d")
    (root / victim).unlink()
    with pytest.raises(DatasetError, match=message):
        load_train_views(root)


@pytest.mark.parametrize("change,message", [
    (dict(camera_model="KANNALA"), "camera_model 'KANNALA' is not supported"),
    (dict(camera_model="PINHOLE", k1=0.1), "PINHOLE takes no distortion"),
    (dict(fl_x=-3), "fl_x must be a finite positive number"),
    (dict(camera_model="OPENCV", k4=0.1), "k4 is given"),
])
def test_bad_intrinsics_are_refused_with_the_file(tmp_path, change, message):
    root = write_nerfstudio(tmp_path / "ns", **change)
    with pytest.raises(DatasetError, match=message):
        load_train_views(root)


def test_a_neus_image_without_a_camera_is_named(tmp_path):
    root = write_neus(tmp_path / "n")
    cv2.imwrite(str(root / "image" / "000007.png"), _image(0))
    with pytest.raises(DatasetError, match=r"000007\.png has no camera \(world_mat_7\)"):
        load_train_views(root)


def test_a_capture_frame_of_the_wrong_size_is_named(tmp_path):
    cv2.imwrite(str(tmp_path / "a.png"), _image(0))
    cam = Camera(FX, FY, CX, CY, W + 1, H, torch.eye(4))
    with pytest.raises(DatasetError, match=r"a\.png: image is 30x40 but its camera says 31x40"):
        load_capture_view(CaptureFrame(tmp_path / "a.png", cam, "a.png"))


@pytest.mark.skipif(not DTU.is_dir(), reason=f"DTU scan 37 not found at {DTU}")
def test_dtu_scan37_reads_in_its_neus_layout():
    assert detect_layout(DTU) == "neus"
    test = load_test_items(DTU, 80)
    assert len(test) == 7 and test[0].image.shape == (3, 60, 80)
    # every camera looks at the unit sphere's centre from outside it
    for t in test:
        c = t.camera
        assert 1.5 < float(c.center.norm()) < 5
        u, v = _project(c, np.zeros(3))
        assert 0 < u < c.width and 0 < v < c.height
