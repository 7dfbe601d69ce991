"""Hot reload: watch the model store and swap in a new version of the served reference.

The store's `watch_token(name)` changes whenever an alias moves or a version is published; only
then is the reference resolved again. A new version is verified, loaded and warmed up beside the
serving one (in a thread) and swapped in atomically. A broken version is refused, counted in
pose_model_reloads_total{result="failure"} once (a forced retry of it is not counted again) and
not tried again until the token changes, while the old version keeps serving.

Every store call runs in a thread of its own under a deadline (`store_timeout_s` for reads,
`load_timeout_s` for a whole load): a store that stalls (an S3 endpoint that stops answering, an
NFS mount that hangs, a FIFO where a file should be) fails the check, is counted like any other
failure and shows in /readyz, and the next check starts afresh. A thread cannot be stopped, so
a stalled call is left to finish on its own; at most `MAX_STALLED_CALLS` are left at once.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import datetime as dt
import functools
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, TypeVar

import torch

from model_store import ModelStore, ModelStoreError, ResolvedVersion, parse_ref
from service.engine import Engine
from service.loader import load_model, resolve_served
from service.logging import log_fields
from service.settings import Settings

__all__ = ["MAX_STALLED_CALLS", "ReloadOutcome", "Reloader", "StoreStalled"]

log = logging.getLogger("service.reload")
T = TypeVar("T")
MAX_STALLED_CALLS = 4  # stalled store threads left running before checks stop starting new ones


class StoreStalled(TimeoutError):
    """A model-store call did not return within its deadline."""


@dataclass(frozen=True)
class ReloadOutcome:
    """Result of one check: success (a version was swapped in), failure (refused) or unchanged.

    message: the whole story (store paths and errors included), for logs and the admin answer;
    public: the same without paths or error texts, for /readyz and the not-ready 503.
    """

    result: Literal["success", "failure", "unchanged"]
    message: str
    public: str = ""
    at: str = ""


class Reloader:
    """Loads the first version at start and then follows the served reference.

    `last` is the latest check that did something (a swap or a failure), for /readyz.
    """

    def __init__(self, store: ModelStore, settings: Settings, engine: Engine, device: torch.device) -> None:
        self.store = store
        self.settings = settings
        self.engine = engine
        self.device = device
        self.model_name = parse_ref(settings.model).name
        self.last_error: str | None = None
        self.last: ReloadOutcome | None = None
        self._seen_token: Any = None
        self._refused: dict[int, str] = {}  # version -> why, forgotten when the token changes
        self._stalled: set[concurrent.futures.Future[Any]] = set()
        self._lock = asyncio.Lock()
        self._started = False

    async def _call(self, what: str, timeout_s: float, fn: Callable[..., T], *args: Any) -> T:
        """`fn(*args)` in a thread of its own, awaited at most `timeout_s`.

        Raises:
            StoreStalled: it did not return in time (it is left running), or `MAX_STALLED_CALLS`
                earlier calls are still stalled (nothing is started).
        """
        self._stalled = {f for f in self._stalled if not f.done()}
        self.engine.metrics.store_stalled_calls.set(len(self._stalled))
        if len(self._stalled) >= MAX_STALLED_CALLS:
            raise StoreStalled(f"{len(self._stalled)} earlier model-store calls are still stalled; not starting {what}")
        future: concurrent.futures.Future[T] = concurrent.futures.Future()

        def run() -> None:
            if not future.set_running_or_notify_cancel():
                return
            try:
                future.set_result(fn(*args))
            except BaseException as exc:  # handed to the awaiting check (or dropped once it gave up)
                future.set_exception(exc)

        threading.Thread(target=run, name="pose-store-call", daemon=True).start()
        try:
            return await asyncio.wait_for(asyncio.wrap_future(future), timeout_s)
        except asyncio.TimeoutError:
            self._stalled.add(future)
            self.engine.metrics.store_stalled_calls.set(len(self._stalled))
            raise StoreStalled(f"{what} did not return within {timeout_s:g} s") from None

    async def check(self, force: bool = False) -> ReloadOutcome:
        """Load the served reference's version when the store changed (or `force`) and it differs.

        Never raises for store or model problems: they come back as a failure outcome, counted
        in pose_model_reloads_total{result="failure"}.
        """
        async with self._lock:
            initial = not self._started
            self._started = True
            read_s = self.settings.store_timeout_s
            try:
                token = await self._call("reading the model store", read_s, self.store.watch_token, self.model_name)
            except StoreStalled as exc:
                return self._failed(f"the model store {self.store.root} stalled: {exc}", f"the model store stalled: {exc}", True)
            except (ModelStoreError, OSError) as exc:
                message = f"cannot read model {self.model_name!r} in {self.store.root}: {exc}"
                return self._failed(message, f"cannot read model {self.model_name!r}: {self._public(exc)}", True)
            if token == self._seen_token and not force:
                return ReloadOutcome("unchanged", "the model store did not change")
            if token != self._seen_token:
                self._refused.clear()
            try:
                resolved, note = await self._call(
                    "resolving the served reference",
                    read_s,
                    resolve_served,
                    self.store,
                    self.settings.model,
                    self.settings.model_fallback_latest,
                )
            except StoreStalled as exc:
                return self._failed(f"the model store {self.store.root} stalled: {exc}", f"the model store stalled: {exc}", True)
            except (ModelStoreError, OSError) as exc:
                message = f"cannot resolve {self.settings.model}: {exc}"
                return self._failed(message, f"cannot resolve {self.settings.model}: {self._public(exc)}", True)
            # Seen only once resolved: a store that failed mid-check is checked again next time.
            self._seen_token = token
            current = self.engine.model
            if current is not None and current.resolved == resolved:
                self._cleared()
                return ReloadOutcome("unchanged", f"already serving {resolved.ref}")
            refused_before = resolved.version in self._refused
            if refused_before and not force:
                return ReloadOutcome("unchanged", f"{resolved.ref} was refused: {self._refused[resolved.version]}")
            # A forced retry of a version refused already is not a new failure: counting it again
            # would let anyone who can call /v1/reload fire the reload-failure alert at will.
            return await self._load(resolved, note, initial=initial, count=not refused_before)

    async def _load(self, resolved: ResolvedVersion, note: str, initial: bool, count: bool) -> ReloadOutcome:
        start = time.perf_counter()
        log.info("loading model", extra=log_fields(ref=self.settings.model, resolved=note))
        if self.engine.model is None:
            self.engine.not_ready_reason = f"loading {resolved.ref}"
        s = self.settings
        try:
            load = functools.partial(load_model, allow_uncalibrated=s.allow_uncalibrated)
            model = await self._call(
                f"loading {resolved.ref}", s.load_timeout_s, load, self.store, resolved, s.model, self.device, s.estimator, s.warmup
            )
        except Exception as exc:  # any failure of a new version must leave the old one serving
            self._refused[resolved.version] = f"{type(exc).__name__}: {exc}"
            log.error(
                "model version refused",
                exc_info=not isinstance(exc, (ModelStoreError, StoreStalled)),
                extra=log_fields(version=resolved.ref, error=str(exc), serving=self._serving()),
            )
            message = f"{resolved.ref} was refused ({type(exc).__name__}: {exc}); still serving {self._serving()}"
            public = f"{resolved.ref} was refused ({self._public(exc)}); still serving {self._serving()}"
            return self._failed(message, public, count)
        self.engine.metrics.model_load_seconds.observe(time.perf_counter() - start)
        old = self.engine.swap(model)
        if not initial:
            self.engine.metrics.reloads.labels(result="success").inc()
        previous = old.resolved.ref if old is not None else "nothing"
        log.info("model swapped in", extra=log_fields(version=resolved.ref, previous=previous, resolved=note))
        message = f"now serving {resolved.ref} ({note}); was {previous}"
        self._cleared()
        self.last = ReloadOutcome("success", message, message, _now())
        return self.last

    def _public(self, exc: Exception) -> str:
        """`exc`'s text with the store's location left out (an unauthenticated answer shows it)."""
        return f"{type(exc).__name__}: {exc}".replace(str(self.store.root), "<store>")

    def _serving(self) -> str:
        model = self.engine.model
        return model.resolved.ref if model is not None else "nothing"

    def _cleared(self) -> None:
        self.last_error = None
        self.engine.metrics.reload_failing.set(0)

    def _failed(self, message: str, public: str, count: bool) -> ReloadOutcome:
        repeated = message == self.last_error
        self.last_error = message
        if self.engine.model is None:
            self.engine.not_ready_reason = public
        self.engine.metrics.reload_failing.set(1)
        if count:
            self.engine.metrics.reloads.labels(result="failure").inc()
        if not repeated:  # a store that stays unreadable is logged once, not every poll
            log.warning("model check failed", extra=log_fields(error=message))
        self.last = ReloadOutcome("failure", message, public, _now())
        return self.last

    async def run(self) -> None:
        """The first load, then a check every `reload_poll_s` (forever; cancel to stop)."""
        await self.check()
        if self.settings.reload_poll_s <= 0:
            return
        while True:
            await asyncio.sleep(self.settings.reload_poll_s)
            try:
                await self.check()
            except Exception:  # keep watching whatever happens
                log.exception("reload check crashed")


def _now() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
