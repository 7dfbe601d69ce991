"""The engine: the one object that owns the device and the served model.

The request path is told once, in docs/ARCHITECTURE.md ("One request"). The engine's part: CPU
work runs in `cpu_pool` threads, never on the event loop; every scene-network pass runs in the one
device thread (`fcgf6d.passes.DeviceQueue`), which batches the passes that wait together across
requests (up to `max_batch`), while the searches run in the estimator's search pool.

A request that timed out or whose client left sets its cancel event: it is checked before each
stage and before each object of the solve, so its thread stops within one object's search.

The model is swapped whole (`swap`); every job keeps the `LoadedModel` it was prepared with, so a
batch in flight finishes on the version it started on while new requests use the new one.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import math
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

from fcgf6d.estimator import Frame, PoseResult
from fcgf6d.frames import Cancelled
from fcgf6d.passes import DeviceQueue
from fcgf6d.pose_request import PoseRequest
from service.errors import not_ready, overloaded
from service.loader import LoadedModel
from service.metrics import ServiceMetrics
from service.settings import Settings

__all__ = ["Engine", "EstimateOutcome"]

log = logging.getLogger("service.engine")
T = TypeVar("T")
MIN_SCENE_POINTS = 3  # a rigid pose needs three points
SERVICE_TIME_ALPHA = 0.2  # weight of the newest request in the moving average behind Retry-After
LOOP_PROBE_S = 0.1  # the event-loop lag probe's sleep (10 wake-ups a second)


@dataclass
class EstimateOutcome:
    """What one request gets back: poses (sorted by object id, instance), ids not found, the
    model that answered, and stage timings in ms (preprocess, network, registration, [refine],
    queue: its first pass's wait for the device, batch_size: the requests in that pass)."""

    model: LoadedModel
    poses: list[PoseResult]
    not_found: list[int]
    timings_ms: dict[str, float]


def lower_thread_priority(nice: int) -> None:
    """Raise the calling thread's nice value by `nice` (Linux schedules threads apart; threads it
    starts later, such as its OpenMP team, inherit it). Elsewhere, or when refused, a no-op."""
    if nice <= 0 or not sys.platform.startswith("linux"):  # elsewhere PRIO_PROCESS names the process
        return
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + nice))
    except OSError as exc:  # e.g. a sandbox without the syscall: serve at the same priority
        log.warning("could not lower the compute threads' priority: %s", exc)


def freeze_heap(collect: bool) -> int:
    """Take every object alive now out of the cyclic garbage collector's reach (`gc.freeze`) and
    return how many are frozen. torch, Open3D, the app and the model are about 250,000 tracked
    objects that each full collection would otherwise traverse while holding the GIL: 20-160 ms
    pauses of every thread, the event loop's refusals included (docs/service.md). `collect` first frees what is
    garbage already (once, at start: a collection is such a pause). Frozen objects are still freed
    by reference counting, as an old model is after a reload; only cycles among them stay."""
    if collect:
        gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


