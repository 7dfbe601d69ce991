"""An uncalibrated version (no `confidence` section in its manifest) over real HTTP: refused
unless the service runs with --allow-uncalibrated, and then every answer says so."""

from __future__ import annotations

from pathlib import Path

import httpx
import pytest

from model_store import STORE_KEYS, ModelStore

pytestmark = pytest.mark.server


def publish_uncalibrated(source_root: Path, target_root: Path, promote: str = "production") -> int:
    """The source store's lmo@production (the tiny test model) republished without its
    confidence section: the same files, the manifest less `confidence`."""
    source = ModelStore(source_root)
    resolved = source.resolve("lmo@production")
    manifest = {k: v for k, v in source.read_manifest(resolved).items() if k not in STORE_KEYS and k != "confidence"}
    files = {p.name: p.read_bytes() for p in resolved.path.iterdir() if p.name != "manifest.json"}
    target = ModelStore(target_root)
    version = target.publish("lmo", files, manifest)
    target.promote("lmo", version, promote)
    return version


def test_an_uncalibrated_version_is_refused_without_the_flag(live_server, model_store_root, tmp_path) -> None:
    root = tmp_path / "store"
    publish_uncalibrated(model_store_root, root)
    with live_server(model_store=root, wait_ready=False) as server:
        server.wait_for(lambda: server.app.state.reloader.last_error is not None, 60, "the load to be refused")
        ready = httpx.get(f"{server.url}/readyz", timeout=10)
        assert ready.status_code == 503
        message = ready.json()["error"]["message"]
        assert "no calibrated confidence" in message and "--allow-uncalibrated" in message
        assert httpx.get(f"{server.url}/v1/model", timeout=10).status_code == 503


def test_a_hot_reload_to_an_uncalibrated_version_keeps_the_calibrated_one(
    live_server, publish_tiny_model, model_store_root, tmp_path
) -> None:
    root = tmp_path / "store"
    assert publish_tiny_model(root, seed=0) == 1
    with live_server(model_store=root) as server:
        assert publish_uncalibrated(model_store_root, root) == 2
        server.wait_for(lambda: "no calibrated confidence" in (server.app.state.reloader.last_error or ""), 60, "v2 to be refused")
        info = httpx.get(f"{server.url}/v1/model", timeout=10).json()
        assert info["version"] == "1" and info["calibrated"] is True


def test_with_the_flag_it_serves_and_every_answer_says_uncalibrated(live_server, model_store_root, rendered_frames, tmp_path) -> None:
    root = tmp_path / "store"
    publish_uncalibrated(model_store_root, root)
    frame = rendered_frames[0]
    with live_server(model_store=root, allow_uncalibrated=True, reload_poll_s=0) as server:
        assert httpx.get(f"{server.url}/readyz", timeout=10).json()["calibrated"] is False
        info = httpx.get(f"{server.url}/v1/model", timeout=10).json()
        assert info["calibrated"] is False and info["confidence"] is None
        answer = httpx.post(f"{server.url}/estimate", files=frame.parts(objects=frame.object_ids[:1]), timeout=60).json()
        assert answer["calibrated"] is False and answer["poses"]
    # The calibrated version, served the same way: its answers are the contract's, without the field.
    with live_server(model_store=model_store_root, reload_poll_s=0) as server:
        assert httpx.get(f"{server.url}/readyz", timeout=10).json()["calibrated"] is True
        assert httpx.get(f"{server.url}/v1/model", timeout=10).json()["calibrated"] is True
        answer = httpx.post(f"{server.url}/estimate", files=frame.parts(objects=frame.object_ids[:1]), timeout=60).json()
        assert "calibrated" not in answer and answer["poses"]
