from dataclasses import replace

import pytest
import torch

from core.geometry import se3
from core.splat import GaussianCloud


def random_cloud(n=50, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    return GaussianCloud(torch.randn(n, 3, generator=g, dtype=dtype),
                         torch.randn(n, 3, generator=g, dtype=dtype) * 0.3 - 3,
                         torch.randn(n, 4, generator=g, dtype=dtype),
                         torch.randn(n, generator=g, dtype=dtype),
                         torch.randn(n, 3, generator=g, dtype=dtype))


def test_ply_round_trip(tmp_path):
    cloud = replace(random_cloud(), low_pass=0.1)
    path = tmp_path / "cloud.ply"
    cloud.save_ply(path)
    back = GaussianCloud.load_ply(path)
    for k, v in cloud.tensors().items():
        assert torch.equal(back.tensors()[k], v), k
    assert back.low_pass == 0.1
    header = path.read_bytes()[:600].decode("latin-1")
    for prop in ["x", "f_dc_0", "opacity", "scale_2", "rot_3"]:
        assert f"property float {prop}\n" in header


def test_a_ply_without_the_low_pass_comment_gets_3dgs_value(tmp_path):
    path = tmp_path / "cloud.ply"
    replace(random_cloud(), low_pass=0.05).save_ply(path)
    raw = path.read_bytes()
    stripped = raw.replace(b"comment low_pass 0.05\n", b"")
    assert len(stripped) < len(raw)
    path.write_bytes(stripped)  # as written by 3DGS or an older version of this service
    assert GaussianCloud.load_ply(path).low_pass == 0.3
    with pytest.raises(ValueError, match="low_pass"):
        replace(random_cloud(), low_pass=-0.1)


def test_transform_moves_means_and_rotations():
    cloud = random_cloud(dtype=torch.float64)
    T = se3.se3_exp(torch.tensor([0.2, -0.1, 0.4, 0.3, 0.0, -0.2], dtype=torch.float64))
    moved = cloud.transform(T)
    assert torch.allclose(moved.means, cloud.means @ T[:3, :3].T + T[:3, 3])
    r_old = se3.quaternion_to_rotation(cloud.quats)
    r_new = se3.quaternion_to_rotation(moved.quats)
    assert torch.allclose(r_new, T[:3, :3] @ r_old, atol=1e-10)


def test_bad_shapes_are_rejected():
    c = random_cloud(4)
    try:
        GaussianCloud(c.means, c.log_scales, c.quats[:, :3], c.opacity_logits, c.colors)
    except ValueError as e:
        assert "quats" in str(e)
    else:
        raise AssertionError("expected ValueError")
