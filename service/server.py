"""uvicorn options of the service: connection limits, keep-alive and header timeouts.

    config = uvicorn_config(app, settings)        # what `python -m service` runs
    uvicorn.Server(config).run()

uvicorn closes idle keep-alive connections (`timeout_keep_alive`) but not a connection that
never completes its request headers: a client that connects and sends nothing, or one header
byte a second, would hold a socket forever. `HeaderTimeoutH11Protocol` closes those after
`header_timeout_s`. `limit_concurrency` bounds open connections plus running requests (uvicorn
answers its own plain-text 503 above it), `h11_max_incomplete_event_size` the request line and
headers.
"""

from __future__ import annotations

import asyncio
from typing import Any

import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from service.settings import Settings

__all__ = ["HeaderTimeoutH11Protocol", "header_timeout_protocol", "uvicorn_config"]


class HeaderTimeoutH11Protocol(H11Protocol):
    """h11 protocol that closes a connection whose request headers are not complete
    `header_timeout_s` after it connected or after the first byte of its next request."""

    header_timeout_s: float = 10.0

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._header_timer: asyncio.TimerHandle | None = None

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
