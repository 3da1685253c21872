"""Fixtures of the service's tests."""

from pathlib import Path

import pytest


@pytest.fixture(scope="module")
def synth_class(tmp_path_factory) -> Path:
    from core.synth import SynthConfig, generate_class

    out = tmp_path_factory.mktemp("synth")
    return generate_class(out, 0, seed=0,
                          config=SynthConfig.cpu(size=32, train_views=24, test_per_type=1))


