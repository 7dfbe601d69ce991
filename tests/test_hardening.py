"""Issue 21 over real sockets: each hostile trigger against a real uvicorn server run with the
service's own uvicorn options (`service.server.uvicorn_config`), while a normal client keeps
getting 200s, and the service is unchanged afterwards."""

from __future__ import annotations

import contextlib
import json
import socket
import statistics
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import httpx
import numpy as np
import pytest

from conftest import TEST_ESTIMATOR_SEED, TEST_SETTINGS, LiveServer, torch_thread_count, torch_threads

pytestmark = pytest.mark.server

TOKEN = "hardening-test-token"
ADMIN = {"Authorization": f"Bearer {TOKEN}"}
LMO_IDS = (1, 5, 6, 8, 9, 10, 11, 12)
# Short limits so that each trigger test runs in seconds.
HARDENED = dict(
    header_timeout_s=1.0,
    keep_alive_s=1.0,
    body_chunk_timeout_s=1.0,
    upload_timeout_s=10.0,
    queue_size=4,
    max_uploads=32,
    max_connections=200,
    admin_token=TOKEN,
    warmup=False,
    reload_poll_s=0,
)


@contextlib.contextmanager
def hardened_server(**settings: Any) -> Iterator[tuple[LiveServer, Any]]:
    """(LiveServer, uvicorn.Server) of the app under `uvicorn_config`, on a free port."""
    import uvicorn

    from fcgf6d.estimator import EstimatorConfig
    from service.app import create_app
    from service.server import uvicorn_config
    from service.settings import Settings

    kwargs = {**TEST_SETTINGS, **HARDENED, **settings}
    kwargs.setdefault("estimator", EstimatorConfig(ransac_iterations=200, seed=TEST_ESTIMATOR_SEED))
    app_settings = Settings(**kwargs)
    app = create_app(app_settings)
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn_config(app, app_settings))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True, name=f"uvicorn-{port}")
    live = LiveServer(url=f"http://127.0.0.1:{port}", app=app)
    with torch_threads(torch_thread_count()):
        thread.start()
        try:
            live.wait_for(lambda: server.started, 30, "uvicorn to start")
            live.wait_for(live.is_ready, 60, "/readyz to turn 200")
            yield live, server
        finally:
            server.should_exit = True
            thread.join(timeout=30)
            sock.close()


def _heavy_settings() -> dict[str, Any]:
    """One solve worker and many RANSAC iterations: a request for every object takes seconds."""
    from fcgf6d.estimator import EstimatorConfig

    estimator = EstimatorConfig(ransac_iterations=200_000, hypotheses=64, matching_top_k=64, icp_iterations=100, seed=TEST_ESTIMATOR_SEED)
    return dict(solve_workers=1, estimator=estimator)


def _heavy_parts(frame) -> dict[str, Any]:
    """Every object, 10 instances each, refined: seconds under `_heavy_settings` (the default budget allows it)."""
    return frame.parts(max_instances=10, refine="true")


@pytest.fixture(scope="module")
def hardened(model_store_root) -> Iterator[LiveServer]:
    with hardened_server(model_store=model_store_root, max_request_cost=76_800 * 40) as (live, _):
        yield live


def _port(server: LiveServer) -> int:
    return int(server.url.rsplit(":", 1)[1])


def _error(response: httpx.Response, status: int, code: str) -> None:
    assert response.status_code == status, (response.status_code, response.text[:300])
    assert response.headers["content-type"].startswith("application/json"), response.headers
    assert response.json()["error"]["code"] == code, response.json()


def _normal(server: LiveServer, frame) -> float:
    """Seconds for one normal request (asserting its 200)."""
    start = time.perf_counter()
    response = httpx.post(f"{server.url}/estimate", files=frame.parts(objects=[1]), timeout=60)
    assert response.status_code == 200, response.text[:300]
    return time.perf_counter() - start


