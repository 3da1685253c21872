"""Optional API keys with two rights: ``detect`` (the production line: inspect images, read
the models) and ``manage`` (everything: create, patch and delete models, download
``cloud.ply``, read and cancel jobs). A manage key may also detect.

Keys come from the settings (``SPLATPOSE_DETECT_KEYS``, ``SPLATPOSE_MANAGE_KEYS``, comma
separated). With no key configured the API is open, which suits a service bound to
loopback; ``splatpose serve`` warns when it binds elsewhere without keys. A key is sent as
``X-API-Key: KEY`` or ``Authorization: Bearer KEY`` and compared in constant time.
Health and metrics stay open (probes and scrapers carry no key).
"""

from __future__ import annotations

import hmac

from fastapi import Depends, Request, Security
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer

from .errors import Problem

API_KEY = APIKeyHeader(name="X-API-Key", auto_error=False, scheme_name="ApiKey",
                       description="an API key (SPLATPOSE_DETECT_KEYS or "
                                   "SPLATPOSE_MANAGE_KEYS); needed only when keys are set")
BEARER = HTTPBearer(auto_error=False, scheme_name="Bearer",
                    description="the same API key as a bearer token")


def _matches(given: str, keys: list[str]) -> bool:
    g = given.encode()
    found = False
    for k in keys:  # every key is compared, so the time does not tell which one matched
        found |= hmac.compare_digest(g, k.encode())
    return found


def require(right: str):
    """A dependency that lets the request through when it carries a key with ``right``
    (``"detect"`` or ``"manage"``), or when no keys are configured."""
    if right not in ("detect", "manage"):
        raise ValueError(f"unknown right {right!r}")

    async def check(request: Request, key: str | None = Security(API_KEY),
                    bearer: HTTPAuthorizationCredentials | None = Security(BEARER)) -> None:
        settings = request.app.state.settings
        manage, detect = settings.manage_key_list, settings.detect_key_list
        if not manage and not detect:
            return  # no keys configured: open
        given = key or (bearer.credentials if bearer is not None else None)
        if not given:
            raise Problem(401, "this request needs an API key (X-API-Key or Authorization: "
                               "Bearer)", kind="unauthorized",
                          headers={"WWW-Authenticate": 'Bearer realm="splatpose"'})
        allowed = manage if right == "manage" else manage + detect
        if _matches(given, allowed):
            return
        if _matches(given, manage + detect):
            raise Problem(403, f"this key may not {right}; it needs a manage key",
                          kind="forbidden")
        raise Problem(401, "unknown API key", kind="unauthorized",
                      headers={"WWW-Authenticate": 'Bearer realm="splatpose"'})

    return Depends(check)


DETECT = require("detect")
MANAGE = require("manage")
