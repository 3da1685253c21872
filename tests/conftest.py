from pathlib import Path

import pytest
import torch

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
LEGO = SHARED / "data" / "nerf_synthetic" / "lego"

torch.set_num_threads(2)


@pytest.fixture
def lego_dir() -> Path:
    if not (LEGO / "transforms_train.json").exists():
        pytest.skip(f"shared lego data not found at {LEGO}")
    return LEGO