class Engine:
    """Admission, batching and the served model. Create it with the app; call `start()` from the
    running event loop (the lifespan) and `stop()` at shutdown."""

    def __init__(self, settings: Settings, metrics: ServiceMetrics) -> None:
        self.settings = settings
        self.metrics = metrics
        self._model: LoadedModel | None = None
        self._admitted = 0
        self._uploading = 0
        self._reserved_mb = 0.0  # predicted MiB and seconds of the running requests (reserve)
        self._reserved_s = 0.0
        self._service_s: float | None = None  # moving average of an admitted request's time
        # The device thread (started at its first pass); requests are served from start() to stop().
        self.device = DeviceQueue(
            max_batch=settings.max_batch,
            batch_wait_ms=settings.batch_wait_ms,
            torch_threads=settings.cpu_threads,
            initializer=lambda: lower_thread_priority(settings.compute_nice),
            on_pass=self._on_pass,
        )
        self._running = False
        self._refreeze: asyncio.TimerHandle | None = None  # the heap's next freeze after a reload
        self._lag_probe: asyncio.Task[None] | None = None
        self.cpu_pool = ThreadPoolExecutor(settings.solve_workers, "pose-cpu", lower_thread_priority, (settings.compute_nice,))
        self.not_ready_reason = "the model is loading"

    # ------------------------------------------------------------------ model

    @property
    def model(self) -> LoadedModel | None:
        return self._model

    def swap(self, model: LoadedModel) -> LoadedModel | None:
        """Serve `model` from now on (atomic: one reference assignment); returns the old one."""
        old = self._model
        self._use_device(model)
        self._model = model
        previous = (old.name, old.version) if old is not None else None
        self.metrics.set_model(model.name, model.version, previous)
        for entry in model.bundle.objects.values():  # every object's series exists from the start
            self.metrics.estimates.labels(object=entry.name)
        if self.settings.gc_freeze:
            self._freeze_after_swap(first=old is None)
        return old

    def _freeze_after_swap(self, first: bool) -> None:
        """Freeze the heap at the first load. At a reload the old model was frozen with the rest,
        and frozen cycles are never collected (the estimator and its search policy form one): the
        heap is unfrozen now and frozen again once every request that could still hold the old
        model has finished (`request_timeout_s`), after one collection that frees it."""
        if first:
            freeze_heap(collect=True)
            return
        gc.unfreeze()
        if self._refreeze is not None:
            self._refreeze.cancel()
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:  # swapped outside the service's loop (a script): collect as usual
            return
        self._refreeze = loop.call_later(self.settings.request_timeout_s + 1.0, freeze_heap, True)

    def require_model(self) -> LoadedModel:
        """The served model, or 503 not_ready (with Retry-After) when none is loaded yet."""
        model = self._model
        if model is None:
            raise not_ready(f"no model is loaded yet: {self.not_ready_reason}; retry shortly")
        return model

    # ---------------------------------------------------------------- admission

    def retry_after_s(self) -> int:
        """Seconds until a slot is likely free: the admitted requests (plus the caller) times the
        average time of one, over the solve workers; within [retry_after_s, max_retry_after_s]."""
        low, high = self.settings.retry_after_s, max(self.settings.retry_after_s, self.settings.max_retry_after_s)
        if self._service_s is None:
            return low
        estimate = math.ceil(self._service_s * (self._admitted + 1) / self.settings.solve_workers)
        return min(high, max(low, estimate))

    def check_capacity(self) -> None:
        """503 overloaded at once when every admission slot is taken: a request that could not
        be admitted is refused before its body is read (shedding load must be cheap)."""
        if self._admitted >= self.settings.queue_size:
            self.metrics.rejected.labels(reason="overloaded").inc()
            raise overloaded(
                f"the server is busy ({self._admitted} requests in progress, limit {self.settings.queue_size}); "
                "retry after the Retry-After delay",
                self.retry_after_s(),
                body_unread=True,
            )

    @contextlib.contextmanager
    def upload_slot(self) -> Iterator[None]:
        """Count a request whose body is being received against `max_uploads` (503 above): slow
        uploaders hold these, never an admission slot."""
        if self._uploading >= self.settings.max_uploads:
            self.metrics.rejected.labels(reason="uploads").inc()
            raise overloaded(
                f"the server is receiving {self._uploading} request bodies (limit {self.settings.max_uploads}); "
                "retry after the Retry-After delay",
                self.retry_after_s(),
                body_unread=True,
            )
        self._uploading += 1
        try:
            yield
        finally:
            self._uploading -= 1

    @contextlib.contextmanager
    def reserve(self, mebibytes: float, seconds: float) -> Iterator[None]:
        """Hold the request's predicted peak memory and time (`service.cost`) while it runs.

        503 overloaded when the running requests have not left that much: memory beyond
        `memory_budget_mb`, or time beyond `admission_time_share` x `request_timeout_s` (one
        request alone already keeps both cores busy, so the running requests' predicted seconds
        add up). A request alone is never refused here: one that could never fit got 422
        over_budget at decode.
        """
        s = self.settings
        time_limit = s.admission_time_share * s.request_timeout_s
        if self._reserved_mb > 0 and self._reserved_mb + mebibytes > s.memory_budget_mb:
            why = f"memory budget is taken ({self._reserved_mb:.0f} of {s.memory_budget_mb:.0f} MiB reserved; this request needs about {mebibytes:.0f})"
        elif self._reserved_s > 0 and self._reserved_s + seconds > time_limit:
            why = f"running requests need about {self._reserved_s:.1f} s more; with this one's {seconds:.1f} s it would not finish in time"
        else:
            why = ""
        if why:
            self.metrics.rejected.labels(reason="budget").inc()
            # At least until the running requests' predicted work is done, within the configured bound.
            retry_s = min(max(s.retry_after_s, s.max_retry_after_s), max(self.retry_after_s(), math.ceil(self._reserved_s)))
            raise overloaded(f"the server's {why}; retry after the Retry-After delay", retry_s)
        self._reserved_mb += mebibytes
        self._reserved_s += seconds
        self.metrics.reserved_memory.set(self._reserved_mb)
        try:
            yield
        finally:
            self._reserved_mb -= mebibytes
            self._reserved_s -= seconds
            self.metrics.reserved_memory.set(self._reserved_mb)

    @contextlib.contextmanager
    def admit(self) -> Iterator[None]:
        """Count a request against `queue_size`; 503 overloaded when the bound is reached."""
        self.check_capacity()
        self._admitted += 1
        self.metrics.admitted.set(self._admitted)
        start = time.perf_counter()
        try:
            yield
        finally:
            self._admitted -= 1
            self.metrics.admitted.set(self._admitted)
            took = time.perf_counter() - start
            self._service_s = took if self._service_s is None else (1 - SERVICE_TIME_ALPHA) * self._service_s + SERVICE_TIME_ALPHA * took

    async def run_cpu(self, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        """Run blocking CPU work (decode, preprocess, solve) in the engine's thread pool."""
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self.cpu_pool, lambda: fn(*args, **kwargs))

    # ------------------------------------------------------------------ serving

    async def estimate(
        self, model: LoadedModel, frame: Frame, request: PoseRequest, cancel: threading.Event | None = None
    ) -> EstimateOutcome:
        """Poses of `request` (resolved against `model`, which answers it whatever is swapped in
        meanwhile) in `frame`; raises 503 when the engine is not running and `Cancelled` once
        `cancel` is set (checked between stages and objects)."""
        cancel = cancel if cancel is not None else threading.Event()
        stage_timings = model.estimator.stage_timings
        if not np.any(frame.depth):
            # Nothing measured: every object is "not found"; the network has nothing to look at.
            return EstimateOutcome(model, [], request.ids, stage_timings(None))
        scene = await self.run_cpu(_unless_cancelled, cancel, model.estimator.prepare, frame, request)
        if scene.network_points < MIN_SCENE_POINTS:  # e.g. everything beyond max_depth_mm
            return EstimateOutcome(model, [], request.ids, stage_timings(scene))
        if not self._running:
            raise not_ready("the engine is not running (starting or shutting down)")
        # The solve sends its clouds to the device thread (self.device) and searches each object
        # as its pass comes back; the model it was prepared with answers, whatever swapped meanwhile.
        poses, not_found, solved = await self.run_cpu(
            _unless_cancelled, cancel, model.estimator.solve, scene, None, request, should_stop=cancel.is_set
        )
        return EstimateOutcome(model, poses, not_found, stage_timings(scene, solved))  # solve sorts both

    def _on_pass(self, requests: int, pass_ms: float, waiting: int) -> None:
        """After each network pass (in the device thread): its batch size and the queue left."""
        self.metrics.batch_size.observe(requests)
        self.metrics.queue_depth.set(waiting)

    def start(self) -> None:
        """Start the device thread and the event-loop lag probe (call from the running event loop)."""
        if not self._running:
            self._running = True
            self._lag_probe = asyncio.create_task(self._probe_loop_lag(), name="pose-loop-lag")

    def _use_device(self, model: LoadedModel) -> None:
        """Send `model`'s network passes to the device thread, its searches to niced threads."""
        nice = self.settings.compute_nice
        model.estimator.use_threads(self.device, lambda: lower_thread_priority(nice))

    async def _probe_loop_lag(self) -> None:
        """Observe how late the loop wakes from a `LOOP_PROBE_S` sleep: the time every request
        that arrived meanwhile waited before the loop could accept, parse or refuse it."""
        while True:
            start = time.perf_counter()
            await asyncio.sleep(LOOP_PROBE_S)
            self.metrics.loop_lag.observe(max(0.0, time.perf_counter() - start - LOOP_PROBE_S))

    async def stop(self) -> None:
        """Fail the passes still waiting for the device (503), stop the probe, free the threads."""
        if self._refreeze is not None:
            self._refreeze.cancel()
        if self._lag_probe is not None:
            self._lag_probe.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._lag_probe
            self._lag_probe = None
        self._running = False
        self.device.close(not_ready("the server is shutting down"))
        self.cpu_pool.shutdown(wait=False, cancel_futures=True)


def _unless_cancelled(cancel: threading.Event, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
    """`fn(*args, **kwargs)` unless `cancel` was set while the call waited for a thread."""
    if cancel.is_set():
        raise Cancelled(f"the request was given up before {getattr(fn, '__name__', 'a stage')}")
    return fn(*args, **kwargs)