def _unloaded(server: LiveServer, frame) -> float:
    _normal(server, frame)  # first call pays connection and allocator warm-up
    return statistics.median(_normal(server, frame) for _ in range(3))


def _within_twice(server: LiveServer, frame, unloaded_s: float, count: int = 3) -> None:
    """Normal requests answer 200 within twice their unloaded latency (plus 0.25 s for a shared
    2-core machine's scheduling noise)."""
    took = [_normal(server, frame) for _ in range(count)]
    assert statistics.median(took) <= 2 * unloaded_s + 0.25, (took, unloaded_s)


@contextlib.contextmanager
def _running(target: Callable[[threading.Event], None], threads: int) -> Iterator[None]:
    """Run `target(stop)` in `threads` threads until the block ends (bounded by the join)."""
    stop = threading.Event()
    workers = [threading.Thread(target=target, args=(stop,), daemon=True) for _ in range(threads)]
    for worker in workers:
        worker.start()
    try:
        yield
    finally:
        stop.set()
        for worker in workers:
            worker.join(timeout=30)


def _unchanged(server: LiveServer, frame) -> None:
    model = httpx.get(f"{server.url}/v1/model").json()
    assert (model["name"], model["version"]) == ("lmo", "1")
    assert server.engine._admitted == 0 and server.engine._uploading == 0
    _normal(server, frame)


# ----------------------------------------------------------------------- row 1: CPU


def test_huge_object_list_is_refused_at_once_while_others_are_served(hardened, rendered_frames):
    frame = rendered_frames[0]
    unloaded = _unloaded(hardened, frame)
    huge = json.dumps(list(range(1000, 101_000))).encode()  # the 1.2 MiB trigger
    many = json.dumps(list(range(1000, 2024))).encode()  # 1,024 distinct ids: fits the part limit
    answers: list[tuple[int, str, float]] = []

    def attack(stop: threading.Event) -> None:
        with httpx.Client(timeout=30) as client:
            while not stop.is_set():
                for text in (huge, many):
                    parts = {**frame.parts(), "objects": (None, text, "application/json")}
                    start = time.perf_counter()
                    response = client.post(f"{hardened.url}/estimate", files=parts)
                    answers.append((response.status_code, response.json()["error"]["code"], time.perf_counter() - start))

    with _running(attack, threads=2):
        hardened.wait_for(lambda: len(answers) >= 4, 30, "attack requests")
        _within_twice(hardened, frame, unloaded)
    assert {(status, code) for status, code, _ in answers} == {(413, "part_too_large"), (400, "invalid_objects")}
    assert max(took for _, _, took in answers) < 1.0, answers
    _unchanged(hardened, frame)


def test_cost_budget_refuses_before_heavy_work(hardened, rendered_frames):
    frame = rendered_frames[0]
    detections = [{"object_id": 1, "bbox": [10, 10, 100, 100]}] * 20
    start = time.perf_counter()
    response = httpx.post(f"{hardened.url}/estimate", files=frame.parts(objects=[1], detections=detections, max_instances=2), timeout=30)
    _error(response, 422, "over_budget")  # 76,800 px x 21 searches x 2 instances > 76,800 x 40
    assert time.perf_counter() - start < 1.0
    response = httpx.post(f"{hardened.url}/estimate", files=frame.parts(detections=detections * 4), timeout=30)
    _error(response, 400, "invalid_detections")  # more than max_detections (64)


def _pool_wait_s(server: LiveServer) -> float:
    """Seconds until the engine's CPU pool (one solve worker here) runs a new task."""
    start = time.perf_counter()
    server.engine.cpu_pool.submit(lambda: None).result(timeout=120)
    return time.perf_counter() - start


