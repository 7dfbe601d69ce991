"""Credentials of the admin endpoints (`POST /v1/reload` and any later one).

    guard = AdminGuard(admin_token(settings))
    guard.check(request)        # raises ApiError 403 / 401 / 415, else returns

Off (403 admin_disabled) unless a token is configured; then `Authorization: Bearer <token>` is
required and compared in constant time. A browser can send a cross-site "simple" POST (no
preflight) with no custom headers, so besides the token (which such a request cannot carry),
a request with a foreign `Origin` or a simple-request body type is refused before anything runs.
"""

from __future__ import annotations

import hmac
from urllib.parse import urlsplit

from starlette.requests import Request

from service.errors import ApiError

__all__ = ["AdminGuard", "SIMPLE_CONTENT_TYPES"]

# The body types a cross-site form or fetch may send without a CORS preflight.
SIMPLE_CONTENT_TYPES = ("application/x-www-form-urlencoded", "multipart/form-data", "text/plain")


def _same_origin(origin: str, host: str | None) -> bool:
    """Whether an `Origin` header names the server itself (scheme-less host:port compare)."""
    if origin == "null" or host is None:
        return False
    return urlsplit(origin).netloc.lower() == host.lower()


class AdminGuard:
    """Checks one request for admin rights; `token` None disables the admin endpoints."""

    def __init__(self, token: bytes | None) -> None:
        self.token = token

    @property
    def enabled(self) -> bool:
        return self.token is not None

    def check(self, request: Request) -> None:
        """Return when `request` may use an admin endpoint.

        Raises:
            ApiError: 403 admin_disabled (no token configured), 403 cross_origin (foreign
                Origin), 415 unsupported_media_type (a simple-request body type), 401
                unauthorized (no or a wrong Bearer token; with WWW-Authenticate).
        """
        if self.token is None:
            raise ApiError(
                403,
                "admin_disabled",
                "admin endpoints are off: start the service with POSE_ADMIN_TOKEN or POSE_ADMIN_TOKEN_FILE to enable them",
            )
        origin = request.headers.get("origin")
        if origin is not None and not _same_origin(origin, request.headers.get("host")):
            raise ApiError(403, "cross_origin", f"admin endpoints refuse cross-site requests (Origin {origin[:100]!r})")
        content_type = (request.headers.get("content-type") or "").split(";")[0].strip().lower()
        if content_type in SIMPLE_CONTENT_TYPES:
            raise ApiError(415, "unsupported_media_type", f"admin endpoints take no {content_type} body; send none")
        scheme, _, given = (request.headers.get("authorization") or "").partition(" ")
        # compare_digest on bytes: constant time in the token's content (only its length leaks).
        if scheme.lower() != "bearer" or not hmac.compare_digest(given.strip().encode("utf-8", "replace"), self.token):
            raise ApiError(
                401,
                "unauthorized",
                "admin endpoints need the header Authorization: Bearer <POSE_ADMIN_TOKEN>",
                {"WWW-Authenticate": 'Bearer realm="pose-admin"'},
            )
