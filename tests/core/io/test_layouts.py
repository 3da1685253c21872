"""Readers of the MAD-Sim and NeRF-synthetic layouts, and their errors on bad input."""

import json
import math
import shutil

import cv2
import numpy as np
import pytest
import torch

from core.geometry import Camera
from core.io import (
    DatasetError,
    TestItem,
    View,
    decode_image,
    detect_layout,
    load_mad_test,
    load_mad_train,
    load_nerf_split,
    load_nerf_test,
    load_test_items,
    load_train_views,
    read_image,
)
from core.synth import SynthConfig, generate_class

CFG = SynthConfig(size=40, train_views=8, test_per_type=2)


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    return generate_class(tmp_path_factory.mktemp("mad"), 0, seed=1, config=CFG)


@pytest.fixture
def mad(generated, tmp_path):
    """A private copy of the generated class, free to break."""
    return shutil.copytree(generated, tmp_path / generated.name)


def _frames(root, name="transforms.json"):
    return json.loads((root / name).read_text())


def _write(root, meta, name="transforms.json"):
    (root / name).write_text(json.dumps(meta))


# --- MAD-Sim layout ---------------------------------------------------------------------
def test_mad_train_views_pair_poses_by_file_path(mad):
    assert detect_layout(mad) == "mad"
    ref = {v.name: v for v in load_train_views(mad)}
    assert len(ref) == 8 and all(isinstance(v, View) for v in ref.values())
    # reversed frame order, MAD-style file_path without extension, leading ./
    meta = _frames(mad)
    for fr in meta["frames"]:
        fr["file_path"] = "./" + fr["file_path"][: -len(".png")]
    meta["frames"].reverse()
    _write(mad, meta)
    views = load_mad_train(mad)
    assert [v.name for v in views] == [f"train/good/{i}.png" for i in range(8)]  # natural order
    for v in views:
        assert torch.equal(v.camera.world_to_cam, ref[v.name].camera.world_to_cam)
        assert torch.equal(v.image, ref[v.name].image)
        img = v.image
        assert img.shape == (3, 40, 40) and img.dtype == torch.float32
        assert 0 <= img.min() and img.max() <= 1


def test_resize_scales_the_camera(generated):
    full = load_train_views(generated)
    half = load_train_views(generated, 20)
    wide = load_train_views(generated, (30, 20))
    assert half[0].image.shape == (3, 20, 20) and wide[0].image.shape == (3, 20, 30)
    assert half[0].camera.width == 20 and math.isclose(half[0].camera.fx, full[0].camera.fx / 2)
    assert math.isclose(wide[0].camera.fy, full[0].camera.fy / 2)
    assert torch.equal(half[0].camera.world_to_cam, full[0].camera.world_to_cam)
    # INTER_AREA of a 2x reduction is the 2x2 block mean
    block = full[0].image.reshape(3, 20, 2, 20, 2).mean((2, 4))
    assert torch.allclose(half[0].image, block, atol=1e-5)


def test_mad_test_items(generated):
    items = load_mad_test(generated, 20)
    kinds = [t.defect_type for t in items]
    assert kinds == ["good"] * 2 + ["Burrs"] * 2 + ["Missing"] * 2 + ["Stains"] * 2
    for t in items:
        assert isinstance(t, TestItem)
        assert t.image.shape == (3, 20, 20) and t.mask.shape == (1, 20, 20)
        assert t.mask.dtype == torch.bool
        assert t.label == int(t.defect_type != "good")
        assert t.mask.any() == bool(t.label)
        assert t.camera is not None and t.camera.width == 20  # from test_poses.json
    assert items[2].name == "test/Burrs/0.png"
    assert load_test_items(generated)[3].mask.shape == (1, 40, 40)


def test_mad_masks_are_resized_with_nearest_and_poses_are_optional(mad):
    (mad / "test_poses.json").unlink()
    big = load_mad_test(mad)
    small = load_mad_test(mad, 20)
    for b, s in zip(big, small):
        assert b.camera is None
        m = cv2.resize(b.mask[0].numpy().astype(np.uint8), (20, 20),
                       interpolation=cv2.INTER_NEAREST)
        assert np.array_equal(s.mask[0].numpy(), m.astype(bool))


def test_any_defect_folder_name_is_a_defect(mad):
    shutil.copytree(mad / "test" / "Burrs", mad / "test" / "scratch")
    shutil.copytree(mad / "ground_truth" / "Burrs", mad / "ground_truth" / "scratch")
    (mad / "test_poses.json").unlink()
    items = [t for t in load_mad_test(mad) if t.defect_type == "scratch"]
    assert len(items) == 2 and all(t.label == 1 and t.mask.any() for t in items)


