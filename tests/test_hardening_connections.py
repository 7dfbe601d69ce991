"""Issue 33 rows 1 and 8 over real sockets, against the service's own uvicorn options: held
bodies, oversized headers, HEAD probes, trailing slashes."""

from __future__ import annotations

import socket
import time

import httpx
import pytest

from test_hardening import _error, _normal, _open, _unchanged, hardened_server

pytestmark = pytest.mark.server

HELD = 250  # more than HARDENED's max_connections (200)


@pytest.fixture(scope="module")
def hardened(model_store_root):
    with hardened_server(model_store=model_store_root) as (live, _):
        yield live


def _read_answer(sock: socket.socket, within_s: float) -> bytes:
    """Everything the server sends on `sock` until it closes it or `within_s` passes."""
    deadline, data = time.monotonic() + within_s, b""
    while time.monotonic() < deadline:
        sock.settimeout(max(0.01, deadline - time.monotonic()))
        try:
            chunk = sock.recv(65536)
        except TimeoutError:
            break
        except OSError:
            break
        if not chunk:
            return data + b"<closed>"
        data += chunk
    return data


def _held(server, declared: int, sent: bytes = b"") -> socket.socket:
    sock = _open(server)
    head = f"POST /estimate HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=b\r\nContent-Length: {declared}\r\n\r\n"
    sock.sendall(head.encode() + sent)
    return sock


def test_held_bodies_are_answered_and_closed_and_probes_answer_meanwhile(hardened, rendered_frames):
    # 250 connections declare a 40 MB body (over the 32 MiB limit) and send nothing: before, each
    # waited for ever in the body drain, and past max_connections every request got uvicorn's 503.
    held = [_held(hardened, 40_000_000) for _ in range(HELD)]
    try:
        time.sleep(0.3)  # all of them are in the drain now
        for path in ("/healthz", "/readyz", "/metrics"):
            answer = httpx.get(f"{hardened.url}{path}", timeout=5)
            assert answer.status_code == 200, (path, answer.status_code, answer.text[:200])
        # Each is answered once it has been quiet for body_chunk_timeout_s (1 s), and closed; those
        # past max_connections got uvicorn's 503 at once.
        answers = [_read_answer(sock, 5.0) for sock in held]
        refused = [a for a in answers if a.startswith(b"HTTP/1.1 413")]
        assert all(a.endswith(b"<closed>") for a in answers), {a[:40] for a in answers if not a.endswith(b"<closed>")}
        assert all(a.startswith((b"HTTP/1.1 413", b"HTTP/1.1 503")) for a in answers), {a[:40] for a in answers}
        assert len(refused) >= 100 and all(b'"body_too_large"' in a for a in refused), len(refused)
    finally:
        for sock in held:
            sock.close()
    _unchanged(hardened, rendered_frames[0])


def test_a_body_that_stops_gets_408_and_is_closed(hardened, rendered_frames):
    sock = _held(hardened, 50_000, b"--b\r\n")  # within the limit; 5 bytes, then nothing
    try:
        start = time.monotonic()
        answer = _read_answer(sock, 5.0)
        assert answer.startswith(b"HTTP/1.1 408") and answer.endswith(b"<closed>"), answer[:200]
        assert b'"body_timeout"' in answer and time.monotonic() - start < 3.0
    finally:
        sock.close()
    # Every route: a body declared to a route that reads it.
    sock = _open(hardened)
    try:
        sock.sendall(b"POST /v1/reload HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer nope\r\nContent-Length: 10\r\n\r\n")
        answer = _read_answer(sock, 5.0)
        assert answer.startswith(b"HTTP/1.1 4"), answer[:200]  # answered (401: it never reads the body)
    finally:
        sock.close()
    _normal(hardened, rendered_frames[0])


@pytest.mark.parametrize("kib", [17, 40, 64])
def test_headers_over_the_limit_get_431(hardened, kib):
    # h11's limit applies to headers that arrive in pieces; these come in one read.
    response = httpx.get(f"{hardened.url}/healthz", headers={"X-Big": "a" * (kib * 1024)}, timeout=10)
    _error(response, 431, "headers_too_large")
    assert httpx.get(f"{hardened.url}/healthz", headers={"X-Small": "a" * 8000}, timeout=10).status_code == 200


def test_head_probes_and_trailing_slashes(hardened):
    for path in ("/healthz", "/readyz", "/metrics"):
        response = httpx.head(f"{hardened.url}{path}", timeout=10)
        assert response.status_code == 200 and response.content == b"", (path, response.status_code)
    for method, path in (("POST", "/v1/reload/"), ("GET", "/v1/objects/"), ("GET", "/healthz/")):
        response = httpx.request(method, f"{hardened.url}{path}", timeout=10, follow_redirects=False)
        _error(response, 404, "not_found")
        assert path.rstrip("/") in response.json()["error"]["message"] or path in response.json()["error"]["message"]
    assert httpx.get(f"{hardened.url}/v1/objects", timeout=10).json()["objects"]


def _slow_body(parts: dict, chunks: int, pause_s: float):
    """(content type, a generator of the multipart body of `parts` in `chunks` pieces, `pause_s` apart)."""
    request = httpx.Request("POST", "http://x/estimate", files=parts)
    body = request.read()
    step = -(-len(body) // chunks)

    def pieces():
        for start in range(0, len(body), step):
            time.sleep(pause_s)
            yield body[start : start + step]

    return request.headers["content-type"], pieces()


def test_uploads_in_flight_at_shutdown_get_a_json_503(model_store_root, rendered_frames):
    import threading

    frame = rendered_frames[0]
    answers: list[httpx.Response | Exception] = []
    # Grace 4 s: uploads still arriving 2 s before its end (SHUTDOWN_DRAIN_S, at most half of it)
    # are answered then; these take 3.5 s.
    with hardened_server(model_store=model_store_root, shutdown_grace_s=4, body_chunk_timeout_s=3.0) as (server, uvicorn_server):
        # A client that reads while it sends (as curl does): its 503 comes 2 s after SIGTERM.
        early = _held(server, 100_000, b"--b\r\n")

        # Two that read only once their body is sent (httpx): theirs comes when they are done.
        def send() -> None:
            content_type, body = _slow_body(frame.parts(objects=[1]), chunks=14, pause_s=0.25)
            try:
                answers.append(httpx.post(f"{server.url}/estimate", content=body, headers={"Content-Type": content_type}, timeout=30))
            except Exception as exc:  # a reset: what this test is about
                answers.append(exc)

        clients = [threading.Thread(target=send) for _ in range(2)]
        for client in clients:
            client.start()
        server.wait_for(lambda: server.engine._uploading == 3, 10, "three uploads in flight")
        uvicorn_server.should_exit = True  # what SIGTERM does
        answer = _read_answer(early, 3.0)
        assert answer.startswith(b"HTTP/1.1 503") and b'"shutting_down"' in answer, answer[:300]
        early.sendall(b"x" * 1000)  # it may go on sending; the server reads and drops it
        early.close()
        for client in clients:
            client.join(timeout=30)
    assert len(answers) == 2
    for response in answers:
        assert isinstance(response, httpx.Response), repr(response)
        _error(response, 503, "shutting_down")
        assert int(response.headers["retry-after"]) > 0
