import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from core.anomaly.features import (
    ARCHS,
    IMAGENET_MEAN,
    IMAGENET_STD,
    PAPER_STAGES,
    TF_LITE_MEAN,
    TF_LITE_STD,
    FeatureExtractor,
    default_weights_path,
)
from core.geometry import Camera


@pytest.fixture(scope="module")
def fx() -> FeatureExtractor:
    return FeatureExtractor(device="cpu")


def _image(seed: int, h: int = 224, w: int = 224) -> torch.Tensor:
    """A smooth, structured test image (random colour blobs), [3, h, w] in [0, 1]."""
    g = torch.Generator().manual_seed(seed)
    small = torch.rand(1, 3, 7, 7, generator=g)
    return F.interpolate(small, size=(h, w), mode="bicubic", align_corners=False).clamp(0, 1)[0]


def test_pyramid_shapes_strides_channels(fx):
    assert fx.stages == PAPER_STAGES
    assert fx.strides == (2, 4, 8, 16)
    assert fx.channels == (16, 24, 40, 112)
    assert fx.blocks == (0, 2, 4, 10)
    x = torch.stack([_image(0), _image(1)])
    feats = fx.pyramid(x)
    assert [tuple(f.shape) for f in feats] == [
        (2, 16, 112, 112), (2, 24, 56, 56), (2, 40, 28, 28), (2, 112, 14, 14)]
    assert all(f.dtype == torch.float32 and not f.requires_grad for f in feats)


def test_pyramid_any_size_is_ceil_of_stride(fx):
    feats = fx.pyramid(_image(2, 150, 101))  # unbatched input, odd width
    for f, s, c in zip(feats, fx.strides, fx.channels):
        assert tuple(f.shape) == (1, c, math.ceil(150 / s), math.ceil(101 / s))


def test_stage_ends_lite0(fx):
    # REFERENCE.md: for Lite0, blocks 2, 4, 10, 15 end at strides 4, 8, 16, 32.
    assert fx.stage_ends == (0, 2, 4, 7, 10, 14, 15)
    other = FeatureExtractor(stages=(1, 2, 4, 6), device="cpu")
    assert other.blocks == (2, 4, 10, 15)
    assert other.strides == (4, 8, 16, 32)
    assert [f.shape[-1] for f in other.pyramid(_image(3))] == [56, 28, 14, 7]


def test_deterministic_and_batch_independent(fx):
    x = torch.stack([_image(4), _image(5), _image(6)])
    a, b = fx.pyramid(x), fx.pyramid(x)
    assert all(torch.equal(u, v) for u, v in zip(a, b))
    single = fx.pyramid(x[1])
    assert all(torch.allclose(u[1:2], v, atol=1e-4, rtol=1e-4) for u, v in zip(a, single))


def test_global_descriptor_unit_norm_and_self_similarity(fx):
    x = torch.stack([_image(7), _image(8)])
    d = fx.global_descriptor(x)
    assert d.shape == (2, fx.descriptor_dim()) == (2, 40 * 7 * 7)
    assert torch.allclose(d.norm(dim=1), torch.ones(2), atol=1e-5)
    # Resizing happens inside: a 400 px copy of the same picture is (almost) the same view.
    big = F.interpolate(x, size=(400, 400), mode="bilinear", align_corners=False)
    d_big = fx.global_descriptor(big)
    assert (d_big * d).sum(1).min() > 0.95
    assert torch.allclose(fx.global_descriptor(x, batch_size=1), d, atol=1e-5)


def test_input_validation_and_configuration_errors(fx):
    with pytest.raises(ValueError):
        fx.pyramid(torch.rand(1, 4, 32, 32))
    with pytest.raises(ValueError, match="unknown arch"):
        FeatureExtractor(arch="resnet50")
    with pytest.raises(ValueError, match="no weights ship"):
        FeatureExtractor(arch="efficientnet-b4")  # the paper's backbone: bring a file
    with pytest.raises(ValueError, match="stages"):
        FeatureExtractor(stages=(4, 2))
    assert "efficientnet-lite2" in ARCHS and "efficientnet-b4" in ARCHS


def test_operator_weights_file(tmp_path, fx):
    sd = torch.load(default_weights_path(), map_location="cpu", weights_only=True)
    path = tmp_path / "wrapped.pth"
    torch.save({"state_dict": sd}, path)
    other = FeatureExtractor(weights_path=path, device="cpu")
    x = _image(9)[None]
    assert all(torch.equal(a, b) for a, b in zip(other.pyramid(x), fx.pyramid(x)))
    with pytest.raises(ValueError, match="does not fit"):  # Lite0 tensors into Lite2
        FeatureExtractor(arch="efficientnet-lite2", weights_path=path, device="cpu")
    with pytest.raises(FileNotFoundError):
        FeatureExtractor(weights_path=tmp_path / "missing.pth")