def test_rgba_is_composited_onto_white(tmp_path):
    rgba = np.zeros((4, 6, 4), np.uint8)
    rgba[:, :3] = (0, 0, 255, 255)  # opaque red (BGRA) on the left
    rgba[:, 3:] = (255, 0, 0, 0)  # transparent blue on the right
    rgba[0, 0] = (0, 0, 255, 128)  # half-transparent red
    p = tmp_path / "a.png"
    cv2.imwrite(str(p), rgba)
    img = read_image(p)
    assert img.shape == (3, 4, 6)
    assert torch.allclose(img[:, 1, 1], torch.tensor([1.0, 0.0, 0.0]))
    assert torch.allclose(img[:, 1, 4], torch.ones(3))
    assert torch.allclose(img[:, 0, 0], torch.tensor([1.0, 0.498, 0.498]), atol=2e-3)
    assert torch.equal(read_image(p.read_bytes()), img)
    assert decode_image(p.read_bytes(), 3).shape == (3, 2, 3)
    grey16 = np.full((5, 5), 65535, np.uint16)
    cv2.imwrite(str(tmp_path / "g.png"), grey16)
    assert torch.allclose(read_image(tmp_path / "g.png"), torch.ones(3, 5, 5))


# --- NeRF-synthetic layout --------------------------------------------------------------
def test_lego_splits(lego_dir):
    assert detect_layout(lego_dir) == "nerf"
    train = load_train_views(lego_dir, 64)
    assert len(train) == 100 and train[0].name == "train/r_0.png"
    meta = json.loads((lego_dir / "transforms_train.json").read_text())
    cam = Camera.from_nerf(meta["frames"][0]["transform_matrix"], meta["camera_angle_x"],
                           400, 400).scaled(64)
    assert torch.equal(train[0].camera.world_to_cam, cam.world_to_cam)
    assert math.isclose(train[0].camera.fx, cam.fx)
    img = train[0].image
    assert img.shape == (3, 64, 64) and torch.allclose(img[:, 0, 0], torch.ones(3))  # white
    assert (img < 0.9).any()  # the lego itself
    for v in train[::25]:
        assert abs(v.camera.center.norm().item() - 4.03) < 0.05


