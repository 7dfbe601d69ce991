"""Settings (env + CLI) and the `python -m service` process: start, serve, graceful shutdown."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest
from pydantic import ValidationError

from service.settings import MIB, Settings, parse_cli

pytestmark = pytest.mark.server

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture()
def clean_env(monkeypatch):
    for key in list(os.environ):
        if key.startswith("POSE_"):
            monkeypatch.delenv(key)
    return monkeypatch


def test_defaults(clean_env):
    settings = Settings()
    assert (settings.host, settings.port, settings.model, settings.device) == ("127.0.0.1", 8000, "lmo@production", "auto")
    assert settings.max_body_bytes == 32 * MIB and settings.model_store is None and settings.model_fallback_latest


def test_environment_and_cli_precedence(clean_env):
    clean_env.setenv("POSE_QUEUE_SIZE", "3")
    clean_env.setenv("POSE_MODEL", "hope@7")
    clean_env.setenv("POSE_ESTIMATOR__RANSAC_ITERATIONS", "1234")
    clean_env.setenv("POSE_MODEL_STORE", "/srv/models")
    from_env = Settings()
    assert (from_env.queue_size, from_env.model, from_env.estimator.ransac_iterations) == (3, "hope@7", 1234)
    assert from_env.model_store == Path("/srv/models")
    cli = parse_cli(["--queue-size", "5", "--device", "cpu", "--no-warmup", "--estimator.ransac-iterations", "99"])
    assert (cli.queue_size, cli.device, cli.warmup, cli.estimator.ransac_iterations, cli.model) == (5, "cpu", False, 99, "hope@7")


@pytest.mark.parametrize(
    "kwargs",
    [
        {"device": "gpu"},
        {"model": "bad name@x"},
        {"model": "lmo@"},
        {"queue_size": 0},
        {"max_body_bytes": 10},
        {"port": 70000},
        {"log_level": "loud"},
        {"estimator": {"ransac_iterations": 1}},
        {"unknown_knob": 1},
    ],
)
def test_invalid_settings_are_refused(clean_env, kwargs):
    with pytest.raises(ValidationError):
        Settings(**kwargs)


@pytest.mark.slow
def test_cli_reports_invalid_settings(clean_env):
    run = subprocess.run([sys.executable, "-m", "service", "--queue-size", "0"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert run.returncode == 2 and "queue_size" in run.stderr


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.mark.slow
def test_process_serves_and_shuts_down_gracefully(model_store_root, rendered_frames):
    """`python -m service` on a store; SIGTERM during a request: the request still gets its answer."""
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("POSE_")}
    env.update(POSE_MODEL_STORE=str(model_store_root), POSE_ESTIMATOR__RANSAC_ITERATIONS="200", POSE_CPU_THREADS="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "service", "--port", str(port), "--device", "cpu", "--reload-poll-s", "0"],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert proc.poll() is None, proc.communicate()[1]
            time.sleep(0.2)
        else:
            raise AssertionError("the service did not become ready")
        # A slow upload: the request is surely in flight (its body half read) when SIGTERM arrives.
        request = httpx.Request("POST", f"{url}/estimate", files=rendered_frames[0].parts())
        body, headers = request.read(), {"content-type": request.headers["content-type"], "X-Request-ID": "last-one"}
        first_chunk_sent = threading.Event()

        def slow_body():
            yield body[:1000]
            first_chunk_sent.set()
            time.sleep(0.5)
            yield body[1000:]

        result: dict[str, httpx.Response] = {}
        sender = threading.Thread(
            target=lambda: result.setdefault("r", httpx.post(f"{url}/estimate", content=slow_body(), headers=headers, timeout=60))
        )
        sender.start()
        assert first_chunk_sent.wait(30)
        time.sleep(0.1)
        proc.send_signal(signal.SIGTERM)
        sender.join(timeout=60)
        assert result["r"].status_code == 200
        _, stderr = proc.communicate(timeout=60)
        assert proc.returncode in (0, -signal.SIGTERM)  # uvicorn re-raises the signal after a clean shutdown
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    log_lines = [line for line in stderr.splitlines() if line.startswith("{")]
    assert any('"request_id": "last-one"' in line and '"status": 200' in line for line in log_lines), stderr[-2000:]
    assert any('"message": "model loaded"' in line for line in log_lines)
