"""The service's domain layer without HTTP: jobs, registry and intake raise domain errors,
and the API layer alone turns each into its HTTP status."""

import io
import zipfile

import pytest

from service.api.errors import domain_problem
from service.domain import errors
from service.domain.intake import TrainingRequest, submit_training, train_config
from service.domain.jobs import JobManager, JobStore
from service.domain.registry import ModelRegistry
from service.settings import Settings


def settings(tmp_path, **kw) -> Settings:
    return Settings(model_dir=tmp_path / "models", job_dir=tmp_path / "jobs", preload=False,
                    **kw)


def manager(tmp_path, **kw) -> JobManager:
    s = settings(tmp_path, **kw)
    jobs = JobManager(s, JobStore(s.job_dir), on_model=lambda model_id: None,
                      next_model_version=lambda product: 1)
    jobs.store.prepare()
    return jobs


@pytest.mark.parametrize("exc, status", [
    (errors.NotFound("x"), 404), (errors.Conflict("x"), 409), (errors.UnusableModel("x"), 409),
    (errors.QueueFull("x", 7), 503), (errors.Busy("x", 2), 503), (errors.TooLarge("x"), 413),
    (errors.UnsupportedMedia("x"), 415), (errors.BadInput("x"), 422),
])
def test_every_domain_error_has_its_status(exc, status):
    problem = domain_problem(exc)
    assert problem.status == status and problem.detail == "x" and problem.kind == exc.kind
    if isinstance(exc, (errors.QueueFull, errors.Busy)):
        assert problem.headers["Retry-After"] == str(exc.retry_after_s)


def test_reservations_conflict_per_product_and_fill_the_queue(tmp_path):
    jobs = manager(tmp_path, queue_size=1, train_workers=1)
    with jobs.reserve("a"):
        with pytest.raises(errors.Conflict) as exc:
            jobs.reserve("a")
        assert exc.value.kind == "job-conflict" and exc.value.extra["job_id"]
        with jobs.reserve("b"), pytest.raises(errors.QueueFull) as full:
            jobs.reserve("c")
        assert full.value.retry_after_s >= 5
    with jobs.reserve("a"):  # released when its block ended without a submission
        pass
    with pytest.raises(errors.NotFound):
        jobs.get("nope")
    with pytest.raises(errors.NotFound):
        jobs.cancel("nope")


def test_registry_lookups_raise_domain_errors(tmp_path):
    reg = ModelRegistry(tmp_path / "models")
    assert reg.scan() == 0
    (tmp_path / "models" / "broken").mkdir()
    (tmp_path / "models" / "broken" / "model.json").write_text("{not json")
    assert reg.scan() == 1
    entry = reg.get("broken")
    assert entry.error
    with pytest.raises(errors.UnusableModel):
        reg.detector(entry)
    with pytest.raises(errors.NotFound):
        reg.get("missing")
    with pytest.raises(errors.NotFound):
        reg.resolve("no-such-product")
    reg.delete("broken")
    with pytest.raises(errors.NotFound):
        reg.delete("broken")


def test_intake_refuses_bad_data_before_queueing(tmp_path):
    jobs = manager(tmp_path)
    s = jobs.settings
    with pytest.raises(errors.BadInput):
        train_config(TrainingRequest(preset="nope"))
    assert train_config(TrainingRequest()).holdout_every == 10
    assert train_config(TrainingRequest(holdout_every=5)).holdout_every == 5
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("readme.txt", "no dataset here")
    with pytest.raises(errors.BadInput, match="no dataset folder"):
        submit_training(jobs, s, TrainingRequest(product="p"), archive=(buf, "data.zip"))
    with pytest.raises(errors.UnsupportedMedia):
        submit_training(jobs, s, TrainingRequest(), archive=(io.BytesIO(b"plain text"), "x"))
    with pytest.raises(errors.BadInput, match="transforms"):
        submit_training(jobs, s, TrainingRequest(), transforms=b"{", images=[("a.png", b"")])
    assert jobs.list() == []  # nothing was queued
    with jobs.reserve("p"):  # and the product's reservation was released
        pass


def test_celery_engine_without_redis_answers_unavailable(tmp_path):
    pytest.importorskip("redis", reason="the celery engine's client is a test extra")
    from service.domain.celery_jobs import CeleryJobManager
    from tests.service.helpers import free_port

    s = settings(tmp_path, job_engine="celery",
                 broker_url=f"redis://127.0.0.1:{free_port()}/0")  # nothing listens there
    jobs = CeleryJobManager(s, JobStore(s.job_dir), next_model_version=lambda product: 1)
    with pytest.raises(errors.Unavailable, match="did not answer") as exc:
        jobs.get("abc")
    assert domain_problem(exc.value).status == 503
    with pytest.raises(errors.Unavailable):
        jobs.reserve("gear")
    with pytest.raises(RuntimeError, match="cannot be reached"):
        jobs.start()
