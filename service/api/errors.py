"""Errors as RFC 9457 problem details (``application/problem+json``).

The domain layer raises :class:`service.domain.errors.DomainError`; the handlers installed
by :func:`install` are the one place that maps those to HTTP status codes
(:data:`DOMAIN_STATUS`), and turn them, :class:`Problem` (raised by the API layer itself for
HTTP matters: media types, form fields), FastAPI's validation errors and Starlette's HTTP
errors into a problem document that carries the request id. Unexpected exceptions are
answered by the request-id middleware (:mod:`service.api.middleware`), also as a problem
document.
"""

from __future__ import annotations

import logging
from http import HTTPStatus

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from ..domain import errors as domain

PROBLEM_JSON = "application/problem+json"
log = logging.getLogger("splatpose.service")


class Problem(Exception):
    """An error answered with a problem document. ``kind`` becomes the ``type`` URI
    ``urn:splatpose:problem:<kind>`` (``about:blank`` when omitted)."""

    def __init__(self, status: int, detail: str, *, kind: str | None = None,
                 title: str | None = None, headers: dict[str, str] | None = None,
                 extra: dict | None = None):
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.kind = kind
        self.title = title or HTTPStatus(status).phrase
        self.headers = headers or {}
        self.extra = extra or {}


def bad_input(detail: str, kind: str = "invalid-input") -> Problem:
    return Problem(422, detail, kind=kind, title="Invalid input")


def too_large(limit_bytes: int) -> Problem:
    return Problem(413, f"request body larger than the limit of {_mib(limit_bytes)}",
                   kind="payload-too-large")


def unsupported(detail: str) -> Problem:
    return Problem(415, detail, kind="unsupported-media-type")


def _mib(n: int) -> str:
    return f"{n / (1024 * 1024):g} MiB"


def problem_body(status: int, detail: str, *, title: str | None = None,
                 kind: str | None = None, instance: str | None = None,
                 request_id: str | None = None, extra: dict | None = None) -> dict:
    body = {"type": f"urn:splatpose:problem:{kind}" if kind else "about:blank",
            "title": title or HTTPStatus(status).phrase, "status": status, "detail": detail}
    if instance:
        body["instance"] = instance
    if request_id:
        body["request_id"] = request_id
    body.update(extra or {})
    return body


def problem_response(request: Request, status: int, detail: str, *, title: str | None = None,
                     kind: str | None = None, headers: dict[str, str] | None = None,
                     extra: dict | None = None) -> JSONResponse:
    rid = getattr(request.state, "request_id", None)
    return JSONResponse(problem_body(status, detail, title=title, kind=kind,
                                     instance=request.url.path, request_id=rid, extra=extra),
                        status_code=status, headers=headers, media_type=PROBLEM_JSON)


OIP_PREFIX = "/v2/"  # the Open Inference Protocol's paths answer errors its own way


def error_response(request: Request, status: int, detail: str, *, title: str | None = None,
                   kind: str | None = None, headers: dict[str, str] | None = None,
                   extra: dict | None = None) -> JSONResponse:
    """A problem document, or under ``/v2/`` the Open Inference Protocol's error body
    ``{"error": "<message>"}`` (with the same status and headers)."""
    if request.url.path.startswith(OIP_PREFIX):
        return JSONResponse({"error": detail}, status_code=status, headers=headers)
    return problem_response(request, status, detail, title=title, kind=kind, headers=headers,
                            extra=extra)


def _location(loc) -> str:
    parts = [str(p) for p in loc if p not in ("body", "query", "path", "header")]
    return ".".join(parts) or "request"


# domain error -> HTTP status (the most specific class first)
DOMAIN_STATUS: tuple[tuple[type, int], ...] = (
    (domain.NotFound, 404), (domain.Conflict, 409), (domain.UnusableModel, 409),
    (domain.QueueFull, 503), (domain.Busy, 503), (domain.Unavailable, 503),
    (domain.TooLarge, 413),
    (domain.UnsupportedMedia, 415), (domain.BadInput, 422),
)


def domain_problem(exc: domain.DomainError) -> Problem:
    """The problem document of a domain error."""
    status = next((code for cls, code in DOMAIN_STATUS if isinstance(exc, cls)), 500)
    headers = {}
    retry = getattr(exc, "retry_after_s", None)
    if retry is not None:
        headers["Retry-After"] = str(int(retry))
    title = "Invalid input" if status == 422 else None
    return Problem(status, exc.message, kind=exc.kind, title=title, headers=headers,
                   extra=dict(exc.extra))


def install(app: FastAPI) -> None:
    @app.exception_handler(domain.DomainError)
    async def _domain(request: Request, exc: domain.DomainError):
        p = domain_problem(exc)
        return error_response(request, p.status, p.detail, title=p.title, kind=p.kind,
                                headers=p.headers, extra=p.extra)

    @app.exception_handler(Problem)
    async def _problem(request: Request, exc: Problem):
        return error_response(request, exc.status, exc.detail, title=exc.title,
                                kind=exc.kind, headers=exc.headers, extra=exc.extra)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        errors = []
        for e in exc.errors():
            if e.get("type") == "json_invalid":
                why = (e.get("ctx") or {}).get("error", "")
                errors.append({"field": "body", "message": f"not valid JSON ({why})"})
            else:
                errors.append({"field": _location(e.get("loc", ())),
                               "message": e.get("msg", "")})
        detail = "; ".join(f"{e['field']}: {e['message']}" for e in errors) or "invalid request"
        return error_response(request, 422, detail, title="Invalid input",
                                kind="invalid-input", extra={"errors": errors})

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        detail = exc.detail if isinstance(exc.detail, str) else HTTPStatus(exc.status_code).phrase
        headers = dict(getattr(exc, "headers", None) or {})
        if exc.status_code == 404 and detail == "Not Found":
            detail = f"no route {request.method} {request.url.path}"
        if exc.status_code == 405:  # every method of every route at this path
            allowed = sorted(m for m in ("GET", "POST", "PUT", "PATCH", "DELETE")
                             if any(r.matches({**request.scope, "method": m})[0] == Match.FULL
                                    for r in request.app.router.routes))
            headers["Allow"] = ", ".join(allowed)
            detail = f"{request.method} is not allowed here; allowed: {headers['Allow']}"
        return error_response(request, exc.status_code, detail, headers=headers)


# What the OpenAPI document says an error looks like.
PROBLEM_SCHEMA_REF = {"$ref": "#/components/schemas/Problem"}


def responses(*codes: int) -> dict:
    """``responses=`` for a route: each code answered with a problem document."""
    return {code: {"description": HTTPStatus(code).phrase,
                   "content": {PROBLEM_JSON: {"schema": PROBLEM_SCHEMA_REF}}}
            for code in codes}


OIP_ERROR_SCHEMA_REF = {"$ref": "#/components/schemas/InferenceError"}


def oip_responses(*codes: int) -> dict:
    """``responses=`` for an Open Inference Protocol route: ``{"error": "..."}`` bodies."""
    return {code: {"description": HTTPStatus(code).phrase,
                   "content": {"application/json": {"schema": OIP_ERROR_SCHEMA_REF}}}
            for code in codes}
