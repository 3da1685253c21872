"""Schemathesis against the app's own OpenAPI document: generated requests for every
operation (a fixed seed and example count, so the run is bounded and repeatable); the gate
is no server error and no answer that breaks the document (status, content type, schema)."""

from __future__ import annotations

import tempfile
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, settings

from service.main import create_app
from tests.service.helpers import settings as service_settings

schemathesis = pytest.importorskip("schemathesis", reason="schemathesis is a test extra")

APP = create_app(service_settings(Path(tempfile.mkdtemp(prefix="splatpose-fuzz-"))))
SCHEMA = schemathesis.openapi.from_asgi("/openapi.json", APP)


@pytest.fixture(scope="module", autouse=True)
def running_app():
    with TestClient(APP):  # the lifespan: stores read, job monitor started
        yield


# The gate: no 5xx, and every answer as the document says (status code, content type,
# headers, body schema). Left out: positive_data_acceptance, since a request can fit the
# document and still be refused with a 4xx for what no schema can state (an image that does
# not decode, poses that do not match the images).
CHECKS = [schemathesis.checks.not_a_server_error, schemathesis.checks.status_code_conformance,
          schemathesis.checks.content_type_conformance,
          schemathesis.checks.response_headers_conformance,
          schemathesis.checks.response_schema_conformance]


@SCHEMA.parametrize()
@settings(max_examples=100, derandomize=True, deadline=None, database=None,
          suppress_health_check=list(HealthCheck))
def test_no_server_error_and_no_schema_violation(case):
    case.call_and_validate(checks=CHECKS)
