"""A model directory's partial rewrites."""

import torch

from core.io import ProductModel


def test_save_extra_rewrites_one_tensor_and_removes_it_when_gone(tiny_model, tmp_path):
    model = ProductModel.load(tiny_model)
    model.save(tmp_path / "m")
    model.extras["probe"] = torch.arange(4.0)
    model.save_extra(tmp_path / "m", "probe")
    assert torch.equal(ProductModel.load(tmp_path / "m").extras["probe"], torch.arange(4.0))
    assert not [p for p in (tmp_path / "m" / "extras").iterdir() if p.name.startswith(".")]
    del model.extras["probe"]
    model.save_extra(tmp_path / "m", "probe")
    assert "probe" not in ProductModel.load(tmp_path / "m").extras