def _behind_a_busy_worker(server: LiveServer, give_up: Callable[[], None]) -> float:
    """Occupy the only CPU worker, let `give_up` send a heavy request that is given up while it
    waits (timeout or client gone), free the worker; returns how long the worker then stays busy."""
    release = threading.Event()
    server.engine.cpu_pool.submit(release.wait, 60)
    give_up()
    release.set()
    busy_s = _pool_wait_s(server)
    server.wait_for(lambda: server.engine._admitted == 0, 30, "the given-up request to leave")
    return busy_s


def test_timed_out_and_abandoned_requests_stop_their_work(model_store_root, rendered_frames):
    """A request that ran past its deadline, or whose client left, does no more work: its
    remaining stages are skipped (the solve itself stops between objects:
    test_hardening_units.test_solve_stops_when_asked), so no orphan thread burns a core."""
    frame = rendered_frames[0]
    heavy = _heavy_parts(frame)
    with hardened_server(model_store=model_store_root, request_timeout_s=60, **_heavy_settings()) as (server, _):
        start = time.perf_counter()
        assert httpx.post(f"{server.url}/estimate", files=heavy, timeout=120).status_code == 200
        heavy_s = time.perf_counter() - start
        assert heavy_s > 0.5, heavy_s  # else the test could not tell

        def leave() -> None:
            with pytest.raises(httpx.TimeoutException):
                httpx.post(f"{server.url}/estimate", files=heavy, timeout=0.5)

        assert _behind_a_busy_worker(server, leave) < heavy_s / 3, "the abandoned request still ran"
        _unchanged(server, frame)
    with hardened_server(model_store=model_store_root, request_timeout_s=0.5, **_heavy_settings()) as (server, _):

        def time_out() -> None:
            _error(httpx.post(f"{server.url}/estimate", files=heavy, timeout=30), 503, "request_timeout")

        assert _behind_a_busy_worker(server, time_out) < heavy_s / 3, "the timed-out request still ran"


# ------------------------------------------------------------- rows 2 and 4: sockets


def _open(server: LiveServer) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", _port(server)), timeout=10)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return sock


def _closed_by_server(sock: socket.socket, within_s: float) -> bool:
    """Whether the server closes `sock` within `within_s` (reads until EOF or the time is up)."""
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        sock.settimeout(max(0.01, deadline - time.monotonic()))
        try:
            if sock.recv(65536) == b"":
                return True
        except TimeoutError:
            return False
        except OSError:  # reset
            return True
    return False


def _read_until_closed(sock, timeout_s: float = 10.0) -> bytes:
    """Everything the server sends until it closes the connection (it answers with `Connection: close`)."""
    sock.settimeout(timeout_s)
    chunks = []
    while chunk := sock.recv(65536):
        chunks.append(chunk)
    return b"".join(chunks)


def test_slow_uploaders_cost_a_socket_not_a_worker(hardened, rendered_frames):
    frame = rendered_frames[0]
    unloaded = _unloaded(hardened, frame)
    request = httpx.Request("POST", f"{hardened.url}/estimate", files=frame.parts())
    body = request.read()
    head = (
        f"POST /estimate HTTP/1.1\r\nHost: x\r\nContent-Type: {request.headers['content-type']}\r\nContent-Length: {len(body)}\r\n\r\n"
    ).encode()
    slow = [_open(hardened) for _ in range(16)]  # 4 x queue_size slow uploaders
    try:
        for sock in slow:
            sock.sendall(head)

        def trickle(stop: threading.Event) -> None:  # ~6 KB/s each
            sent = 0
            while not stop.is_set() and sent < len(body) - 600:
                for sock in slow:
                    sock.sendall(body[sent : sent + 600])
                sent += 600
                time.sleep(0.1)

        with _running(trickle, threads=1):
            hardened.wait_for(lambda: hardened.engine._uploading == 16, 10, "16 uploads in progress")
            _within_twice(hardened, frame, unloaded)
            assert hardened.engine._uploading == 16 and hardened.engine._admitted == 0
        # A body that stops arriving is answered 408 after body_chunk_timeout_s (1 s here).
        answer = _read_until_closed(slow[0])  # headers and body may come in separate segments
        assert answer.startswith(b"HTTP/1.1 408") and b'"body_timeout"' in answer, answer[:300]
    finally:
        for sock in slow:
            sock.close()
    hardened.wait_for(lambda: hardened.engine._uploading == 0, 10, "uploads to end")
    _unchanged(hardened, frame)


