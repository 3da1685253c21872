"""Dependencies: the app's long-lived objects, taken from ``app.state``."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request
from starlette.datastructures import FormData, UploadFile

from ..domain.jobs import JobManager
from ..domain.registry import ModelRegistry
from ..settings import Settings
from ..telemetry import Metrics
from .errors import Problem, bad_input, unsupported


def _settings(request: Request) -> Settings:
    return request.app.state.settings


def _registry(request: Request) -> ModelRegistry:
    return request.app.state.registry


def _jobs(request: Request) -> JobManager:
    return request.app.state.jobs


def _metrics(request: Request) -> Metrics:
    return request.app.state.metrics


SettingsDep = Annotated[Settings, Depends(_settings)]
RegistryDep = Annotated[ModelRegistry, Depends(_registry)]
JobsDep = Annotated[JobManager, Depends(_jobs)]
MetricsDep = Annotated[Metrics, Depends(_metrics)]


def media_type(request: Request) -> str:
    return request.headers.get("content-type", "").split(";")[0].strip().lower()


def require_multipart(request: Request) -> None:
    if media_type(request) != "multipart/form-data":
        raise unsupported(f"expected a multipart/form-data body, got "
                          f"{media_type(request) or 'no content type'}")


def require_json(request: Request) -> None:
    if media_type(request) not in ("application/json", "application/merge-patch+json"):
        raise unsupported(f"expected an application/json body, got "
                          f"{media_type(request) or 'no content type'}")


async def read_form(request: Request, *, max_files: int, max_fields: int = 64,
                    max_part_size: int = 16 * 1024 * 1024) -> FormData:
    """Parse a multipart body; malformed multipart is a 400 (Starlette's message)."""
    return await request.form(max_files=max_files, max_fields=max_fields,
                              max_part_size=max_part_size)


def text_field(form: FormData, name: str) -> str | None:
    values = form.getlist(name)
    if not values:
        return None
    if len(values) > 1:
        raise bad_input(f"field {name!r} was sent {len(values)} times; send it once")
    v = values[0]
    if isinstance(v, UploadFile):
        raise bad_input(f"field {name!r} must be a text field, not a file")
    return v


def check_fields(form: FormData, allowed: set[str]) -> None:
    unknown = sorted(set(form.keys()) - allowed)
    if unknown:
        raise bad_input(f"unknown field(s) {', '.join(map(repr, unknown))}; expected "
                        f"{', '.join(sorted(allowed))}")


def parse_bool(name: str, value: str | None, default: bool) -> bool:
    if value is None or value == "":
        return default
    v = value.strip().lower()
    if v in ("1", "true", "yes", "on"):
        return True
    if v in ("0", "false", "no", "off"):
        return False
    raise Problem(422, f"field {name!r} must be true or false, got {value!r}",
                  kind="invalid-input", title="Invalid input")
