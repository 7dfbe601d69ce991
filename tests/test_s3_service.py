"""The service on an ``s3://`` store: the verified local cache, and hot reload of a followed alias.

A real S3 server (moto on loopback), real uvicorn servers, real HTTP.
"""

from __future__ import annotations

import threading
import uuid
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from model_store import Corrupt, ModelStore
from model_store.backend import parse_s3_uri
from s3_util import BUCKET, S3Server, s3_environment
from service.model_cache import cache_store, localize

pytestmark = pytest.mark.server


@pytest.fixture(scope="module")
def s3_server() -> Iterator[S3Server]:
    with s3_environment() as server:
        yield server


@pytest.fixture()
def root(s3_server: S3Server) -> str:
    return f"s3://{BUCKET}/svc-{uuid.uuid4().hex[:12]}"


def _flip_remote(s3: S3Server, root: str, key: str) -> None:
    """Flip one byte in the middle of an object of the store (as bit rot or a bad upload would)."""
    bucket, prefix = parse_s3_uri(root)
    client = s3.client()
    data = bytearray(client.get_object(Bucket=bucket, Key=f"{prefix}/{key}")["Body"].read())
    data[len(data) // 2] ^= 0xFF
    client.put_object(Bucket=bucket, Key=f"{prefix}/{key}", Body=bytes(data))


def test_cache_downloads_verifies_and_reuses(root: str, tmp_path: Path, publish_tiny_model, s3_server: S3Server) -> None:
    store = ModelStore(root)
    publish_tiny_model(root, seed=0)
    cache_dir = tmp_path / "cache"
    cache, local = localize(store, store.resolve("lmo@production"), cache_dir)
    assert cache.root == cache_store(store, cache_dir).root and cache.root.is_relative_to(cache_dir)
    assert (local.name, local.version) == ("lmo", 1) and local.path.is_dir()
    assert cache.verify(local) == store.verify("lmo@1")

    # Reused, not downloaded again: same folder, same files.
    inode = (local.path / "scene_net.safetensors").stat().st_ino
    _, again = localize(store, store.resolve("lmo@1"), cache_dir)
    assert again == local and (again.path / "scene_net.safetensors").stat().st_ino == inode

    # A damaged cached file is noticed and the version downloaded again.
    path = local.path / "objects.json"
    path.parent.chmod(0o755)
    path.chmod(0o644)
    path.write_bytes(path.read_bytes()[:-2])
    _, repaired = localize(store, store.resolve("lmo@1"), cache_dir)
    assert cache.verify(repaired) == store.verify("lmo@1")

    # Files whose sha256 the cache holds are copied locally: lmo@2 (the same networks) downloads
    # nothing, so it loads even though its remote weights are damaged meanwhile.
    assert publish_tiny_model(root, seed=0) == 2
    _flip_remote(s3_server, root, "lmo/versions/2/scene_net.safetensors")
    with pytest.raises(Corrupt):
        store.verify("lmo@2")
    _, second = localize(store, store.resolve("lmo@2"), cache_dir)
    assert cache.verify(second)["files"] == store.read_manifest("lmo@2")["files"]

    # A corrupt download caches nothing.
    assert publish_tiny_model(root, seed=5, promote=None) == 3
    _flip_remote(s3_server, root, "lmo/versions/3/scene_net.safetensors")
    with pytest.raises(Corrupt, match="scene_net.safetensors"):
        localize(store, store.resolve("lmo@3"), cache_dir)
    assert cache.list_versions("lmo") == [1, 2]
    assert cache.aliases("lmo") == {"served": 2}


def _reloads(server, result: str) -> float:
    return server.metrics()[("pose_model_reloads_total", (("result", result),))]


def test_service_follows_an_s3_alias(
    live_server, root: str, tmp_path: Path, publish_tiny_model, rendered_frames, s3_server: S3Server, monkeypatch
) -> None:
    """Hot reload from S3 under steady requests: no failed request; a corrupt version keeps the old one."""
    monkeypatch.setenv("POSE_MODEL_CACHE", str(tmp_path / "cache"))
    publish_tiny_model(root, seed=0)
    frame = rendered_frames[0]
    answers: list[tuple[int, str | None]] = []
    stop = threading.Event()

    def steady(url: str) -> None:
        with httpx.Client(timeout=60) as client:
            while not stop.is_set():
                response = client.post(f"{url}/estimate", files=frame.parts(objects=frame.object_ids[:2]))
                answers.append((response.status_code, response.json()["model"]["version"] if response.is_success else None))

    with live_server(model_store=root) as server:
        assert httpx.get(f"{server.url}/v1/model").json()["version"] == "1"
        thread = threading.Thread(target=steady, args=(server.url,), daemon=True)
        thread.start()
        try:
            server.wait_for(lambda: len(answers) >= 3, 60, "requests on v1")
            assert publish_tiny_model(root, seed=1) == 2  # publish + move production in the bucket
            server.wait_for(lambda: any(v == "2" for _, v in answers), 60, "requests answered by v2")

            broken = publish_tiny_model(root, seed=2, promote=None)
            _flip_remote(s3_server, root, f"lmo/versions/{broken}/objects.safetensors")
            ModelStore(root).promote("lmo", broken, "production", verify=False)
            server.wait_for(lambda: _reloads(server, "failure") == 1, 60, "the corrupt version to be refused")
            count = len(answers)
            server.wait_for(lambda: len(answers) >= count + 3, 60, "more requests after the refusal")
        finally:
            stop.set()
            thread.join(timeout=60)
        statuses = [status for status, _ in answers]
        versions = [version for _, version in answers]
        assert statuses == [200] * len(statuses), statuses
        assert versions[0] == "1" and versions[-1] == "2" and versions == sorted(versions)
        assert _reloads(server, "success") == 1
        model = httpx.get(f"{server.url}/v1/model").json()
        assert model["version"] == "2"
        assert cache_store(ModelStore(root), tmp_path / "cache").list_versions("lmo") == [1, 2]
