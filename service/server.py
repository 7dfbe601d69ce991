"""uvicorn options of the service: connection limits, keep-alive and header timeouts.

    config = uvicorn_config(app, settings)        # what `python -m service` runs
    uvicorn.Server(config).run()

uvicorn closes idle keep-alive connections (`timeout_keep_alive`) but not a connection that
never completes its request headers: a client that connects and sends nothing, or one header
byte a second, would hold a socket forever. `HeaderTimeoutH11Protocol` closes those after
`header_timeout_s`; a body that stalls is `service.middleware.BodyLimitMiddleware`'s.
`limit_concurrency` bounds open connections plus running requests (uvicorn answers its own
plain-text 503 above it; probes are exempt), `h11_max_incomplete_event_size` the request line and
headers while they arrive in pieces (the middleware checks their whole size).
"""

from __future__ import annotations

import asyncio
from typing import Any

import h11
import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from service.middleware import SHUTTING_DOWN
from service.settings import Settings

__all__ = ["HeaderTimeoutH11Protocol", "PROBE_PATHS", "header_timeout_protocol", "uvicorn_config"]

PROBE_PATHS = frozenset({"/healthz", "/readyz", "/metrics"})
SHUTDOWN_DRAIN_S = 3.0  # the end of the shutdown grace kept for answering uploads still in flight


class HeaderTimeoutH11Protocol(H11Protocol):
    """h11 protocol that closes a connection whose request headers are not complete
    `header_timeout_s` after it connected or after the first byte of its next request.

    Probes (`GET`/`HEAD` of `PROBE_PATHS`) are exempt from `limit_concurrency`: they cost
    microseconds, and a liveness probe that got uvicorn's 503 while clients held every
    connection would have the orchestrator restart a healthy pod.
    """

    header_timeout_s: float = 10.0

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._limit_concurrency: int | None = None
        super().__init__(*args, **kwargs)
        self._header_timer: asyncio.TimerHandle | None = None

    # uvicorn reads `self.limit_concurrency` right after it set `self.scope` for a new request.
    @property  # type: ignore[override]
    def limit_concurrency(self) -> int | None:
        scope = getattr(self, "scope", None)
        if scope is not None and scope.get("path") in PROBE_PATHS and scope.get("method") in ("GET", "HEAD"):
            return None
        return self._limit_concurrency

    @limit_concurrency.setter
    def limit_concurrency(self, value: int | None) -> None:
        self._limit_concurrency = value

    def _awaiting_headers(self) -> bool:
        return self.cycle is None or self.cycle.response_complete

    def _arm(self) -> None:
        if self._header_timer is None:
            self._header_timer = self.loop.call_later(self.header_timeout_s, self._header_timeout)

    def _disarm(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _header_timeout(self) -> None:
        self._header_timer = None
        if self._awaiting_headers() and not self.transport.is_closing():
            self.transport.close()

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm()

    def data_received(self, data: bytes) -> None:
        if self._awaiting_headers():
            self._arm()  # a new request started (on keep-alive, uvicorn's idle timer stops here)
        super().data_received(data)
        if not self._awaiting_headers():
            self._disarm()

    def shutdown(self) -> None:
        """Graceful shutdown starts. A request whose body is still arriving may finish it and be
        answered as usual; if it is still arriving `SHUTDOWN_DRAIN_S` before the grace ends, it
        is told so (its receive wakes with `scope["state"]["shutting_down"]`): the middleware
        answers it 503 shutting_down and reads the rest of its body meanwhile, so that a client
        that reads only after sending gets the answer instead of a reset when the process ends."""
        cycle = self.cycle
        if cycle is not None and not cycle.response_complete and self.conn.their_state is h11.SEND_BODY:
            grace = float(self.config.timeout_graceful_shutdown or 0)
            self.loop.call_later(max(0.0, grace - min(SHUTDOWN_DRAIN_S, grace / 2)), self._tell_shutting_down, cycle)
        super().shutdown()

    def _tell_shutting_down(self, cycle: Any) -> None:
        if cycle is self.cycle and not cycle.response_complete and self.conn.their_state is h11.SEND_BODY:
            cycle.scope.setdefault("state", {})[SHUTTING_DOWN] = True
            cycle.message_event.set()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)


def header_timeout_protocol(seconds: float) -> type[HeaderTimeoutH11Protocol]:
    """A `HeaderTimeoutH11Protocol` subclass with its timeout set (uvicorn takes a class)."""
    if not seconds > 0:
        raise ValueError(f"header timeout must be positive seconds, got {seconds}")
    return type("HeaderTimeoutH11Protocol", (HeaderTimeoutH11Protocol,), {"header_timeout_s": float(seconds)})


def uvicorn_config(app: Any, settings: Settings, **overrides: Any) -> uvicorn.Config:
    """The uvicorn config of `app` under `settings` (`overrides`: extra uvicorn.Config keywords)."""
    options: dict[str, Any] = dict(
        host=settings.host,
        port=settings.port,
        log_config=None,
        access_log=False,
        log_level=settings.log_level,
        timeout_graceful_shutdown=settings.shutdown_grace_s,
        lifespan="on",
        http=header_timeout_protocol(settings.header_timeout_s),
        timeout_keep_alive=settings.keep_alive_s,
        limit_concurrency=settings.max_connections,
        h11_max_incomplete_event_size=settings.max_header_bytes,
    )
    return uvicorn.Config(app, **{**options, **overrides})
