"""The device thread (`fcgf6d.passes.DeviceQueue`): order, batching across requests, failures, shutdown."""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from fcgf6d.passes import DeviceQueue, InlinePasses

pytestmark = pytest.mark.unit


@dataclass
class Cloud:
    coords: np.ndarray  # (C, 3) int32, as every cloud the estimator sends


def cloud(n: int, value: int) -> Cloud:
    return Cloud(np.full((n, 3), value, np.int32))


class Network:
    """Features = the coordinates as floats; records each pass's clouds and thread count, and
    holds its first pass until `release` (so that others queue up behind it)."""

    def __init__(self, hold_first: bool = False) -> None:
        self.passes: list[list[int]] = []
        self.threads: list[int] = []
        self.release = threading.Event()
        self.started = threading.Event()
        if not hold_first:
            self.release.set()

    def __call__(self, clouds) -> list[torch.Tensor]:
        self.started.set()
        self.release.wait(10)
        self.passes.append([int(c.coords[0, 0]) for c in clouds])
        self.threads.append(torch.get_num_threads())
        return [torch.from_numpy(c.coords.astype(np.float32)) for c in clouds]


def test_waiting_passes_of_different_requests_go_through_together_and_each_gets_its_own_features() -> None:
    network = Network(hold_first=True)
    queue = DeviceQueue(max_batch=3)
    a, b, c = object(), object(), object()
    first = queue.submit(network, [cloud(5, 1)], owner=a)
    assert network.started.wait(10)
    # While the device is busy: two passes of request a, one each of b and c.
    a2, a3 = queue.submit(network, [cloud(4, 2)], owner=a), queue.submit(network, [cloud(3, 3)], owner=a)
    b1, c1 = queue.submit(network, [cloud(2, 4), cloud(6, 5)], owner=b), queue.submit(network, [cloud(1, 6)], owner=c)
    network.release.set()
    results = [f.result(10) for f in (first, a2, a3, b1, c1)]
    # One pass per request at most: a2 with b and c (max_batch 3), then a3 alone, in order.
    assert network.passes == [[1], [2, 4, 5, 6], [3]]
    assert [r.batch_size for r in results] == [1, 3, 1, 3, 3]
    for r, values in zip(results, ([1], [2], [3], [4, 5], [6])):
        assert [int(f[0, 0]) for f in r.features] == values
    shared = results[1].network_ms + results[3].network_ms + results[4].network_ms
    assert results[3].network_ms > results[4].network_ms > 0  # shared by voxel count: 8 against 1
    assert shared == pytest.approx(results[1].network_ms * 13 / 4)
    assert results[2].wait_ms > 0.0
    queue.close()


def test_a_speculative_pass_waits_behind_every_other_and_a_cancelled_one_never_runs() -> None:
    network = Network(hold_first=True)
    queue = DeviceQueue(max_batch=4)
    first = queue.submit(network, [cloud(2, 1)], owner="a")
    assert network.started.wait(10)
    ahead = queue.submit(network, [cloud(2, 2)], owner="a", speculative=True)
    withdrawn = queue.submit(network, [cloud(2, 3)], owner="c", speculative=True)
    later = queue.submit(network, [cloud(2, 4)], owner="b")
    assert len(queue) == 3 and withdrawn.cancel()
    network.release.set()
    for future in (first, ahead, later):
        future.result(10)
    # b's pass, submitted last, goes first and alone (a speculative pass joins no other kind);
    # the withdrawn one never reaches the network.
    assert network.passes == [[1], [4], [2]]
    assert withdrawn.cancelled() and len(queue) == 0
    assert queue.runs_aside and not InlinePasses.runs_aside
    queue.close()


def test_search_threads_wait_for_the_passes_before_a_second_one_joins() -> None:
    """With `after`, one search thread works while those passes run (the device thread has the
    other core); the second joins once they are done; results come back in order."""
    import time
    from concurrent.futures import Future

    from fcgf6d.passes import SearchThreads

    threads = SearchThreads(2)
    running_pass: Future = Future()
    seen: list[tuple[int, int, bool]] = []

    def search(i: int) -> int:
        seen.append((i, threading.get_ident(), running_pass.done()))
        if i == 1:
            running_pass.set_result(None)  # the pass is back while the first thread searches
        time.sleep(0.05)
        return 10 * i

    with threads.solving():
        assert threads.map(search, list(range(8)), after=[running_pass]) == [10 * i for i in range(8)]
    first_thread = {ident for i, ident, done in seen if i == 0}
    assert {ident for _, ident, done in seen if not done} == first_thread  # alone until the pass was back
    assert len({ident for _, ident, _ in seen}) == 2  # then both threads searched


def test_a_failed_pass_fails_only_its_requests_and_the_thread_goes_on() -> None:
    queue = DeviceQueue()
    good = Network()

    def broken(clouds):
        raise RuntimeError("out of memory")

    failed = queue.submit(broken, [cloud(3, 1)], owner="a")
    with pytest.raises(RuntimeError, match="out of memory"):
        failed.result(10)
    assert [int(f[0, 0]) for f in queue.submit(good, [cloud(3, 7)], owner="b").result(10).features] == [7]
    queue.close()


def test_close_fails_the_waiting_passes_with_its_error_and_refuses_new_ones() -> None:
    network = Network(hold_first=True)
    queue = DeviceQueue()
    running = queue.submit(network, [cloud(2, 1)], owner="a")
    assert network.started.wait(10)
    waiting = queue.submit(network, [cloud(2, 2)], owner="b")
    queue.close(ConnectionAbortedError("shutting down"))
    network.release.set()
    assert running.result(10).features[0].shape == (2, 3)  # the pass already running finishes
    with pytest.raises(ConnectionAbortedError):
        waiting.result(10)
    with pytest.raises(ConnectionAbortedError):
        queue.submit(network, [cloud(2, 3)]).result(10)


def test_the_device_thread_sets_its_own_torch_threads_and_an_empty_submission_needs_no_pass() -> None:
    network = Network()
    queue = DeviceQueue(torch_threads=1)
    assert queue.submit(network, []).result(10).features == [] and network.passes == []
    queue.submit(network, [cloud(2, 1)]).result(10)
    assert network.threads == [1]
    queue.close()
    inline = InlinePasses().submit(network, [cloud(2, 9)]).result(0)
    assert [int(f[0, 0]) for f in inline.features] == [9] and inline.batch_size == 1


def test_the_package_face_names_the_public_api_and_loads_it_lazily() -> None:
    import subprocess
    import sys

    import fcgf6d

    for name in fcgf6d.__all__:
        assert getattr(fcgf6d, name).__name__ == name
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        fcgf6d.nothing  # noqa: B018
    # Importing the package (or a light module) does not load torch.
    code = "import sys, fcgf6d, fcgf6d.geometry; print('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "False"


def test_the_package_face_lists_every_lazy_name() -> None:
    import fcgf6d

    assert sorted(fcgf6d.__all__) == sorted(fcgf6d._EXPORTS)
