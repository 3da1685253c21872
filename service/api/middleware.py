"""One pure ASGI middleware, outermost in the app, for what every request gets:

* an ``X-Request-ID`` (the caller's when it sends a sane one, else a new one) on every
  response, errors included;
* the request body size limit of its route (413 before reading when ``Content-Length``
  says so, else as soon as the streamed body passes it);
* the request counter and latency histogram, labelled by route template;
* unexpected exceptions answered as a 500 problem document (and logged), so that even
  those carry the request id.
"""

from __future__ import annotations

import json
import logging
import re
import time
import uuid
from collections.abc import Callable

from ..telemetry import Metrics
from .errors import OIP_PREFIX, PROBLEM_JSON, Problem, problem_body, too_large

log = logging.getLogger("splatpose.service")
_SANE_ID = re.compile(r"^[A-Za-z0-9._:\-]{1,128}$")


class BodyTooLarge(Problem):
    def __init__(self, limit: int):
        p = too_large(limit)
        super().__init__(413, p.detail, kind=p.kind)


class RequestContextMiddleware:
    def __init__(self, app, metrics: Metrics, body_limit: Callable[[str, str], int]):
        self.app = app
        self.metrics = metrics
        self.body_limit = body_limit

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1").lower(): v.decode("latin-1")
                   for k, v in scope.get("headers", [])}
        rid = headers.get("x-request-id", "")
        if not _SANE_ID.match(rid):
            rid = uuid.uuid4().hex
        scope.setdefault("state", {})["request_id"] = rid
        start = time.perf_counter()
        status = {"code": 500, "started": False, "too_large": False, "replaced": False}
        limit = self.body_limit(scope["method"], scope["path"])

        async def send_wrapper(message):
            if status["replaced"]:
                return  # the app's answer to a body cut off at the limit: already a 413
            if message["type"] == "http.response.start" and status["too_large"]:
                # the app turned the cut-off body into its own error (FastAPI answers 400
                # for a JSON body it could not read): the answer is the limit's 413
                status["replaced"] = True
                await self._problem(send_wrapper_raw, scope, rid, BodyTooLarge(limit))
                return
            await send_wrapper_raw(message)

        async def send_wrapper_raw(message):
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
                status["started"] = True
                hdrs = [(k, v) for k, v in message.get("headers", [])
                        if k.lower() != b"x-request-id"]
                hdrs.append((b"x-request-id", rid.encode("latin-1")))
                message = {**message, "headers": hdrs}
            await send(message)

        try:
            declared = int(headers.get("content-length", "0") or 0)
        except ValueError:
            declared = 0
        try:
            if declared > limit:
                await self._problem(send_wrapper, scope, rid, BodyTooLarge(limit))
            else:
                await self.app(scope, self._limited(receive, limit, status), send_wrapper)
        except Exception as exc:  # noqa: BLE001 - answer instead of dropping the connection
            if isinstance(exc, Problem):
                problem = exc
            else:
                log.exception("unhandled error in %s %s (request %s)", scope["method"],
                              scope["path"], rid)
                problem = Problem(500, "internal error; the request id identifies it in the "
                                       "service's log", kind="internal-error")
            if status["too_large"]:
                problem = BodyTooLarge(limit)
            if not status["started"]:
                await self._problem(send_wrapper_raw, scope, rid, problem)
        finally:
            route = scope.get("route")
            label = getattr(route, "path", None) or "unmatched"
            self.metrics.requests.labels(scope["method"], label, str(status["code"])).inc()
            self.metrics.latency.labels(scope["method"], label).observe(
                time.perf_counter() - start)

    @staticmethod
    def _limited(receive, limit: int, status: dict):
        seen = 0

        async def limited_receive():
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    status["too_large"] = True
                    raise BodyTooLarge(limit)
            return message

        return limited_receive

    @staticmethod
    async def _problem(send, scope, rid: str, problem: Problem) -> None:
        if scope["path"].startswith(OIP_PREFIX):  # the Open Inference Protocol's form
            body, media = json.dumps({"error": problem.detail}).encode(), "application/json"
        else:
            body = json.dumps(problem_body(problem.status, problem.detail, title=problem.title,
                                           kind=problem.kind, instance=scope["path"],
                                           request_id=rid, extra=problem.extra)).encode()
            media = PROBLEM_JSON
        headers = [(b"content-type", media.encode()),
                   (b"content-length", str(len(body)).encode())]
        headers += [(k.lower().encode(), v.encode()) for k, v in problem.headers.items()]
        if problem.status == 413:
            headers.append((b"connection", b"close"))
        await send({"type": "http.response.start", "status": problem.status,
                    "headers": headers})
        await send({"type": "http.response.body", "body": body})
