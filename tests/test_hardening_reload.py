"""Issue 33 rows 4 and 5 on a real server and a real store: a stalled store read fails the check
within its deadline (and the next check works), and every failed check is counted."""

from __future__ import annotations

import contextlib
import json
import os
import time
from pathlib import Path

import httpx
import pytest

from test_hardening import ADMIN, _normal, hardened_server

pytestmark = pytest.mark.server


def _metric(server, name: str, **labels: str) -> float:
    return server.metrics().get((name, tuple(sorted(labels.items()))), 0.0)


def _reload(server) -> tuple[dict, float]:
    start = time.perf_counter()
    answer = httpx.post(f"{server.url}/v1/reload", headers=ADMIN, timeout=60)
    assert answer.status_code == 200, answer.text
    return answer.json(), time.perf_counter() - start


@contextlib.contextmanager
def _fifo_in_place_of(path: Path):
    """Replace `path` by a FIFO (a read of it blocks until a writer comes) for the block; then
    put the file back and release the blocked reader."""
    saved = path.with_name(path.name + ".saved")
    path.rename(saved)
    os.mkfifo(path)
    try:
        yield
    finally:
        fifo = path.with_name(path.name + ".fifo")
        path.rename(fifo)
        saved.rename(path)
        with contextlib.suppress(OSError):  # a reader is blocked on it: open, write nothing, close (EOF)
            os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
        fifo.unlink()


def test_a_stalled_store_read_fails_the_check_in_time_and_the_next_check_works(tmp_path, publish_tiny_model, rendered_frames):
    root = tmp_path / "store"
    publish_tiny_model(root, seed=0)
    aliases = root / "lmo" / "aliases.json"
    with hardened_server(model_store=root, store_timeout_s=1.0) as (server, _):
        assert httpx.get(f"{server.url}/readyz").json()["reload"]["result"] == "success"  # the first load
        with _fifo_in_place_of(aliases):
            outcome, took = _reload(server)
            assert outcome["result"] == "failure" and "stalled" in outcome["message"], outcome
            assert took < 5.0, took  # was: for ever, holding the reloader's lock
            # The old model keeps serving; /readyz says what failed, without the store's path.
            ready = httpx.get(f"{server.url}/readyz")
            assert ready.status_code == 200, ready.text
            detail = ready.json()["reload"]
            assert detail["result"] == "failure" and "stalled" in detail["message"] and str(root) not in ready.text, detail
            assert _metric(server, "pose_model_reloads_total", result="failure") == 1
            assert _metric(server, "pose_model_reload_failing") == 1
            assert _metric(server, "pose_model_store_stalled_calls") == 1
            _normal(server, rendered_frames[0])
            # A second check while the first read is still stuck fails in time too, and counts.
            outcome, took = _reload(server)
            assert outcome["result"] == "failure" and took < 5.0, (outcome, took)
            assert _metric(server, "pose_model_reloads_total", result="failure") == 2
        publish_tiny_model(root, seed=1)  # lmo@2, promoted
        outcome, _ = _reload(server)
        assert outcome["result"] == "success" and outcome["model"]["version"] == "2", outcome
        assert httpx.get(f"{server.url}/readyz").json()["reload"]["result"] == "success"
        assert _metric(server, "pose_model_reload_failing") == 0


def test_polled_checks_count_every_failure_of_the_store(tmp_path, publish_tiny_model):
    root = tmp_path / "store"
    publish_tiny_model(root, seed=0)
    aliases = root / "lmo" / "aliases.json"
    with hardened_server(model_store=root, reload_poll_s=0.2) as (server, _):
        assert _metric(server, "pose_model_reloads_total", result="failure") == 0
        # An alias that names a missing version (was: not counted, so the alert never fired).
        doc = json.loads(aliases.read_text())
        doc["aliases"]["production"], doc["counter"] = 99, doc["counter"] + 1
        aliases.write_text(json.dumps(doc))
        server.wait_for(lambda: _metric(server, "pose_model_reloads_total", result="failure") >= 1, 10, "a counted failure")
        assert "99" in json.dumps(httpx.get(f"{server.url}/readyz").json()["reload"])
        # An unreadable store: aliases.json is not JSON.
        aliases.write_text("{not json")
        before = _metric(server, "pose_model_reloads_total", result="failure")
        server.wait_for(lambda: _metric(server, "pose_model_reloads_total", result="failure") > before, 10, "another counted failure")
        assert httpx.get(f"{server.url}/v1/model").json()["version"] == "1"
        assert _metric(server, "pose_model_reload_failing") == 1


def test_the_default_s3_client_gives_up_on_a_silent_endpoint(monkeypatch):
    # boto3's defaults (60 s connect and read, per attempt) held a reload 181 s on a stopped S3.
    pytest.importorskip("boto3")
    from model_store.s3 import CONNECT_TIMEOUT_S, READ_TIMEOUT_S, S3Backend

    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    config = S3Backend("s3://models/store").client.meta.config
    assert (config.connect_timeout, config.read_timeout) == (CONNECT_TIMEOUT_S, READ_TIMEOUT_S)
    assert CONNECT_TIMEOUT_S <= 5 and READ_TIMEOUT_S <= 15


def test_the_not_ready_answer_does_not_name_the_store(tmp_path, live_server, rendered_frames):
    root = tmp_path / "empty-store"
    root.mkdir()
    with live_server(wait_ready=False, model_store=root, reload_poll_s=0) as server:
        server.wait_for(lambda: server.app.state.reloader.last is not None, 30, "the first check")
        for answer in (httpx.get(f"{server.url}/readyz"), httpx.post(f"{server.url}/estimate", files=rendered_frames[0].parts())):
            assert answer.status_code == 503, answer.text
            assert answer.json()["error"]["code"] == "not_ready"
            assert str(root) not in answer.text and str(tmp_path) not in answer.text, answer.text
            assert "lmo" in answer.json()["error"]["message"], answer.text  # still says what is missing
