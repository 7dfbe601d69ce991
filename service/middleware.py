"""ASGI middleware: request ids, access logs and request metrics; request size and time limits.

Both are plain ASGI (not `BaseHTTPMiddleware`) so that bodies stream through untouched.
"""

from __future__ import annotations

import asyncio
import logging
import re
import time
import uuid
from collections.abc import Callable

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.errors import ApiError, error_body
from service.logging import log_fields
from service.metrics import ServiceMetrics

__all__ = ["BodyLimitMiddleware", "RequestContextMiddleware", "REQUEST_ID_HEADER", "SHUTTING_DOWN"]

REQUEST_ID_HEADER = "x-request-id"
_REQUEST_ID_RE = re.compile(r"[A-Za-z0-9._:@-]{1,128}")
ESTIMATE_PATH = "/estimate"
SHUTDOWN_RETRY_AFTER_S = 5  # another replica (or this one restarted) should answer by then
SHUTTING_DOWN = "shutting_down"  # scope["state"] key: the server began a graceful shutdown (service.server)
access_log = logging.getLogger("service.access")


def _header(scope: Scope, name: bytes) -> str | None:
    for key, value in scope.get("headers", ()):
        if key == name:
            return value.decode("latin-1")
    return None


async def _send_json(send: Send, status: int, body: bytes, headers: list[tuple[bytes, bytes]] = ()) -> None:
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()), *headers],
        }
    )
    await send({"type": "http.response.body", "body": body})


class RequestContextMiddleware:
    """Gives every request an id (X-Request-ID in, or a new one; echoed in the answer), writes one
    access log line per request and counts it in pose_requests_total / _duration_seconds.

    Exceptions that escape the app are answered with a JSON 500 here, and a request cancelled
    by the server (the end of the shutdown grace period) with a JSON 503 shutting_down and
    Retry-After, so nothing returns uvicorn's plain-text 500.
    """

    def __init__(self, app: ASGIApp, metrics: ServiceMetrics, model_version: Callable[[], str | None]) -> None:
        self.app = app
        self.metrics = metrics
        self.model_version = model_version

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        given = _header(scope, REQUEST_ID_HEADER.encode())
        request_id = given if given is not None and _REQUEST_ID_RE.fullmatch(given) else uuid.uuid4().hex
        scope.setdefault("state", {})["request_id"] = request_id
        is_estimate = scope["path"] == ESTIMATE_PATH and scope["method"] == "POST"
        status = 500
        started = False

        async def send_with_id(message: Message) -> None:
            nonlocal status, started
            if message["type"] == "http.response.start":
                started = True
                status = message["status"]
                headers = [(k, v) for k, v in message.get("headers", []) if k.lower() != REQUEST_ID_HEADER.encode()]
                headers.append((REQUEST_ID_HEADER.encode(), request_id.encode()))
                message = {**message, "headers": headers}
            await send(message)

        if is_estimate:
            self.metrics.inflight.inc()
        try:
            await self.app(scope, receive, send_with_id)
        except asyncio.CancelledError:
            status = 503
            if not started:
                body = error_body("shutting_down", "the server shut down before answering; retry after the Retry-After delay")
                headers = [(b"retry-after", str(SHUTDOWN_RETRY_AFTER_S).encode()), (b"connection", b"close")]
                try:
                    await _send_json(send_with_id, 503, body, headers)
                except Exception:  # the connection is gone: nobody to tell
                    pass
            raise  # uvicorn sees the cancellation and closes the connection after the answer
        except Exception:
            access_log.exception("unhandled error", extra=log_fields(request_id=request_id, path=scope["path"]))
            status = 500
            if not started:
                body = error_body("internal_error", f"the server failed to answer; report request id {request_id}")
                await _send_json(send_with_id, 500, body)
        finally:
            if is_estimate:
                self.metrics.inflight.dec()
            duration = time.perf_counter() - start
            route = scope.get("route")
            endpoint = getattr(route, "path", None) or "other"
            self.metrics.requests.labels(endpoint=endpoint, status=str(status)).inc()
            self.metrics.request_duration.labels(endpoint=endpoint).observe(duration)
            fields = log_fields(
                request_id=request_id,
                method=scope["method"],
                endpoint=endpoint,
                path=scope["path"],
                status=status,
                duration_ms=round(duration * 1e3, 2),
                model_version=self.model_version(),
            )
            access_log.log(logging.WARNING if status >= 500 else logging.INFO, "request", extra=fields)


