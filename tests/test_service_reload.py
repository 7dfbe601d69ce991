"""Hot reload over real HTTP: swapping versions under load, refusing a corrupt one."""

from __future__ import annotations

import os
import threading
import time

import httpx

from model_store import STORE_KEYS, ModelStore
import pytest

pytestmark = pytest.mark.server

ADMIN_TOKEN = "reload-tests-token"
ADMIN = {"Authorization": f"Bearer {ADMIN_TOKEN}"}


def _reloads(server, result: str) -> float:
    return server.metrics()[("pose_model_reloads_total", (("result", result),))]


def _model_info_versions(server) -> list[str]:
    return [dict(labels)["version"] for (name, labels), value in server.metrics().items() if name == "pose_model_info" and value == 1]


class _SteadyClient:
    """Sends estimate requests one after another from a thread and records every answer."""

    def __init__(self, url: str, frame) -> None:
        self.url, self.frame = url, frame
        self.answers: list[tuple[int, str | None]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        with httpx.Client(timeout=60) as client:
            while not self._stop.is_set():
                response = client.post(f"{self.url}/estimate", files=self.frame.parts(objects=self.frame.object_ids[:2]))
                version = response.json()["model"]["version"] if response.status_code == 200 else None
                self.answers.append((response.status_code, version))

    def __enter__(self) -> _SteadyClient:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=60)


@pytest.mark.slow
def test_hot_reload_under_steady_requests(live_server, tmp_path, publish_tiny_model, rendered_frames):
    root = tmp_path / "store"
    publish_tiny_model(root, seed=0)
    with live_server(model_store=root) as server:
        with _SteadyClient(server.url, rendered_frames[0]) as steady:
            server.wait_for(lambda: len(steady.answers) >= 3, 60, "requests on v1")
            assert publish_tiny_model(root, seed=1) == 2  # publish + promote production
            server.wait_for(lambda: any(v == "2" for _, v in steady.answers), 60, "requests answered by v2")
            count = len(steady.answers)
            server.wait_for(lambda: len(steady.answers) >= count + 3, 60, "more requests on v2")
        statuses = [status for status, _ in steady.answers]
        versions = [version for _, version in steady.answers]
        assert statuses == [200] * len(statuses), statuses  # zero failed requests
        assert versions[0] == "1" and versions[-1] == "2"
        assert versions == sorted(versions)  # once on v2, never back on v1
        assert httpx.get(f"{server.url}/v1/model").json()["version"] == "2"
        assert _reloads(server, "success") == 1 and _reloads(server, "failure") == 0
        assert _model_info_versions(server) == ["2"]  # the old label set is gone


def _corrupt(store: ModelStore, version: int, filename: str) -> None:
    """Flip one byte in the middle of a published file (undoing the store's read-only modes)."""
    path = store.resolve(f"lmo@{version}").path / filename
    os.chmod(path.parent, 0o755)
    os.chmod(path, 0o644)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


@pytest.mark.slow
def test_corrupt_version_is_refused_and_old_one_keeps_serving(live_server, tmp_path, publish_tiny_model, rendered_frames):
    root = tmp_path / "store"
    publish_tiny_model(root, seed=0)
    store = ModelStore(root)
    frame = rendered_frames[0]
    with live_server(model_store=root, admin_token=ADMIN_TOKEN) as server:
        broken = publish_tiny_model(root, seed=2, promote=None)
        _corrupt(store, broken, "scene_net.safetensors")
        with _SteadyClient(server.url, frame) as steady:
            store.promote("lmo", broken, "production", verify=False)
            server.wait_for(lambda: _reloads(server, "failure") == 1, 30, "the reload to be refused")
            time.sleep(1.0)  # five more polls: the broken version is not retried while the store is unchanged
            assert _reloads(server, "failure") == 1 and _reloads(server, "success") == 0
        assert all(status == 200 and version == "1" for status, version in steady.answers), steady.answers
        assert httpx.get(f"{server.url}/v1/model").json()["version"] == "1"
        assert _model_info_versions(server) == ["1"]
        # A forced check retries once and reports why it refused, without counting the same refusal again.
        forced = httpx.post(f"{server.url}/v1/reload", headers=ADMIN).json()
        assert forced["result"] == "failure" and "corrupt" in forced["message"] and forced["model"]["version"] == "1"
        assert _reloads(server, "failure") == 1

        # A good version promoted afterwards is taken.
        fixed = publish_tiny_model(root, seed=3)
        server.wait_for(lambda: httpx.get(f"{server.url}/v1/model").json()["version"] == str(fixed), 30, "the fixed version")
        assert _reloads(server, "success") == 1
        again = httpx.post(f"{server.url}/v1/reload", headers=ADMIN).json()
        assert again["result"] == "unchanged" and again["model"]["version"] == str(fixed)


def test_version_that_fails_to_load_is_refused(live_server, tmp_path, publish_tiny_model):
    """Files that verify but do not fit the manifest's network (a publishing bug) are refused too."""
    root = tmp_path / "store"
    publish_tiny_model(root, seed=0)
    store = ModelStore(root)
    with live_server(model_store=root, reload_poll_s=0, admin_token=ADMIN_TOKEN) as server:
        good = store.resolve("lmo@1").path
        files = {name: (good / name).read_bytes() for name in ("scene_net.safetensors", "object_net.safetensors", "objects.json")}
        files["objects.safetensors"] = (good / "object_net.safetensors").read_bytes()  # wrong tensors, valid checksums
        manifest = store.read_manifest("lmo@1")
        extra = {k: v for k, v in manifest.items() if k not in STORE_KEYS}
        bad = store.publish("lmo", files, extra)
        store.promote("lmo", bad, "production")
        outcome = httpx.post(f"{server.url}/v1/reload", headers=ADMIN).json()
        assert outcome["result"] == "failure" and outcome["model"]["version"] == "1"
        assert "objects.safetensors lacks" in outcome["message"]
        assert server.is_ready() and _reloads(server, "failure") == 1
