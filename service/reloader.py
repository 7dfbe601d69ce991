"""Hot reload: watch the model store and swap in a new version of the served reference.

The store's `watch_token(name)` changes whenever an alias moves or a version is published; only
then is the reference resolved again. A new version is verified, loaded and warmed up beside the
serving one (in a thread) and swapped in atomically. A broken version is refused, counted in
pose_model_reloads_total{result="failure"} once (a forced retry of it is not counted again) and
not tried again until the token changes, while the old version keeps serving.
"""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass
from typing import Any, Literal

import torch

from model_store import ModelStore, ModelStoreError, ResolvedVersion, parse_ref
from service.engine import Engine
from service.loader import load_model, resolve_served
from service.logging import log_fields
from service.settings import Settings

__all__ = ["ReloadOutcome", "Reloader"]

log = logging.getLogger("service.reload")


@dataclass(frozen=True)
class ReloadOutcome:
    """Result of one check: success (a version was swapped in), failure (refused) or unchanged."""

    result: Literal["success", "failure", "unchanged"]
    message: str


class Reloader:
    """Loads the first version at start and then follows the served reference."""

    def __init__(self, store: ModelStore, settings: Settings, engine: Engine, device: torch.device) -> None:
        self.store = store
        self.settings = settings
        self.engine = engine
        self.device = device
        self.model_name = parse_ref(settings.model).name
        self.last_error: str | None = None
        self._seen_token: Any = None
        self._refused: dict[int, str] = {}  # version -> why, forgotten when the token changes
        self._lock = asyncio.Lock()
        self._started = False

    async def check(self, force: bool = False) -> ReloadOutcome:
        """Load the served reference's version when the store changed (or `force`) and it differs.

        Never raises for store or model problems: they come back as a failure outcome.
        """
        async with self._lock:
            initial = not self._started
            self._started = True
            try:
                token = await asyncio.to_thread(self.store.watch_token, self.model_name)
            except (ModelStoreError, OSError) as exc:
                return self._failed(f"cannot read model {self.model_name!r} in {self.store.root}: {exc}", count=False)
            if token == self._seen_token and not force:
                return ReloadOutcome("unchanged", "the model store did not change")
            if token != self._seen_token:
                self._refused.clear()
            self._seen_token = token
            try:
                resolved, note = await asyncio.to_thread(
                    resolve_served, self.store, self.settings.model, self.settings.model_fallback_latest
                )
            except (ModelStoreError, OSError) as exc:
                return self._failed(f"cannot resolve {self.settings.model}: {exc}", count=False)
            current = self.engine.model
            if current is not None and current.resolved == resolved:
                return ReloadOutcome("unchanged", f"already serving {resolved.ref}")
            refused_before = resolved.version in self._refused
            if refused_before and not force:
                return ReloadOutcome("unchanged", f"{resolved.ref} was refused: {self._refused[resolved.version]}")
            # A forced retry of a version refused already is not a new failure: counting it again
            # would let anyone who can call /v1/reload fire the reload-failure alert at will.
            return await self._load(resolved, note, count=not initial and not refused_before)

    async def _load(self, resolved: ResolvedVersion, note: str, count: bool) -> ReloadOutcome:
        start = time.perf_counter()
        log.info("loading model", extra=log_fields(ref=self.settings.model, resolved=note))
        if self.engine.model is None:
            self.engine.not_ready_reason = f"loading {note}"
        try:
            model = await asyncio.to_thread(
                load_model,
                self.store,
                resolved,
                self.settings.model,
                self.device,
                self.settings.estimator,
                self.settings.warmup,
                allow_uncalibrated=self.settings.allow_uncalibrated,
            )
        except Exception as exc:  # any failure of a new version must leave the old one serving
            self._refused[resolved.version] = f"{type(exc).__name__}: {exc}"
            log.error(
                "model version refused",
                exc_info=not isinstance(exc, ModelStoreError),
                extra=log_fields(version=resolved.ref, error=str(exc), serving=self._serving()),
            )
            return self._failed(f"{resolved.ref} was refused ({type(exc).__name__}: {exc}); still serving {self._serving()}", count)
        self.engine.metrics.model_load_seconds.observe(time.perf_counter() - start)
        old = self.engine.swap(model)
        self.last_error = None
        if count:
            self.engine.metrics.reloads.labels(result="success").inc()
        previous = old.resolved.ref if old is not None else "nothing"
        log.info("model swapped in", extra=log_fields(version=resolved.ref, previous=previous, resolved=note))
        return ReloadOutcome("success", f"now serving {resolved.ref} ({note}); was {previous}")

    def _serving(self) -> str:
        model = self.engine.model
        return model.resolved.ref if model is not None else "nothing"

    def _failed(self, message: str, count: bool) -> ReloadOutcome:
        repeated = message == self.last_error
        self.last_error = message
        if self.engine.model is None:
            self.engine.not_ready_reason = message
        if count:
            self.engine.metrics.reloads.labels(result="failure").inc()
        elif not repeated:  # a store that stays unreadable is logged once, not every poll
            log.warning("model check failed", extra=log_fields(error=message))
        return ReloadOutcome("failure", message)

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