def test_lego_test_split_with_true_poses(lego_dir, tmp_path):
    meta = json.loads((lego_dir / "transforms_test.json").read_text())
    assert len(meta["frames"]) == 200
    meta["frames"] = meta["frames"][::10]  # a 20-frame subset
    shutil.copytree(lego_dir / "test", tmp_path / "test",
                    ignore=lambda d, names: [n for n in names if "depth" in n or "normal" in n])
    (tmp_path / "transforms_test.json").write_text(json.dumps(meta))
    test = load_nerf_test(tmp_path, 32)
    assert len(test) == 20 and all(t.camera is not None and t.label == 0 for t in test)
    assert not any(t.mask.any() for t in test)
    assert test[1].image.shape == (3, 32, 32) and test[1].camera.width == 32
    cam = Camera.from_nerf(meta["frames"][1]["transform_matrix"], meta["camera_angle_x"],
                           400, 400).scaled(32)
    assert torch.equal(test[1].camera.world_to_cam, cam.world_to_cam)
    # a file_path outside the folder (absolute, or through ..) is refused, naming the file
    meta["frames"][0]["file_path"] = str(lego_dir / "test" / "r_0")
    (tmp_path / "transforms_test.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match=r"transforms_test\.json: frame 0: .*relative path"):
        load_nerf_test(tmp_path, 32)


def test_nerf_layout_of_a_generated_class(generated, tmp_path):
    """The same data rearranged as a NeRF scene reads back with the same cameras."""
    root = tmp_path / "scene"
    shutil.copytree(generated / "train", root / "train")
    meta = _frames(generated)
    for fr in meta["frames"]:
        fr["file_path"] = "./" + fr["file_path"].replace(".png", "")
    _write(root, meta, "transforms_train.json")
    assert detect_layout(root) == "nerf"
    a, b = load_train_views(root), load_train_views(generated)
    assert [v.name for v in a] == [v.name for v in b]
    assert all(torch.equal(x.camera.world_to_cam, y.camera.world_to_cam) for x, y in zip(a, b))


# --- errors -----------------------------------------------------------------------------
def test_detect_layout_errors(tmp_path):
    with pytest.raises(DatasetError, match="not a directory"):
        detect_layout(tmp_path / "nowhere")
    with pytest.raises(DatasetError, match="not a dataset folder"):
        detect_layout(tmp_path)


def test_missing_image_for_a_frame(mad):
    (mad / "train" / "good" / "3.png").unlink()
    with pytest.raises(DatasetError, match=r"train/good/3\.png.*image not found"):
        load_train_views(mad)


def test_image_without_a_pose(mad):
    meta = _frames(mad)
    meta["frames"] = [f for f in meta["frames"] if f["file_path"] != "train/good/5.png"]
    _write(mad, meta)
    with pytest.raises(DatasetError, match=r"5\.png: no frame in .*transforms\.json"):
        load_train_views(mad)


def test_missing_transforms(mad):
    (mad / "transforms.json").unlink()
    with pytest.raises(DatasetError, match="transforms.json: not found"):
        load_train_views(mad)


def test_unreadable_image(mad):
    (mad / "train" / "good" / "2.png").write_bytes(b"this is not a png")
    with pytest.raises(DatasetError, match=r"2\.png: cannot decode"):
        load_train_views(mad)
    with pytest.raises(ValueError, match="cannot decode"):
        decode_image(b"\x00\x01garbage")
    with pytest.raises(ValueError):
        decode_image(b"")


@pytest.mark.parametrize("change, message", [
    (lambda m: m.pop("camera_angle_x"), "give camera_angle_x .* or fl_x"),
    (lambda m: m.update(camera_angle_x="wide"), "camera_angle_x must be a number"),
    (lambda m: m.pop("frames"), "frames"),
    (lambda m: m["frames"][1].pop("transform_matrix"), "frame 1 .*missing transform_matrix"),
    (lambda m: m["frames"][2].update(transform_matrix=[[1, 0], [0, 1]]), "frame 2 .*4x4"),
    (lambda m: m["frames"][0].update(transform_matrix=[["a"] * 4] * 4), "not a matrix"),
    (lambda m: m["frames"][0].update(transform_matrix=[[0.0] * 4] * 3 + [[0, 0, 0, 1]]),
     "singular"),
    (lambda m: m["frames"][0]["transform_matrix"][3].__setitem__(0, 5.0), "last row"),
    (lambda m: m["frames"][0]["transform_matrix"][0].__setitem__(0, float("nan")),
     "non-finite"),
    (lambda m: m["frames"][0].pop("file_path"), "frame 0 has no file_path"),
    (lambda m: m["frames"].append(dict(m["frames"][0])), "both point to"),
])
def test_malformed_transforms(mad, change, message):
    meta = _frames(mad)
    change(meta)
    _write(mad, meta)
    with pytest.raises(DatasetError, match=message) as e:
        load_train_views(mad)
    assert "transforms.json" in str(e.value)


def test_transforms_not_json(mad):
    (mad / "transforms.json").write_text("{ not json")
    with pytest.raises(DatasetError, match="transforms.json: not a readable JSON"):
        load_train_views(mad)


def test_mask_size_mismatch(mad):
    cv2.imwrite(str(mad / "ground_truth" / "Stains" / "1_mask.png"), np.zeros((7, 9), np.uint8))
    with pytest.raises(DatasetError, match=r"Stains/1_mask\.png: mask is 9x7 but its image is "
                                           r"40x40"):
        load_mad_test(mad)


def test_missing_mask(mad):
    (mad / "ground_truth" / "Missing" / "0_mask.png").unlink()
    with pytest.raises(DatasetError, match=r"Missing/0\.png: defective test image without a "
                                           r"mask"):
        load_mad_test(mad)


def test_missing_test_image_of_a_test_pose(mad):
    (mad / "test" / "good" / "1.png").unlink()
    with pytest.raises(DatasetError, match=r"test_poses\.json: frame .*test/good/1\.png"):
        load_mad_test(mad)


def test_nerf_split_missing(tmp_path):
    (tmp_path / "transforms_train.json").write_text(json.dumps(
        {"camera_angle_x": 0.7, "frames": [{"file_path": "./train/r_0",
                                            "transform_matrix": np.eye(4).tolist()}]}))
    with pytest.raises(DatasetError, match=r"transforms_val\.json: transforms file not found"):
        load_nerf_split(tmp_path, "val")
    with pytest.raises(DatasetError, match=r"r_0'?: image not found"):
        load_train_views(tmp_path)
