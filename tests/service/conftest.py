"""Fixtures of the service's tests."""

from pathlib import Path

import pytest


def _synth(tmp_path_factory) -> Path:
    from core.synth import SynthConfig, generate_class

    out = tmp_path_factory.mktemp("synth")
    return generate_class(out, 0, seed=0,
                          config=SynthConfig.cpu(size=32, train_views=24, test_per_type=1))


@pytest.fixture(scope="module")
def synth_class(tmp_path_factory) -> Path:
    return _synth(tmp_path_factory)


@pytest.fixture(scope="session")
def trained(tmp_path_factory) -> dict:
    """One model trained through the API (on a class like ``synth_class``); the app is
    shut down afterwards, so each test that uses it starts a new app over a copy of the
    directories (a restart)."""
    from tests.service.helpers import client, upload, wait_job

    cls = _synth(tmp_path_factory)
    root = tmp_path_factory.mktemp("service")
    with client(root) as c:
        # 20 views: two are held out, and calibration runs a detection on each
        r = upload(c, cls, views=20, transforms_as_text=True)
        assert r.status_code == 202, r.text
        job = r.json()
        assert r.headers["location"] == f"/jobs/{job['id']}"
        assert job["status"] in ("pending", "running") and job["views"] == 20
        done = wait_job(c, job["id"])
        assert done["status"] == "succeeded", done
    return {"root": root, "job": done, "model_id": done["model_id"], "class": cls}


