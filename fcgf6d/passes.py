"""Where a search's work runs: scene-network passes and search threads.

The search (`fcgf6d.search_policy`) never runs the network itself: it submits the clouds it needs
(`submit`) and receives their features through a future, so that the search of the crops that are
ready overlaps the pass of the others. Two implementations:

- `InlinePasses` runs each pass in the calling thread (scripts, tests: nothing overlaps);
- `DeviceQueue` owns one thread, the only one that runs the network (the service's device thread,
  see `service.engine`): passes wait in order, and the submissions of different requests that wait
  together go through in one batched pass (at most `max_points` points and `max_batch` requests).
  A speculative submission (the crops a search will probably ask for next, see
  `fcgf6d.search_rounds`) waits behind every other one: it only fills time the device would idle.

`SearchThreads` holds an estimator's choice of passes and its pool of search threads.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import wait as futures_wait
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar

import torch

from fcgf6d.estimator_config import EstimatorConfig

__all__ = ["DeviceQueue", "FeaturePasses", "InlinePasses", "NetworkFn", "PassResult", "PassSlot", "SearchThreads", "split_passes"]

T = TypeVar("T")

# The scene network of one estimator: one (C_i, F) feature tensor per cloud (an object with a
# `coords` (C_i, 3) int32 array), on the device.
NetworkFn = Callable[[Sequence[Any]], list[torch.Tensor]]


@dataclass(frozen=True)
class PassResult:
    """One submission's features (in its clouds' order) and what its pass cost it: `network_ms`
    is the pass's wall time shared by voxel count among the submissions in it, `wait_ms` the time
    it waited for the device, `batch_size` the requests (owners) the pass served."""

    features: list[torch.Tensor]
    network_ms: float
    wait_ms: float
    batch_size: int


@dataclass(frozen=True)
class PassSlot:
    """Where one cloud's features will be: its pass, its place in it, its share of the pass's voxels."""

    future: Future[PassResult]
    index: int
    share: float

    def features(self) -> torch.Tensor:
        """The cloud's features, waiting for its pass."""
        return self.future.result().features[self.index]


class FeaturePasses(Protocol):
    # Whether passes run beside the caller (another thread): only then is a speculative pass
    # worth submitting, as it can fill time the device would otherwise idle.
    runs_aside: bool

    def submit(self, network: NetworkFn, clouds: Sequence[Any], owner: object = None, speculative: bool = False) -> Future[PassResult]:
        """The features of `clouds` by `network`, as a future; `owner` names the request. A
        `speculative` pass runs after every other waiting one; cancelling its future before it
        starts skips it."""
        ...


class InlinePasses:
    """Runs every pass at once in the calling thread."""

    runs_aside = False

    def submit(self, network: NetworkFn, clouds: Sequence[Any], owner: object = None, speculative: bool = False) -> Future[PassResult]:
        future: Future[PassResult] = Future()
        start = time.perf_counter()
        try:
            feats = network(clouds) if clouds else []
        except BaseException as exc:  # noqa: BLE001 - handed to the caller through the future
            future.set_exception(exc)
            return future
        future.set_result(PassResult(feats, (time.perf_counter() - start) * 1e3, 0.0, 1))
        return future


@dataclass(eq=False)  # removed from the deque by identity (its clouds hold arrays)
class _Submission:
    network: NetworkFn
    clouds: Sequence[Any]
    owner: object
    future: Future[PassResult]
    speculative: bool = False
    enqueued_at: float = field(default_factory=time.perf_counter)

    @property
    def points(self) -> int:
        return sum(len(c.coords) for c in self.clouds)