def test_idle_and_slow_header_connections_are_dropped(hardened, rendered_frames):
    frame = rendered_frames[0]
    idle = [_open(hardened) for _ in range(60)]
    slow_header = _open(hardened)
    try:
        slow_header.sendall(b"GET /healthz HTTP/1.1\r\n")

        def drip(stop: threading.Event) -> None:  # one header byte every 0.2 s, never the end
            while not stop.is_set():
                with contextlib.suppress(OSError):
                    slow_header.sendall(b"X")
                time.sleep(0.2)

        with _running(drip, threads=1):
            _normal(hardened, frame)  # served beside them
            assert _closed_by_server(slow_header, 3.0), "a slow-header connection was kept"
        assert all(_closed_by_server(sock, 3.0) for sock in idle), "an idle connection was kept"
        # A keep-alive connection that goes idle after an answer is dropped after keep_alive_s.
        kept = _open(hardened)
        kept.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        assert kept.recv(65536).startswith(b"HTTP/1.1 200")
        assert _closed_by_server(kept, 3.0)
        kept.close()
        # Oversized headers are refused (h11's limit), not buffered.
        big = _open(hardened)
        with contextlib.suppress(OSError):  # more than asyncio reads at once (256 KiB): h11 sees it incomplete
            big.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: " + b"a" * 300_000 + b"\r\n\r\n")
        answer = big.recv(65536)
        assert answer.startswith(b"HTTP/1.1 4") or answer == b"", answer[:100]
        big.close()
    finally:
        for sock in [*idle, slow_header]:
            sock.close()
    _unchanged(hardened, frame)


# ----------------------------------------------------------------------- row 3: memory


def test_big_single_colour_frame_is_refused_from_its_header(hardened, rendered_frames):
    import cv2

    frame = rendered_frames[0]
    rgb = cv2.imencode(".png", np.full((4096, 4096, 3), 7, np.uint8))[1].tobytes()
    depth = cv2.imencode(".png", np.full((4096, 4096), 700, np.uint16))[1].tobytes()
    parts = {**frame.parts(), "rgb": ("rgb.png", rgb, "image/png"), "depth": ("d.png", depth, "image/png")}
    start = time.perf_counter()
    _error(httpx.post(f"{hardened.url}/estimate", files=parts, timeout=30), 400, "invalid_rgb")
    assert time.perf_counter() - start < 1.0
    assert hardened.app.state.settings.max_image_pixels == 1920 * 1200  # the default


# ---------------------------------------------------------------- row 5: 4xx, never 500