class BodyLimitMiddleware:
    """Request size and time limits of every route: headers, body size, body pace.

    - Request line and headers over `max_header_bytes`: a JSON 431 (h11's own limit applies only
      to headers that arrive in pieces; 64 KiB in one read passed it).
    - A declared Content-Length above `max_bytes` is refused without passing the body to the app;
      otherwise the bytes are counted as they stream in (chunked uploads, or a lying
      Content-Length), and the read that crosses the limit raises `ApiError(413)`, which the app's
      handler answers. Either way the rest of the body is read and dropped first, up to twice the
      limit in all: a server that closes its socket with unread data makes the kernel reset the
      connection, and the client may then lose the 413 it was sent (seen in the suite on a busy
      machine). Bigger bodies are cut off at that point.
    - While a body is incomplete, no byte for `idle_timeout_s`, or the whole body taking over
      `total_timeout_s`, ends the read: `ApiError(408 body_timeout)` inside the app, and the
      drain of a refused body stops there. A client that declares a body and sends nothing
      holds its socket for `idle_timeout_s`, not for ever.
    - A body still arriving when the server begins a graceful shutdown is answered 503
      shutting_down at once (a client that reads while it sends sees it now), and the rest of
      the body is then read and dropped before the connection closes (one that reads only after
      sending sees it when it is done, within the shutdown grace), instead of a reset.
    """

    def __init__(self, app: ASGIApp, max_bytes: int, idle_timeout_s: float, total_timeout_s: float, max_header_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes
        self.drain_bytes = 2 * max_bytes
        self.idle_timeout_s = idle_timeout_s
        self.total_timeout_s = total_timeout_s
        self.max_header_bytes = max_header_bytes

    def _body_timeout(self, whole: bool) -> ApiError:
        why = f"took over {self.total_timeout_s:g} s in all" if whole else f"sent nothing for {self.idle_timeout_s:g} s"
        return ApiError(408, "body_timeout", f"the request body {why}; send it faster or smaller", {"Connection": "close"})

    async def _next(self, receive: Receive, deadline: float) -> Message:
        """The next body message, within the idle and total deadlines (408 body_timeout past one)."""
        loop = asyncio.get_running_loop()
        wait = min(self.idle_timeout_s, deadline - loop.time())
        try:
            return await asyncio.wait_for(receive(), max(wait, 0.0))
        except asyncio.TimeoutError:
            raise self._body_timeout(whole=loop.time() >= deadline) from None

    async def _drain(self, receive: Receive, received: int, deadline: float) -> None:
        """Read and drop the rest of the body until it ends, `drain_bytes` have come in all, or
        the client goes quiet (the answer waiting on the drain then goes out as it is)."""
        while received <= self.drain_bytes:
            try:
                message = await self._next(receive, deadline)
            except ApiError:  # quiet past a deadline
                return
            if message["type"] != "http.request":
                return
            received += len(message.get("body", b""))
            if not message.get("more_body", False):
                return

    def _too_large(self, size: str) -> ApiError:
        return ApiError(
            413,
            "body_too_large",
            f"the request body is {size} bytes, more than this server's limit of {self.max_bytes} bytes; "
            "send smaller images (e.g. PNG-compressed, or JPEG for rgb)",
        )

    def _header_bytes(self, scope: Scope) -> int:
        """The request line and headers as sent (h11 keeps them without the CRLFs)."""
        line = len(scope["method"]) + len(scope.get("raw_path") or b"") + len(scope.get("query_string") or b"") + 12
        return line + sum(len(k) + len(v) + 4 for k, v in scope.get("headers", ())) + 2

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        close = [(b"connection", b"close")]
        if (size := self._header_bytes(scope)) > self.max_header_bytes:
            message = f"the request line and headers are {size} bytes, more than this server's limit of {self.max_header_bytes}"
            await _send_json(send, 431, error_body("headers_too_large", message), close)
            return
        deadline = asyncio.get_running_loop().time() + self.total_timeout_s
        declared = _header(scope, b"content-length")
        if declared is not None and declared.strip().isdigit() and int(declared) > self.max_bytes:
            error = self._too_large(declared.strip())
            await self._drain(receive, 0, deadline)  # a client that stops sending gets its 413 then
            await _send_json(send, error.status, error.body(), close)
            return
        received = 0
        body_done = drain_before_close = False

        async def limited_receive() -> Message:
            nonlocal received, body_done, drain_before_close
            if body_done:  # after the body: http.disconnect, whenever it comes
                return await receive()
            message = await self._next(receive, deadline)
            if message["type"] != "http.request":
                return message
            body_done = not message.get("more_body", False)
            received += len(message.get("body", b""))
            if received > self.max_bytes:
                if not body_done:
                    await self._drain(receive, received, deadline)
                raise self._too_large(f"over {received}")
            if not body_done and scope.get("state", {}).get(SHUTTING_DOWN):
                drain_before_close = True
                raise ApiError(
                    503,
                    "shutting_down",
                    "the server is shutting down; retry after the Retry-After delay (another replica may answer)",
                    {"Retry-After": str(SHUTDOWN_RETRY_AFTER_S), "Connection": "close"},
                )
            return message

        async def draining_send(message: Message) -> None:
            if drain_before_close and message["type"] == "http.response.body" and not message.get("more_body", False):
                await send({**message, "more_body": True})  # the whole answer (Content-Length), not yet its end
                await self._drain(receive, received, deadline)
                message = {"type": "http.response.body", "body": b"", "more_body": False}
            await send(message)

        await self.app(scope, limited_receive, draining_send)