class DeviceQueue:
    """The one thread that runs scene-network passes (module doc).

    Args:
        max_points: a merged pass holds at most this many points (a bigger submission goes alone).
        max_batch: a merged pass serves at most this many requests.
        batch_wait_ms: after the first submission, how long the thread waits for others to join it
            (0: it takes only what is waiting).
        torch_threads: the thread's torch intra-op threads (None: the process's). With searches
            running beside the passes, 1: two OpenMP teams on two cores spin against each other.
        initializer: run once in the thread before any pass (e.g. to lower its priority).
        on_pass: called after each pass with (requests served, pass wall ms, submissions waiting).
    """

    runs_aside = True

    def __init__(
        self,
        max_points: int = EstimatorConfig.model_fields["network_pass_points"].default,
        max_batch: int = 4,
        batch_wait_ms: float = 0.0,
        torch_threads: int | None = 1,
        initializer: Callable[[], None] | None = None,
        on_pass: Callable[[int, float, int], None] | None = None,
        name: str = "pose-device",
    ) -> None:
        self.max_points, self.max_batch, self.batch_wait_ms = max_points, max_batch, batch_wait_ms
        self._initializer, self._on_pass, self._torch_threads = initializer, on_pass, torch_threads
        self._pending: deque[_Submission] = deque()
        self._cond = threading.Condition()
        self._closed: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._started = False
        self._name = name

    def __len__(self) -> int:
        """Submissions waiting for the device."""
        return len(self._pending)

    def submit(self, network: NetworkFn, clouds: Sequence[Any], owner: object = None, speculative: bool = False) -> Future[PassResult]:
        future: Future[PassResult] = Future()
        if not clouds:
            future.set_result(PassResult([], 0.0, 0.0, 0))
            return future
        with self._cond:
            if self._closed is not None:
                future.set_exception(self._closed)
                return future
            if not self._started:
                self._started = True
                self._thread.start()
            self._pending.append(_Submission(network, clouds, owner, future, speculative))
            self._cond.notify()
        return future

    def close(self, error: BaseException | None = None) -> None:
        """Refuse new submissions and fail the waiting ones with `error` (default RuntimeError);
        a pass already running finishes. Idempotent."""
        error = error or RuntimeError("the device queue is closed")
        with self._cond:
            if self._closed is None:
                self._closed = error
            waiting = list(self._pending)
            self._pending.clear()
            self._cond.notify_all()
        for sub in waiting:
            if not sub.future.done():
                sub.future.set_exception(error)

    def _take(self) -> list[_Submission] | None:
        """The next pass's submissions (None once closed): the oldest (speculative ones only when
        nothing else waits), then others of the same network and other owners, within the pass's
        bounds."""
        with self._cond:
            while not self._pending and self._closed is None:
                self._cond.wait()
            if self._closed is not None:
                return None
            # Cancelled before they ran (unneeded speculative passes): dropped, not counted as waiting.
            self._pending = deque(sub for sub in self._pending if not sub.future.cancelled())
            if not self._pending:
                return []
            if self.batch_wait_ms > 0 and len(self._pending) == 1:
                self._cond.wait(self.batch_wait_ms / 1e3)
            first = next((sub for sub in self._pending if not sub.speculative), self._pending[0])
            self._pending.remove(first)
            taken, owners, points = [first], {id(first.owner)}, first.points
            for sub in list(self._pending):
                if len(owners) >= self.max_batch:
                    break
                if (
                    sub.network != first.network
                    or sub.speculative != first.speculative
                    or id(sub.owner) in owners
                    or points + sub.points > self.max_points
                ):
                    continue
                self._pending.remove(sub)
                taken.append(sub)
                owners.add(id(sub.owner))
                points += sub.points
            return taken

    def _run(self) -> None:
        if self._torch_threads is not None:
            torch.get_num_threads()  # torch sets a thread's count at its first use: before ours
            torch.set_num_threads(self._torch_threads)
        if self._initializer is not None:
            self._initializer()
        while (taken := self._take()) is not None:
            live = [sub for sub in taken if sub.future.set_running_or_notify_cancel()]
            if not live:
                continue
            start = time.perf_counter()
            clouds = [c for sub in live for c in sub.clouds]
            try:
                feats = live[0].network(clouds)
                if len(feats) != len(clouds):
                    raise RuntimeError(f"the network returned {len(feats)} feature sets for {len(clouds)} clouds")
            except BaseException as exc:  # noqa: BLE001 - each request fails, never the thread
                for sub in live:
                    sub.future.set_exception(exc)
                continue
            pass_ms = (time.perf_counter() - start) * 1e3
            points = sum(sub.points for sub in live) or 1
            offset = 0
            for sub in live:
                n = len(sub.clouds)
                sub.future.set_result(
                    PassResult(feats[offset : offset + n], pass_ms * sub.points / points, (start - sub.enqueued_at) * 1e3, len(live))
                )
                offset += n
            if self._on_pass is not None:
                self._on_pass(len(live), pass_ms, len(self._pending))