HOSTILE_PARTS = [
    ({"intrinsics": "[" * 100_000 + "]" * 100_000}, 413, "part_too_large"),
    ({"intrinsics": "[" * 2000 + "]" * 2000}, 400, "invalid_intrinsics"),
    ({"intrinsics": '{"fx": 0.001, "fy": 0.001, "cx": 160, "cy": 120}'}, 400, "invalid_intrinsics"),
    ({"intrinsics": '{"fx": 1' + "0" * 400 + ', "fy": 500, "cx": 160, "cy": 120}'}, 400, "invalid_intrinsics"),
    ({"objects": '["²"]'}, 400, "unknown_object"),
    ({"objects": "[1" + "0" * 4999 + "]"}, 400, "invalid_objects"),
    ({"objects": "[" + "9" * 4000 + "]"}, 400, "invalid_objects"),
    ({"objects": '["' + "9" * 5000 + '"]'}, 400, "invalid_objects"),
    ({"detections": '[{"object_id": "²", "bbox": [1, 2, 3, 4]}]'}, 400, "unknown_object"),
    ({"detections": '[{"object_id": 1, "bbox": [1, 2, 3, 1' + "0" * 400 + "]}]"}, 400, "invalid_detections"),
    ({"max_instances": "9" * 5000}, 413, "part_too_large"),
    ({"max_instances": "²"}, 422, "invalid_part_type"),
    ({"depth_scale": "1e999"}, 400, "invalid_depth_scale"),
    # Issue 33 row 7: int() and float() read other scripts' digits and underscores.
    ({"max_instances": "\u0665"}, 422, "invalid_part_type"),  # Arabic-Indic five
    ({"max_instances": "\uff12"}, 422, "invalid_part_type"),  # fullwidth two
    ({"max_instances": "1_0"}, 422, "invalid_part_type"),
    ({"depth_scale": "1_0"}, 422, "invalid_part_type"),
    ({"min_confidence": "0.\u0665"}, 422, "invalid_part_type"),
    ({"min_confidence": "nan"}, 422, "invalid_part_type"),
    ({"depth_scale": "infinity"}, 400, "invalid_depth_scale"),
]


@pytest.mark.parametrize("replace, status, code", HOSTILE_PARTS, ids=lambda v: str(v)[:40])
def test_hostile_parts_get_a_json_4xx(hardened, rendered_frames, replace, status, code):
    frame = rendered_frames[0]
    parts = {**frame.parts(), **{k: (None, v.encode(), "text/plain") for k, v in replace.items()}}
    _error(httpx.post(f"{hardened.url}/estimate", files=parts, timeout=30), status, code)


@pytest.mark.parametrize("ref", ["%C2%B2", "9" * 5000, "-" + "1" * 40, "%00", "1e3"])
def test_hostile_object_refs_in_paths_get_404(hardened, ref):
    _error(httpx.get(f"{hardened.url}/v1/objects/{ref}/points", timeout=30), 404, "unknown_object")


# ------------------------------------------------------------------ row 6: shutdown


def test_requests_cut_at_the_end_of_the_grace_get_json_503(model_store_root, rendered_frames):
    frame = rendered_frames[0]
    heavy = _heavy_parts(frame)
    answers: list[httpx.Response] = []
    with hardened_server(model_store=model_store_root, shutdown_grace_s=1, **_heavy_settings()) as (server, uvicorn_server):

        def send() -> None:
            answers.append(httpx.post(f"{server.url}/estimate", files=heavy, timeout=60))

        clients = [threading.Thread(target=send) for _ in range(3)]
        for client in clients:
            client.start()
        server.wait_for(lambda: server.engine._admitted == 3, 30, "three heavy requests in flight")
        uvicorn_server.should_exit = True  # what SIGTERM does
        for client in clients:
            client.join(timeout=60)
    assert len(answers) == 3
    # One worker: the first request may finish inside the 1 s grace; what the grace cuts is answered
    # in JSON (never uvicorn's plain-text 500).
    cut = [r for r in answers if r.status_code != 200]
    assert cut, [r.status_code for r in answers]
    for response in cut:
        _error(response, 503, "shutting_down")
        assert int(response.headers["retry-after"]) > 0


# ----------------------------------------------------------------------- row 7: admin