def test_shared_loads_once():
    assert FeatureExtractor.shared(device="cpu") is FeatureExtractor.shared(device="cpu")


# --- on real views -----------------------------------------------------------------------
def _load_views(lego_dir, split: str, every: int = 1):
    import cv2

    meta = json.loads((lego_dir / f"transforms_{split}.json").read_text())
    images, cams = [], []
    for frame in meta["frames"][::every]:
        bgra = cv2.imread(str(lego_dir / f"{frame['file_path']}.png"), cv2.IMREAD_UNCHANGED)
        rgba = bgra[..., [2, 1, 0, 3]].astype(np.float32) / 255.0
        rgb = rgba[..., :3] * rgba[..., 3:] + (1.0 - rgba[..., 3:])  # onto white
        h, w = rgb.shape[:2]
        images.append(torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1))
        cams.append(Camera.from_nerf(frame["transform_matrix"], meta["camera_angle_x"], w, h))
    return torch.stack(images), cams


def _retrieval(fx, lego_dir, every: int) -> dict[str, float]:
    """How often the training view nearest to a test view by descriptor is among the k
    training views nearest by viewing direction (angle between camera centres)."""
    x_tr, c_tr = _load_views(lego_dir, "train")
    x_te, c_te = _load_views(lego_dir, "test", every)
    d_tr, d_te = fx.global_descriptor(x_tr), fx.global_descriptor(x_te)
    u_tr = F.normalize(torch.stack([c.center for c in c_tr]), dim=1)
    u_te = F.normalize(torch.stack([c.center for c in c_te]), dim=1)
    angle = torch.acos((u_te @ u_tr.T).clamp(-1, 1))  # [n_test, n_train]
    picked = (d_te @ d_tr.T).argmax(1)
    rank = (angle.argsort(1) == picked[:, None]).float().argmax(1)  # angular rank of pick
    err = angle[torch.arange(len(picked)), picked]
    return {"top1": float((rank < 1).float().mean()), "top3": float((rank < 3).float().mean()),
            "top5": float((rank < 5).float().mean()),
            "mean_deg": math.degrees(float(err.mean())), "max_deg": math.degrees(float(err.max()))}


def test_descriptor_retrieves_nearby_views(fx, lego_dir):
    r = _retrieval(fx, lego_dir, every=8)  # 25 of the 200 test views
    print(r)
    assert r["top1"] >= 0.6 and r["top5"] >= 0.9, r


@pytest.mark.slow
def test_descriptor_retrieval_all_test_views(fx, lego_dir):
    r = _retrieval(fx, lego_dir, every=1)
    print("lego retrieval (200 test views vs 100 train):", r)
    assert r["top1"] >= 0.7 and r["top3"] >= 0.9 and r["top5"] >= 0.95, r


def test_default_normalisation_matches_the_weights(fx, lego_dir):
    """The Lite0 file was trained on (x*255-127)/128: with that input the stem's pre-BN
    variance is close to the stored running variance, with ImageNet mean/std it is not."""
    x, _ = _load_views(lego_dir, "train", every=10)
    x = F.interpolate(x, size=224, mode="bilinear", antialias=True)[:, :, 56:168, 56:168]
    net = fx._net

    def ratio(mean, std):
        m = torch.tensor(mean).view(1, 3, 1, 1)
        s = torch.tensor(std).view(1, 3, 1, 1)
        with torch.no_grad():
            y = net._conv_stem((x - m) / s)
        return float((y.var(dim=(0, 2, 3)) / net._bn0.running_var).median())

    tf, imnet = ratio(TF_LITE_MEAN, TF_LITE_STD), ratio(IMAGENET_MEAN, IMAGENET_STD)
    assert abs(math.log(tf)) < abs(math.log(imnet)), (tf, imnet)
    assert torch.allclose(fx._mean.flatten().cpu(), torch.tensor(TF_LITE_MEAN))


def test_paper_backbone_from_an_operator_file(tmp_path):
    """EfficientNet-B4 (no weights in any wheel): an operator's file for it is accepted and
    the default stages are the paper's 24/32/56/160-channel blocks at strides 2/4/8/16."""
    from efficientnet_lite_pytorch import EfficientNet

    torch.manual_seed(0)
    path = tmp_path / "b4.pth"
    torch.save(EfficientNet.from_name("efficientnet-b4").state_dict(), path)  # random weights
    b4 = FeatureExtractor(arch="efficientnet-b4", weights_path=path, device="cpu")
    assert b4.channels == (24, 32, 56, 160) and b4.strides == (2, 4, 8, 16)
    assert torch.allclose(b4._mean.flatten(), torch.tensor(IMAGENET_MEAN))
    feats = b4.pyramid(torch.rand(1, 3, 64, 64))
    assert [tuple(f.shape[1:]) for f in feats] == [(24, 32, 32), (32, 16, 16), (56, 8, 8),
                                                   (160, 4, 4)]
