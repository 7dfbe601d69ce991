"""The model store on S3: a real S3 server (moto's standalone server on loopback), real processes.

Each test gets its own prefix in one bucket. moto enforces If-None-Match and If-Match on PutObject,
so the races below run against the server's conditional writes, as on AWS S3 and MinIO.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import subprocess
import sys
import threading
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from model_store import Corrupt, ModelStore, ModelStoreError, NotFound, StorageUnavailable
from model_store.backend import LocalBackend, parse_s3_uri
from model_store.copy import copy_store
from model_store.objstore import CLAIM_NAME, ObjectStore
from s3_util import BUCKET, S3Server, s3_environment

pytestmark = pytest.mark.server

REPO = Path(__file__).resolve().parents[1]


def _files(tag: str, size: int = 2048) -> dict[str, bytes]:
    return {"weights.bin": (tag.encode() * size)[:size], "objects.json": json.dumps([{"tag": tag}]).encode()}


@pytest.fixture(scope="module")
def s3_server() -> Iterator[S3Server]:
    with s3_environment() as server:
        yield server


@pytest.fixture()
def root(s3_server: S3Server) -> str:
    return f"s3://{BUCKET}/t-{uuid.uuid4().hex[:12]}"


@pytest.fixture()
def store(root: str) -> ModelStore:
    return ModelStore(root)


def _put(s3: S3Server, root: str, key: str, data: bytes) -> None:
    bucket, prefix = parse_s3_uri(root)
    s3.client().put_object(Bucket=bucket, Key=f"{prefix}/{key}", Body=data)


# ------------------------------------------------------------------------------ basics


def test_root_picks_the_backend(root: str, tmp_path: Path) -> None:
    assert type(ModelStore(root)) is ObjectStore and ModelStore(root).root == root
    assert type(ModelStore(Path(root))) is ObjectStore  # a Path collapses "s3://" to "s3:/"
    assert type(ModelStore(tmp_path)) is ModelStore
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("POSE_MODEL_STORE", root)
        assert type(ModelStore()) is ObjectStore and ModelStore().root == root
    with pytest.raises(ValueError, match="invalid S3 store root"):
        ModelStore("s3://x")


def test_publish_promote_resolve_verify(store: ModelStore) -> None:
    assert store.list_models() == []
    assert store.publish("pose", _files("a"), {"metrics": {"add": 0.5}}) == 1
    token = store.watch_token("pose")
    assert store.publish("pose", _files("b"), {}) == 2
    assert store.watch_token("pose") != token
    token = store.watch_token("pose")
    store.promote("pose", 1, "production")
    assert store.watch_token("pose") != token
    assert store.list_models() == ["pose"] and store.list_versions("pose") == [1, 2]
    assert store.aliases("pose") == {"production": 1}
    resolved = store.resolve("pose@production")
    assert (resolved.version, store.location(resolved)) == (1, f"{store.root}/pose/versions/1")
    manifest = store.verify(resolved)
    assert manifest["metrics"] == {"add": 0.5} and set(manifest["files"]) == {"weights.bin", "objects.json"}
    assert store.read_bytes("pose@2", "weights.bin") == _files("b")["weights.bin"]
    assert store.read_json("pose@1", "objects.json") == [{"tag": "a"}]
    store.remove_alias("pose", "production")
    with pytest.raises(NotFound, match="no alias 'production'"):
        store.resolve("pose@production")
    with pytest.raises(NotFound):
        store.resolve("nope")


def test_load_tensors_from_s3(store: ModelStore) -> None:
    import torch
    from safetensors.torch import save

    weights = {"w": torch.arange(6, dtype=torch.float32).reshape(2, 3)}
    store.publish("pose", {"net.safetensors": save(weights)}, {})
    assert torch.equal(store.load_tensors("pose", "net.safetensors")["w"], weights["w"])


# ------------------------------------------------------------------------ concurrency


@pytest.mark.parametrize("backend", ["s3", "local"])
def test_concurrent_publishers_get_distinct_versions(root: str, tmp_path: Path, backend: str) -> None:
    """4 processes x 3 publishes at once: 12 distinct numbers, each version whole."""
    where = root if backend == "s3" else str(tmp_path / "store")
    ctx = multiprocessing.get_context("spawn")
    start, results = ctx.Barrier(4), ctx.Queue()
    args = (where, backend)
    procs = [ctx.Process(target=_object_publish_worker, args=(*args, w, 3, start, results)) for w in range(4)]
    for proc in procs:
        proc.start()
    got = [results.get(timeout=120) for _ in range(12)]
    for proc in procs:
        proc.join(timeout=60)
        assert proc.exitcode == 0
    store = _object_store(*args)
    assert sorted(v for v, _, _ in got) == list(range(1, 13)) == store.list_versions("pose")
    for version, worker, i in got:
        manifest = store.verify(f"pose@{version}")
        assert (manifest["worker"], manifest["i"]) == (worker, i)
        assert store.read_bytes(f"pose@{version}", "weights.bin") == _files(f"w{worker}i{i}")["weights.bin"]
    assert not [c for c in store.backend.list_children("pose") if c.startswith(".tmp-")]  # staging deleted


def _object_store(where: str, backend: str) -> ObjectStore:
    return ObjectStore(where) if backend == "s3" else ObjectStore(LocalBackend(where))


def _object_publish_worker(where: str, backend: str, worker: int, count: int, start, results) -> None:
    store = _object_store(where, backend)
    start.wait()
    for i in range(count):
        results.put((store.publish("pose", _files(f"w{worker}i{i}"), {"worker": worker, "i": i}), worker, i))


def test_a_claimed_number_is_never_given_twice(store: ObjectStore, s3_server: S3Server, root: str) -> None:
    """The server refuses a second If-None-Match create; a number a dead publisher claimed is skipped."""
    assert store.backend.write_bytes("pose/x", b"1", if_absent=True)
    assert not store.backend.write_bytes("pose/x", b"2", if_absent=True)
    assert store.backend.read_bytes("pose/x") == b"1"
    store.publish("pose", _files("a"), {})
    _put(s3_server, root, f"pose/versions/2/{CLAIM_NAME}", b"dead publisher")
    _put(s3_server, root, "pose/versions/2/weights.bin", b"half")  # it died while copying
    assert store.list_versions("pose") == [1]  # no manifest: not a version
    assert store.publish("pose", _files("b"), {}) == 3
    assert store.list_versions("pose") == [1, 3]
    report = store.gc("pose", keep=5, stale_tmp_s=0.0)
    assert report.removed == [] and report.cleaned == ["versions/2"]
    assert store.publish("pose", _files("c"), {}) == 4  # the claim stays: 2 is never reused


def test_concurrent_promotes_lose_no_update(store: ModelStore) -> None:
    """8 threads x 5 promotes of their own alias: If-Match retries keep every update."""
    store.publish("pose", _files("a"), {})
    store.publish("pose", _files("b"), {})
    barrier = threading.Barrier(8)
    errors: list[BaseException] = []

    def promote(worker: int) -> None:
        try:
            barrier.wait()
            for i in range(5):
                store.promote("pose", 1 + (worker + i) % 2, f"w{worker}", verify=False)
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=promote, args=(w,)) for w in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=60)
    assert not errors, errors
    assert store.alias_counter("pose") == 40
    assert store.aliases("pose") == {f"w{w}": 1 + (w + 4) % 2 for w in range(8)}


# ----------------------------------------------------------------------------- damage


@pytest.mark.parametrize("damage", ["flip", "truncate", "delete", "unlisted"])
def test_corrupt_object_fails_verification_naming_it(store: ObjectStore, s3_server: S3Server, root: str, damage: str) -> None:
    store.publish("pose", _files("a"), {})
    key = "pose/versions/1/weights.bin"
    data = bytearray(store.backend.read_bytes(key))
    if damage == "flip":
        data[100] ^= 1
        _put(s3_server, root, key, bytes(data))
    elif damage == "truncate":
        _put(s3_server, root, key, bytes(data[:-1]))
    elif damage == "delete":
        store.backend.delete([key])
    else:
        _put(s3_server, root, "pose/versions/1/extra.bin", b"x")
    bad = "extra.bin" if damage == "unlisted" else "weights.bin"
    with pytest.raises(Corrupt) as info:
        store.verify("pose@1")
    assert info.value.files == [bad]
    if damage != "unlisted":
        with pytest.raises(Corrupt):
            store.read_bytes("pose@1", "weights.bin")
        with pytest.raises(Corrupt):
            store.promote("pose", 1, "production")
    assert store.aliases("pose") == {}


def test_edited_manifest_is_detected(store: ObjectStore, s3_server: S3Server, root: str) -> None:
    store.publish("pose", _files("a"), {"metrics": {"add": 0.5}})
    text = store.backend.read_bytes("pose/versions/1/manifest.json").replace(b"0.5", b"0.9")
    _put(s3_server, root, "pose/versions/1/manifest.json", text)
    with pytest.raises(Corrupt, match="manifest.json"):
        store.verify("pose@1")


def test_unreachable_endpoint_is_a_store_error(monkeypatch: pytest.MonkeyPatch, s3_server: S3Server) -> None:
    monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:9")  # discard port: nothing listens
    monkeypatch.setenv("AWS_MAX_ATTEMPTS", "1")
    store = ModelStore(f"s3://{BUCKET}/x")
    with pytest.raises(StorageUnavailable, match="s3://"):
        store.watch_token("pose")
    monkeypatch.setenv("AWS_ENDPOINT_URL", s3_server.url)
    with pytest.raises(StorageUnavailable, match="NoSuchBucket|does not exist"):
        ModelStore("s3://no-such-bucket/x").list_models()


# -------------------------------------------------------------------------------- copy


def test_copy_between_folder_and_bucket_keeps_numbers_and_bytes(tmp_path: Path, root: str) -> None:
    folder = ModelStore(tmp_path / "a")
    for tag in "abc":
        folder.publish("pose", _files(tag), {"tag": tag})
    folder.promote("pose", 2, "production")
    folder.gc("pose", keep=1)  # versions 2 (production) and 3 remain: numbers have a hole
    bucket = ModelStore(root)
    report = copy_store(folder, bucket)
    assert report.copied == {"pose": [2, 3]} and report.aliases == {"pose": {"production": 2}}
    assert bucket.list_versions("pose") == [2, 3] and bucket.aliases("pose") == {"production": 2}
    for version in (2, 3):
        assert bucket.verify(f"pose@{version}") == folder.verify(f"pose@{version}")
    assert copy_store(folder, bucket).skipped == {"pose": [2, 3]}  # a second run copies nothing

    back = ModelStore(tmp_path / "b")
    copy_store(bucket, back)
    for version in (2, 3):
        original = folder.resolve(f"pose@{version}").path
        copied = back.resolve(f"pose@{version}").path
        assert sorted(p.name for p in copied.iterdir()) == sorted(p.name for p in original.iterdir())
        assert all((copied / p.name).read_bytes() == p.read_bytes() for p in original.iterdir())

    other = ModelStore(tmp_path / "c")
    other.publish("pose", _files("z"), {})
    other.publish("pose", _files("y"), {})
    with pytest.raises(ModelStoreError, match="pose@2 exists .* another manifest"):
        copy_store(other, bucket)
    assert bucket.read_bytes("pose@2", "weights.bin") == _files("b")["weights.bin"]


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k != "POSE_MODEL_STORE"}
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-m", "model_store", *args], capture_output=True, text=True, env=env, timeout=120)


def test_cli_on_an_s3_root(tmp_path: Path, root: str) -> None:
    folder = ModelStore(tmp_path / "src")
    folder.publish("pose", _files("a"), {"metrics": {"add": 0.75}})
    folder.promote("pose", 1, "production")
    out = _cli("copy", str(tmp_path / "src"), root)
    assert out.returncode == 0, out.stderr
    assert "pose" in out.stdout and "production=1" in out.stdout
    listing = json.loads(_cli("--root", root, "--json", "list").stdout)
    assert listing == [{"name": "pose", "versions": [1], "latest": 1, "aliases": {"production": 1}}]
    out = _cli("--root", root, "verify", "pose@production")
    assert out.returncode == 0 and out.stdout.startswith("OK pose@1: 2 files"), out.stderr
    shown = json.loads(_cli("--root", root, "--json", "show", "pose").stdout)
    assert shown["path"] == f"{root}/pose/versions/1" and shown["manifest"]["metrics"] == {"add": 0.75}
    assert _cli("--root", root, "promote", "pose", "1", "staging").returncode == 0
    assert ModelStore(root).aliases("pose") == {"production": 1, "staging": 1}
    out = _cli("--root", "s3://no-such-bucket/p", "list")
    assert out.returncode == 1 and len(out.stderr.splitlines()) == 1 and out.stderr.startswith("error: ")

    # What the compose job models-upload runs: one version into a bucket that does not exist yet.
    folder.publish("pose", _files("b"), {})
    fresh = f"s3://fresh-{uuid.uuid4().hex[:8]}/store"
    out = _cli("--json", "copy", str(tmp_path / "src"), fresh, "--ref", "pose@production", "--create-bucket")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["copied"] == {"pose": [1]}
    assert ModelStore(fresh).list_versions("pose") == [1] and ModelStore(fresh).aliases("pose") == {"production": 1}
    again = json.loads(_cli("--json", "copy", str(tmp_path / "src"), fresh, "--ref", "pose@production", "--create-bucket").stdout)
    assert again["copied"] == {"pose": []} and again["skipped"] == {"pose": [1]}
    out = _cli("copy", str(tmp_path / "src"), str(tmp_path / "dst"), "--create-bucket")
    assert out.returncode == 1 and "needs an s3:// destination" in out.stderr


def test_copy_of_the_bundled_production_version_verifies(root: str) -> None:
    """The real 35 MB production version, folder -> bucket -> served by the object store."""
    bundled = ModelStore(REPO / "model_store" / "bundled")
    production = bundled.resolve("lmo@production")
    report = copy_store(bundled, ModelStore(root), ref="lmo@production")
    assert report.copied == {"lmo": [production.version]} and report.aliases["lmo"]["production"] == production.version
    bucket = ModelStore(root)
    assert bucket.verify("lmo@production") == bundled.verify(production)
    assert bucket.list_versions("lmo") == [production.version]


@pytest.mark.parametrize("kind", ["folder", "bucket"])
def test_import_version_refuses_what_does_not_match_and_taken_numbers(kind: str, tmp_path: Path, root: str) -> None:
    from model_store.manifest import canonical_json

    src = ModelStore(tmp_path / "src")
    src.publish("pose", _files("a"), {})
    manifest = canonical_json(src.read_manifest("pose@1"))
    files = {name: src.read_bytes("pose@1", name) for name in ("weights.bin", "objects.json")}
    dst = ModelStore(tmp_path / "dst") if kind == "folder" else ModelStore(root)
    with pytest.raises(Corrupt) as info:
        dst.import_version("pose", 1, manifest, {**files, "weights.bin": files["weights.bin"][:-1]})
    assert info.value.files == ["weights.bin"]
    with pytest.raises(Corrupt, match="manifest.json"):
        dst.import_version("pose", 2, manifest, files)  # the manifest of another number
    assert dst.list_models() == []
    dst.import_version("pose", 1, manifest, files)
    assert dst.verify("pose@1") == src.verify("pose@1")
    with pytest.raises(ModelStoreError, match="taken"):
        dst.import_version("pose", 1, manifest, files)