def test_reload_needs_the_admin_token_and_refuses_cross_site(hardened):
    url = f"{hardened.url}/v1/reload"
    before = hardened.metrics()
    _error(httpx.post(url), 401, "unauthorized")
    _error(httpx.post(url, headers={"Authorization": "Bearer wrong"}), 401, "unauthorized")
    _error(httpx.post(url, headers={"Authorization": f"Basic {TOKEN}"}), 401, "unauthorized")
    _error(httpx.post(url, headers={**ADMIN, "Origin": "http://evil.example"}), 403, "cross_origin")
    _error(httpx.post(url, headers={"Origin": "http://evil.example"}), 403, "cross_origin")
    form = {**ADMIN, "Content-Type": "application/x-www-form-urlencoded"}
    _error(httpx.post(url, headers=form, content=b"a=1"), 415, "unsupported_media_type")
    reloads = lambda metrics: {k: v for k, v in metrics.items() if k[0].startswith("pose_model_reloads")}  # noqa: E731
    assert reloads(hardened.metrics()) == reloads(before)  # refused requests changed nothing
    ok = httpx.post(url, headers={**ADMIN, "Origin": hardened.url})
    assert ok.status_code == 200 and ok.json()["result"] == "unchanged", ok.text
    # The Python client sends the token when given one.
    from service.client import PoseClient, PoseServiceError

    with PoseClient(hardened.url) as client:
        assert client.reload(admin_token=TOKEN).result == "unchanged"
        with pytest.raises(PoseServiceError):
            client.reload()


def test_reload_is_off_without_a_token(live_server, model_store_root):
    with live_server(model_store=model_store_root, reload_poll_s=0, warmup=False) as server:
        _error(httpx.post(f"{server.url}/v1/reload"), 403, "admin_disabled")
        _error(httpx.post(f"{server.url}/v1/reload", headers=ADMIN), 403, "admin_disabled")


# ---------------------------------------------------------------- row 8: dangling alias


def test_alias_to_a_missing_version_keeps_the_current_model(tmp_path, publish_tiny_model, rendered_frames):
    root = tmp_path / "store"
    publish_tiny_model(root, seed=0)
    with hardened_server(model_store=root) as (server, _):
        publish_tiny_model(root, seed=1, promote=None)  # lmo@2 = latest, unpromoted
        aliases = root / "lmo" / "aliases.json"
        doc = json.loads(aliases.read_text())
        doc["aliases"]["production"], doc["counter"] = 99, doc["counter"] + 1
        aliases.write_text(json.dumps(doc))
        outcome = httpx.post(f"{server.url}/v1/reload", headers=ADMIN).json()
        assert outcome["result"] == "failure" and "99" in outcome["message"], outcome
        assert outcome["model"]["version"] == "1"
        assert httpx.get(f"{server.url}/v1/model").json()["version"] == "1"
        _normal(server, rendered_frames[0])


# ---------------------------------------------------------------- row 10: overload


def test_overload_rejects_fast_with_a_queue_aware_retry_after(hardened, rendered_frames):
    frame = rendered_frames[0]
    body = frame.parts(objects=[1, 5])
    results: list[tuple[int, float, str | None]] = []
    barrier = threading.Barrier(24)

    def client() -> None:
        with httpx.Client(timeout=60) as session:
            barrier.wait()
            for _ in range(3):
                start = time.perf_counter()
                response = session.post(f"{hardened.url}/estimate", files=body)
                results.append((response.status_code, time.perf_counter() - start, response.headers.get("retry-after")))

    threads = [threading.Thread(target=client) for _ in range(24)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=120)
    rejected = [took for status, took, _ in results if status == 503]
    accepted = [took for status, took, _ in results if status == 200]
    assert len(results) == 72 and len(rejected) + len(accepted) == 72, [r[0] for r in results]
    assert rejected and accepted
    # The 100 ms goal is measured out of process (bench/load.py: 34 ms median); here the 24 client
    # threads share the server's interpreter (and GIL) on a shared 2-core machine, so the bound is
    # relative: a rejection costs a fraction of an answer, and never seconds.
    assert statistics.median(rejected) < min(0.5, statistics.median(accepted) / 2), (sorted(rejected), sorted(accepted))
    assert max(accepted) < hardened.app.state.settings.request_timeout_s
    retry = [int(r) for status, _, r in results if status == 503]
    assert min(retry) >= 2 and max(retry) <= 60, retry
    _unchanged(hardened, frame)
