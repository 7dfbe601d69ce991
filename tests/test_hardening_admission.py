"""Issue 33 row 3 on a real server: requests are admitted by what the cost model predicts they
will take (time and memory), and running requests never reserve more than the memory budget."""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator

import httpx
import numpy as np
import pytest
import torch

from test_hardening import _error, _heavy_parts, _heavy_settings, _normal, hardened_server

pytestmark = pytest.mark.server

BOXES = [{"object_id": 1, "bbox": [10 + i, 10, 60, 60]} for i in range(64)]


def _two_workers() -> dict:
    """`_heavy_settings` with two solve workers: the first request's solve holds one while it
    waits for the held device thread, the second is decoded (and refused) in the other."""
    return {**_heavy_settings(), "solve_workers": 2}


@contextlib.contextmanager
def device_held(server) -> Iterator[None]:
    """Keep the server's device thread busy until the block ends: a request admitted meanwhile
    stays running (its network pass waits), however fast the tiny model would answer it."""
    release, running = threading.Event(), threading.Event()

    def hold(clouds) -> list[torch.Tensor]:
        running.set()
        release.wait(60)
        return [torch.zeros((1, 1))]

    class Cloud:
        coords = np.zeros((1, 3), np.int32)

    held = server.engine.device.submit(hold, [Cloud()], owner="test")
    assert running.wait(30)
    try:
        yield
    finally:
        release.set()
        held.result(30)


def test_a_request_predicted_past_the_timeout_is_refused_up_front(model_store_root, rendered_frames):
    frame = rendered_frames[0]
    # 64 boxes: 64 crops x 0.121 s + 0.077 Mpx x 3.73 s = 8 s predicted, over 0.75 x 4 s.
    with hardened_server(model_store=model_store_root, request_timeout_s=4.0, max_request_cost=10**12) as (server, _):
        start = time.perf_counter()
        response = httpx.post(f"{server.url}/estimate", files=frame.parts(objects=[1], detections=BOXES), timeout=30)
        _error(response, 422, "over_budget")
        message = response.json()["error"]["message"]
        assert "3 s" in message and "64 detections" in message and "fewer detections" in message, message
        assert time.perf_counter() - start < 1.0  # refused from the image header, before any heavy work
        assert server.engine._admitted == 0
        _normal(server, frame)  # one box: predicted 0.4 s


def test_a_request_predicted_past_the_memory_budget_is_refused(model_store_root, rendered_frames):
    frame = rendered_frames[0]
    # 64 crops: 0.077 Mpx x 319 + 64 x 6.3 + 64 x 1.67 = 535 MiB predicted, over a 300 MiB budget.
    with hardened_server(model_store=model_store_root, memory_budget_mb=300, max_request_cost=10**12) as (server, _):
        response = httpx.post(f"{server.url}/estimate", files=frame.parts(objects=[1], detections=BOXES), timeout=30)
        _error(response, 422, "over_budget")
        assert "300 MiB" in response.json()["error"]["message"], response.text
        _normal(server, frame)


def test_running_requests_never_reserve_more_than_the_memory_budget(model_store_root, rendered_frames):
    frame = rendered_frames[0]
    heavy = _heavy_parts(frame)  # every object, 10 instances: 8 crops -> 24.5 + 8 x 7.97 = 88 MiB predicted
    answers: list[httpx.Response] = []
    with hardened_server(model_store=model_store_root, memory_budget_mb=150, queue_size=4, **_two_workers()) as (server, _):
        first = threading.Thread(target=lambda: answers.append(httpx.post(f"{server.url}/estimate", files=heavy, timeout=120)))
        with device_held(server):
            first.start()
            server.wait_for(lambda: server.engine._reserved_mb > 0, 30, "the first request to reserve its memory")
            reserved = server.engine._reserved_mb
            assert 50 < reserved <= 150, reserved
            second = httpx.post(f"{server.url}/estimate", files=heavy, timeout=120)
            _error(second, 503, "overloaded")
            assert "memory budget" in second.json()["error"]["message"] and int(second.headers["retry-after"]) > 0
        first.join(timeout=120)
        assert answers and answers[0].status_code == 200, answers
        assert server.engine._reserved_mb == 0
        metrics = server.metrics()
        assert metrics[("pose_rejected_requests_total", (("reason", "budget"),))] == 1
        assert metrics[("pose_reserved_memory_mebibytes", ())] == 0
        _normal(server, frame)


def test_running_requests_never_reserve_more_work_than_they_can_finish_in_time(model_store_root, rendered_frames):
    frame = rendered_frames[0]
    heavy = _heavy_parts(frame)  # 8 crops: 0.077 Mpx x 3.73 + 8 x 0.121 = 1.26 s predicted
    answers: list[httpx.Response] = []
    # 0.75 x 2.4 s = 1.8 s: one heavy request fits, two do not.
    with hardened_server(model_store=model_store_root, request_timeout_s=2.4, queue_size=4, **_two_workers()) as (server, _):
        first = threading.Thread(target=lambda: answers.append(httpx.post(f"{server.url}/estimate", files=heavy, timeout=120)))
        with device_held(server):
            first.start()
            server.wait_for(lambda: server.engine._reserved_s > 0, 30, "the first request to reserve its time")
            second = httpx.post(f"{server.url}/estimate", files=heavy, timeout=120)
            _error(second, 503, "overloaded")
            assert "would not finish in time" in second.json()["error"]["message"], second.text
        first.join(timeout=120)
        assert answers and answers[0].status_code in (200, 503), answers  # the first ran (it may run past 2.4 s)
        assert server.engine._reserved_s == 0 and server.engine._reserved_mb == 0
