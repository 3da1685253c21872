import os
from pathlib import Path

# Service tests train in worker processes while detecting: with OpenMP's default spinning
# the two stall each other (set before torch is imported).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pytest  # noqa: E402
import torch  # noqa: E402

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
LEGO = SHARED / "data" / "nerf_synthetic" / "lego"

# One thread per pytest-xdist worker (`make test` runs one worker per core), both threads
# of a 2-core machine otherwise.
torch.set_num_threads(1 if os.environ.get("PYTEST_XDIST_WORKER") else 2)


@pytest.fixture
def lego_dir() -> Path:
    if not (LEGO / "transforms_train.json").exists():
        pytest.skip(f"shared lego data not found at {LEGO}")
    return LEGO


TINY_SIZE = 40


@pytest.fixture(scope="session")
def tiny_class(tmp_path_factory) -> Path:
    """A generated MAD-like class at 40 px: 105 training views, 2 test images per type."""
    from core.synth import SynthConfig, generate_class

    out = tmp_path_factory.mktemp("synth")
    return generate_class(out, 0, seed=3, config=SynthConfig.cpu(
        size=TINY_SIZE, train_views=105, test_per_type=2))


def tiny_train_config(**overrides):
    from core.training import DensifyConfig, TrainConfig

    cfg = TrainConfig(iterations=1200, size=TINY_SIZE, init_points=2500, hull_grid=48,
                      eval_every=400, max_gaussians=8000, holdout_every=20,
                      densify=DensifyConfig(start=100, stop=900, every=100, reset_every=10_000,
                                            max_gaussians=8000))
    return cfg.with_overrides(**overrides)


@pytest.fixture(scope="session")
def tiny_model(tiny_class, tmp_path_factory):
    """The tiny class trained, indexed and calibrated (shared by the slower tests)."""
    from core.io import load_train_views
    from core.training import build_model

    model = build_model(load_train_views(tiny_class, TINY_SIZE), tiny_train_config())
    directory = tmp_path_factory.mktemp("models") / "tiny"
    model.save(directory)
    return directory
