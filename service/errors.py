"""The service's error type and its JSON shape `{"error": {"code": .., "message": ..}}`.

Every failure a client can see goes through `ApiError`, so the status, a machine-readable code
and a message that says how to fix the request travel together.
"""

from __future__ import annotations

import json
from collections.abc import Mapping

__all__ = ["ApiError", "error_body", "not_ready", "overloaded"]


class ApiError(Exception):
    """An error answered to the client.

    Attributes:
        status: HTTP status code.
        code: machine-readable, snake_case (`invalid_image`, `overloaded`, ...).
        message: what is wrong and how to fix it.
        headers: extra response headers (e.g. `Retry-After`).
    """

    def __init__(self, status: int, code: str, message: str, headers: Mapping[str, str] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.headers = dict(headers or {})

    def body(self) -> bytes:
        return error_body(self.code, self.message)


def error_body(code: str, message: str) -> bytes:
    """The JSON bytes of an error answer."""
    return json.dumps({"error": {"code": code, "message": message}}).encode()


def not_ready(message: str, retry_after_s: int = 5) -> ApiError:
    """503 while no model is loaded."""
    return ApiError(503, "not_ready", message, {"Retry-After": str(retry_after_s)})


def overloaded(message: str, retry_after_s: int = 1, code: str = "overloaded", body_unread: bool = False) -> ApiError:
    """503 when the admission bound is reached or a request ran past its deadline.

    body_unread: refused before the request body was read; the answer closes the connection, so
    that the server does not receive (and throw away) a body it will not use: under a storm of
    refused uploads that draining was most of the event loop's work.
    """
    headers = {"Retry-After": str(retry_after_s)}
    if body_unread:
        headers["Connection"] = "close"
    return ApiError(503, code, message, headers)