class SearchThreads:
    """An estimator's passes (at first `InlinePasses`) and its pool of `threads` search threads
    (started at the first `map` that uses them; one thread: always the caller's)."""

    def __init__(self, threads: int) -> None:
        self.count = threads
        self.passes: FeaturePasses = InlinePasses()
        self._initializer: Callable[[], None] | None = None
        self._pool: ThreadPoolExecutor | None = None
        self._lock = threading.Lock()
        self._solving = 0  # requests being solved (`solving`)

    def use(self, passes: FeaturePasses, initializer: Callable[[], None] | None = None) -> None:
        """Send the passes to `passes` from now on (the engine's device thread) and start the
        search threads with `initializer` (e.g. a lower priority)."""
        with self._lock:
            self.passes, self._initializer = passes, initializer
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=False)

    @property
    def alone(self) -> bool:
        """Whether at most one request is being solved now."""
        return self._solving <= 1

    @contextlib.contextmanager
    def solving(self) -> Iterator[None]:
        """Count one request's solve while it runs (`map` looks at how many there are)."""
        with self._lock:
            self._solving += 1
        try:
            yield
        finally:
            with self._lock:
                self._solving -= 1

    def map(self, fn: Callable[[Any], T], items: Sequence[Any], serial: bool = False, after: Sequence[Future[Any]] = ()) -> list[T]:
        """`fn` of each item, results in order: in the search threads while one request is being
        solved (and not `serial`), else in the caller's thread. Alone, a request's searches take
        both cores; beside another request, or beside its own speculative passes, each keeps to
        one thread, as more busy threads than cores only add GIL contention (docs/benchmarks.md,
        "Where a request's time goes"). With `after` (the passes the items wait for), one thread
        starts at once and the others only once those are done: while the device thread runs a
        pass it takes a core of its own. The first error is raised once every call has ended
        (none is left running behind the caller's back)."""
        if serial or self.count <= 1 or len(items) <= 1 or not self.alone:
            return [fn(item) for item in items]
        with self._lock:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(self.count, "pose-search", self._initializer)
            pool = self._pool
        results: list[Any] = [None] * len(items)
        errors: list[BaseException | None] = [None] * len(items)
        taken = iter(range(len(items)))
        take = threading.Lock()

        def worker(first: bool) -> None:
            if not first and after:
                futures_wait(after)
            while True:
                with take:
                    i = next(taken, None)
                if i is None:
                    return
                try:
                    results[i] = fn(items[i])
                except BaseException as exc:  # noqa: BLE001 - raised in the caller once all have ended
                    errors[i] = exc

        workers = [pool.submit(worker, k == 0) for k in range(min(self.count, len(items)))]
        for w in workers:
            w.result()
        if error := next((e for e in errors if e is not None), None):
            raise error
        return results


def split_passes(items: list[int], sizes: list[int], parts: int) -> list[list[int]]:
    """`items` in order, in at most `parts` consecutive groups of about equal total `sizes`."""
    total, acc = sum(sizes), 0.0
    groups: list[list[int]] = []
    for item, size in zip(items, sizes):
        if not groups or (acc >= total * len(groups) / parts and len(groups) < parts):
            groups.append([])
        groups[-1].append(item)
        acc += size
    return groups
