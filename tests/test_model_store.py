"""Tests of `model_store`: real files in tmp_path, real processes for concurrency and crashes."""

from __future__ import annotations

import json
import multiprocessing
import os
import queue
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from model_store import (
    Corrupt,
    InvalidFileName,
    InvalidRef,
    LockTimeout,
    ModelStore,
    NotFound,
    UnsupportedFormat,
    default_root,
)
from model_store.names import MANIFEST_NAME

pytestmark = pytest.mark.unit

REPO = Path(__file__).resolve().parents[1]
OBJECTS = [{"id": 1, "name": "ape", "diameter_mm": 102.1, "symmetric": False, "symmetries_discrete": []}]


def _files(tag: str = "a", size: int = 2048) -> dict[str, bytes]:
    """Small version content: a fake weights blob and a JSON catalogue, distinct per `tag`."""
    blob = (tag.encode() * size)[:size]
    return {"weights.bin": blob, "objects.json": json.dumps(OBJECTS + [{"tag": tag}]).encode()}


def _writable(path: Path) -> None:
    """Undo the store's read-only modes so a test can tamper with a version (root or not)."""
    os.chmod(path.parent, 0o755)
    if path.exists():
        os.chmod(path, 0o644)


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "POSE_MODEL_STORE"}
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return {**env, **extra}


@pytest.fixture()
def store(tmp_path: Path) -> ModelStore:
    return ModelStore(tmp_path / "store", lock_timeout_s=10.0)


# --------------------------------------------------------------------------- concurrency


def _publish_worker(root: str, worker: int, count: int, start, results) -> None:
    store = ModelStore(root)
    start.wait()  # a Barrier: all workers publish at the same moment
    for i in range(count):
        version = store.publish("pose", _files(f"w{worker}i{i}"), {"worker": worker, "i": i})
        results.put((version, worker, i))


def _promote_worker(root: str, worker: int, count: int, start) -> None:
    store = ModelStore(root)
    start.wait()
    for i in range(count):
        store.promote("pose", 1 + (worker + i) % 2, f"w{worker}", verify=False)


def test_concurrent_publishers_get_distinct_versions(store: ModelStore) -> None:
    ctx = multiprocessing.get_context("spawn")
    start, results = ctx.Barrier(4), ctx.Queue()
    procs = [ctx.Process(target=_publish_worker, args=(str(store.root), w, 3, start, results)) for w in range(4)]
    for proc in procs:
        proc.start()
    got: list[tuple[int, int, int]] = []
    deadline = time.monotonic() + 60
    while len(got) < 12:
        try:
            got.append(results.get(timeout=0.2))
        except queue.Empty:
            failed = [p.exitcode for p in procs if p.exitcode not in (None, 0)]
            assert not failed and time.monotonic() < deadline, f"publishers failed: {failed}"
    for proc in procs:
        proc.join(timeout=60)
        assert proc.exitcode == 0
    assert sorted(v for v, _, _ in got) == list(range(1, 13))
    assert store.list_versions("pose") == list(range(1, 13))
    for version, worker, i in got:
        manifest = store.verify(f"pose@{version}")
        assert (manifest["worker"], manifest["i"], manifest["version"]) == (worker, i, version)
        assert store.read_bytes(f"pose@{version}", "weights.bin") == _files(f"w{worker}i{i}")["weights.bin"]
    per_worker = {w: [v for v, ww, _ in sorted(got, key=lambda r: r[2]) if ww == w] for w in range(4)}
    assert all(vs == sorted(vs) for vs in per_worker.values())
    assert not [p for p in (store.root / "pose").iterdir() if p.name.startswith(".tmp-")]


def test_publish_retries_when_its_number_is_taken(store: ModelStore, monkeypatch: pytest.MonkeyPatch) -> None:
    """Where flock does not exclude (a broken network lock), the rename still cannot collide."""
    import model_store.store as store_module

    store.publish("pose", _files("a"), {})
    store.publish("pose", _files("b"), {})
    real = store_module.version_numbers
    stale = [[], [1]]  # what two listings show if two other hosts publish right after them

    def stale_listing(versions_dir: Path, dirs_only: bool = True) -> list[int]:
        return stale.pop(0) if stale and not dirs_only else real(versions_dir, dirs_only)

    monkeypatch.setattr(store_module, "version_numbers", stale_listing)
    assert store.publish("pose", _files("c"), {"tag": "c"}) == 3
    assert store.verify("pose@3")["version"] == 3 and store.read_manifest("pose@3")["tag"] == "c"
    assert store.list_versions("pose") == [1, 2, 3]


def test_concurrent_promotes_lose_no_update(store: ModelStore) -> None:
    store.publish("pose", _files("a"), {})
    store.publish("pose", _files("b"), {})
    ctx = multiprocessing.get_context("spawn")
    start = ctx.Barrier(3)
    procs = [ctx.Process(target=_promote_worker, args=(str(store.root), w, 5, start)) for w in range(3)]
    for proc in procs:
        proc.start()
    for proc in procs:
        proc.join(timeout=60)
        assert proc.exitcode == 0
    assert store.watch_token("pose")[0] == 15  # the alias counter: every promote counted
    assert sorted(store.aliases("pose")) == ["w0", "w1", "w2"]


# --------------------------------------------------------------------------- crashes

_PUBLISH_FROM_PIPE = """
import sys
from model_store import ModelStore
ModelStore(sys.argv[1]).publish("pose", {"objects.json": b"[]", "big.bin": sys.argv[2]}, {})
"""

_PUBLISH_FOREVER = """
import sys
from model_store import ModelStore
store = ModelStore(sys.argv[1])
blob = bytes(range(256)) * (8 << 12)
print("ready", flush=True)
while True:
    store.publish("pose", {"a.bin": blob, "b.bin": blob[::-1], "objects.json": b"[]"}, {"crash": True})
"""

_HOLD_LOCK = """
import sys, time
from model_store import fsio
with fsio.locked(__import__("pathlib").Path(sys.argv[1]), 5.0):
    print("locked", flush=True)
    time.sleep(60)
"""


def _assert_store_valid(store: ModelStore) -> list[int]:
    versions = store.list_versions("pose")
    assert store.list_models() == (["pose"] if versions else [])
    for version in versions:
        store.verify(f"pose@{version}")
    return versions


def test_publish_killed_while_writing_leaves_no_version(store: ModelStore, tmp_path: Path) -> None:
    assert store.publish("pose", _files("a"), {}) == 1
    fifo = tmp_path / "big.fifo"
    os.mkfifo(fifo)
    proc = subprocess.Popen([sys.executable, "-c", _PUBLISH_FROM_PIPE, str(store.root), str(fifo)], env=_env())
    try:
        with open(fifo, "wb") as pipe:  # the publisher streams this pipe into big.bin
            pipe.write(b"\x5a" * (3 << 20))
            pipe.flush()
            deadline = time.monotonic() + 20
            partial: list[Path] = []
            while not partial and time.monotonic() < deadline:
                partial = [p for p in (store.root / "pose").glob(".tmp-*/big.bin") if p.stat().st_size >= 2 << 20]
                time.sleep(0.01)
            assert partial, "the publisher never started writing big.bin"
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=10)
    finally:
        proc.kill()
    assert proc.returncode == -signal.SIGKILL
    assert _assert_store_valid(store) == [1]
    assert store.resolve("pose").version == 1
    assert store.publish("pose", _files("b"), {}) == 2
    assert _assert_store_valid(store) == [1, 2]
    stale = partial[0].parent
    assert store.gc("pose", keep=5).cleaned == [] and stale.exists()  # fresh: may be a live publisher
    assert store.gc("pose", keep=5, stale_tmp_s=0.0).cleaned == [stale.name]
    assert not stale.exists()


@pytest.mark.slow
def test_publisher_killed_at_random_times_leaves_store_valid(store: ModelStore) -> None:
    rng = np.random.default_rng(7)
    for _ in range(5):
        proc = subprocess.Popen([sys.executable, "-c", _PUBLISH_FOREVER, str(store.root)], env=_env(), stdout=subprocess.PIPE)
        try:
            assert proc.stdout is not None and proc.stdout.readline() == b"ready\n"
            time.sleep(float(rng.uniform(0.0, 0.4)))
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=10)
        finally:
            proc.kill()
            proc.stdout.close()
        before = _assert_store_valid(store)
        # A killed lock holder must not block the next writer (the kernel drops its flock).
        version = ModelStore(store.root, lock_timeout_s=5.0).publish("pose", _files("p"), {"crash": False})
        assert version == (before[-1] if before else 0) + 1
    assert len(_assert_store_valid(store)) >= 5
    interrupted = [p for p in (store.root / "pose").iterdir() if p.name.startswith(".tmp-")]
    assert interrupted, "no kill landed inside a publish: the test exercised nothing"
    assert sorted(store.gc("pose", keep=1, stale_tmp_s=0.0).cleaned) == sorted(p.name for p in interrupted)
    assert not [p for p in (store.root / "pose").iterdir() if p.name.startswith((".tmp-", ".trash-"))]


def test_lock_of_killed_holder_is_released(store: ModelStore) -> None:
    store.publish("pose", _files("a"), {})
    lock = store.root / "pose" / ".lock"
    proc = subprocess.Popen([sys.executable, "-c", _HOLD_LOCK, str(lock)], env=_env(), stdout=subprocess.PIPE)
    try:
        assert proc.stdout is not None and proc.stdout.readline() == b"locked\n"
        with pytest.raises(LockTimeout, match="another process holds it"):
            ModelStore(store.root, lock_timeout_s=0.3).promote("pose", 1, "production")
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        proc.kill()
        proc.stdout.close()
    assert ModelStore(store.root, lock_timeout_s=2.0).promote("pose", 1, "production").version == 1


# --------------------------------------------------------------------------- verification


def _flip(path: Path, offset: int, mask: int = 0xFF) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= mask
    _writable(path)
    path.write_bytes(bytes(data))


def test_published_version_is_read_only_and_verifies(store: ModelStore) -> None:
    version = store.publish("pose", _files("a"), {"metrics": {"add": 0.8}, "command": "train"})
    manifest = store.verify(f"pose@{version}")
    assert manifest["files"]["weights.bin"]["size"] == 2048
    assert manifest["metrics"] == {"add": 0.8} and manifest["format_version"] == 1
    folder = store.resolve("pose@1").path
    assert sorted(p.name for p in folder.iterdir()) == ["manifest.json", "objects.json", "weights.bin"]
    for path in [folder, *folder.iterdir()]:
        assert path.stat().st_mode & 0o222 == 0, f"{path.name} is writable"


@pytest.mark.parametrize("file_name", ["weights.bin", "objects.json"])
@pytest.mark.parametrize("damage", ["flip", "truncate", "delete"])
def test_damaged_file_fails_verification_naming_it(store: ModelStore, file_name: str, damage: str) -> None:
    store.publish("pose", _files("a"), {})
    path = store.resolve("pose").path / file_name
    if damage == "flip":
        _flip(path, path.stat().st_size // 2)
    elif damage == "truncate":
        data = path.read_bytes()
        _writable(path)
        path.write_bytes(data[:-1])
    else:
        _writable(path)
        path.unlink()
    with pytest.raises(Corrupt, match=file_name) as info:
        store.verify("pose")
    assert info.value.files == [file_name]
    with pytest.raises(Corrupt, match=file_name):
        store.read_bytes("pose", file_name)
    if file_name == "objects.json":
        with pytest.raises(Corrupt, match=file_name):
            store.read_json("pose", file_name)


def test_any_bit_flip_in_manifest_is_detected(store: ModelStore) -> None:
    store.publish("pose", _files("a"), {"metrics": {"add": 0.5}, "config": {"lr": 0.001}})
    path = store.resolve("pose").path / MANIFEST_NAME
    original = path.read_bytes()
    _writable(path)
    for offset in range(len(original)):
        for mask in (0x01, 0x2A):  # 0x2A turns a newline into a space: still valid JSON
            damaged = bytearray(original)
            damaged[offset] ^= mask
            path.write_bytes(bytes(damaged))
            with pytest.raises((Corrupt, UnsupportedFormat)) as info:
                store.verify("pose")
            if isinstance(info.value, Corrupt):
                assert info.value.files == [MANIFEST_NAME], f"offset {offset}"
    path.write_bytes(original[:-1])
    with pytest.raises(Corrupt, match="manifest.json"):
        store.verify("pose")
    path.write_bytes(original)
    store.verify("pose")


def test_unlisted_file_or_folder_fails_verification(store: ModelStore) -> None:
    store.publish("pose", _files("a"), {})
    folder = store.resolve("pose").path
    _writable(folder / "extra.bin")
    (folder / "extra.bin").write_bytes(b"x")
    (folder / "sub").mkdir()
    with pytest.raises(Corrupt, match="extra.bin: unlisted file") as info:
        store.verify("pose")
    assert info.value.files == ["extra.bin", "sub"]


def test_newer_format_version_is_refused(store: ModelStore) -> None:
    store.publish("pose", _files("a"), {})
    path = store.resolve("pose").path / MANIFEST_NAME
    manifest = json.loads(path.read_bytes())
    manifest["format_version"] = 2
    _writable(path)
    path.write_text(json.dumps(manifest))
    with pytest.raises(UnsupportedFormat, match="format_version 2.*newer"):
        store.verify("pose")


# --------------------------------------------------------------------------- refs and aliases


def test_promote_and_resolve_round_trip(store: ModelStore) -> None:
    for tag in "abc":
        store.publish("pose", _files(tag), {"tag": tag})
    assert store.aliases("pose") == {}
    assert store.promote("pose", 2, "production").version == 2
    assert store.promote("pose", "latest", "staging").version == 3
    assert store.promote("pose", "production", "canary").version == 2
    assert store.aliases("pose") == {"canary": 2, "production": 2, "staging": 3}
    assert store.resolve("pose@production").version == 2
    assert store.resolve("pose@production").path == store.root / "pose" / "versions" / "2"
    assert store.read_manifest("pose@staging")["tag"] == "c"
    assert store.resolve("pose").version == store.resolve("pose@latest").version == 3
    assert store.resolve("pose@1").ref == "pose@1"
    store.promote("pose", 3, "production")
    assert store.resolve("pose@production").version == 3
    store.remove_alias("pose", "canary")
    assert store.aliases("pose") == {"production": 3, "staging": 3}
    with pytest.raises(NotFound, match=r"no alias 'canary' \(aliases: production, staging\)"):
        store.resolve("pose@canary")
    with pytest.raises(NotFound, match=r"pose@7 not found \(versions: 1, 2, 3\)"):
        store.resolve("pose@7")
    with pytest.raises(NotFound, match="model 'other' not found"):
        store.resolve("other")
    with pytest.raises(NotFound):
        store.promote("pose", 9, "production")
    assert store.list_models() == ["pose"]


def test_promote_refuses_corrupt_version(store: ModelStore) -> None:
    store.publish("pose", _files("a"), {})
    path = store.resolve("pose").path / "weights.bin"
    _flip(path, 0)
    with pytest.raises(Corrupt, match="weights.bin"):
        store.promote("pose", 1, "production")
    assert store.aliases("pose") == {}


def test_watch_token_changes_on_promote_and_publish_only(store: ModelStore) -> None:
    store.publish("pose", _files("a"), {})
    store.publish("pose", _files("b"), {})
    token = store.watch_token("pose")
    store.resolve("pose")
    store.verify("pose@1")
    store.read_manifest("pose")
    store.aliases("pose")
    store.list_versions("pose")
    store.gc("pose", keep=5)
    assert store.watch_token("pose") == token
    store.promote("pose", 1, "production")
    assert store.watch_token("pose") != token
    token = store.watch_token("pose")
    store.promote("pose", 1, "production")  # the same target again: still an alias write
    assert store.watch_token("pose") != token
    token = store.watch_token("pose")
    store.publish("pose", _files("c"), {})
    assert store.watch_token("pose") != token
    token = store.watch_token("pose")
    store.gc("pose", keep=1)  # removes version 2: nothing a reader resolves changes
    assert store.watch_token("pose") == token


def test_gc_keeps_aliased_and_newest_versions(store: ModelStore) -> None:
    for tag in "abcdef":
        store.publish("pose", _files(tag), {})
    store.promote("pose", 2, "production")
    report = store.gc("pose", keep=2)
    assert (report.removed, report.kept) == ([1, 3, 4], [2, 5, 6])
    assert store.list_versions("pose") == [2, 5, 6]
    for version in (2, 5, 6):
        store.verify(f"pose@{version}")
    with pytest.raises(NotFound):
        store.resolve("pose@3")
    report = store.gc("pose", keep=1)
    assert (report.removed, report.kept) == ([5], [2, 6])
    assert store.resolve("pose").version == 6
    assert store.resolve("pose@production").version == 2
    assert sorted(p.name for p in (store.root / "pose").iterdir()) == [".lock", "aliases.json", "versions"]
    with pytest.raises(ValueError, match="keep must be an int >= 1"):
        store.gc("pose", keep=0)


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "ref",
    [
        "",
        "@",
        "pose@",
        "@1",
        "pose@@1",
        "pose@1@2",
        "../pose",
        "po/se",
        "po\\se",
        ".hidden",
        "a..b",
        "pose@0",
        "pose@01",
        "pose@-1",
        "pose@../x",
        "pose@lat est",
        "pose@1a",
        "x" * 200,
    ],
)
def test_bad_refs_raise_invalid_ref(store: ModelStore, ref: str) -> None:
    with pytest.raises(InvalidRef, match="invalid"):
        store.resolve(ref)


@pytest.mark.parametrize("alias", ["latest", "1", "a/b", "..", "-x", ""])
def test_bad_aliases_raise_invalid_ref(store: ModelStore, alias: str) -> None:
    store.publish("pose", _files("a"), {})
    with pytest.raises(InvalidRef):
        store.promote("pose", 1, alias)


@pytest.mark.parametrize("file_name", ["../x", "a/b", "/abs", "", ".hidden", "..", "a..b", "a b", "x\x00", "-rf", MANIFEST_NAME])
def test_bad_file_names_are_refused_before_writing(store: ModelStore, file_name: str) -> None:
    with pytest.raises(InvalidFileName):
        store.publish("pose", {"ok.bin": b"1", file_name: b"2"}, {})
    assert not (store.root / "pose").exists()


def test_bad_publish_arguments(store: ModelStore, tmp_path: Path) -> None:
    with pytest.raises(InvalidRef):
        store.publish("../evil", _files("a"), {})
    with pytest.raises(ValueError, match=r"\['files', 'version'\] are filled in by the store"):
        store.publish("pose", _files("a"), {"version": 3, "files": {}})
    with pytest.raises(ValueError, match="plain JSON"):
        store.publish("pose", _files("a"), {"metrics": {"add": float("nan")}})
    with pytest.raises(ValueError, match="nothing to publish"):
        store.publish("pose", {}, {})
    with pytest.raises(NotFound, match="does not exist"):
        store.publish("pose", {"w.bin": tmp_path / "missing.bin"}, {})
    with pytest.raises(TypeError):
        store.publish("pose", {"w.bin": 3}, {})  # type: ignore[dict-item]
    assert not (store.root / "pose").exists()
    store.publish("pose", _files("a"), {})
    with pytest.raises(InvalidFileName, match="load_tensors reads .safetensors files only"):
        store.load_tensors("pose", "objects.json")


def test_publish_from_folder_and_paths(store: ModelStore, tmp_path: Path) -> None:
    src = tmp_path / "src"
    src.mkdir()
    for name, data in _files("f").items():
        (src / name).write_bytes(data)
    assert store.publish("pose", src, {}) == 1
    assert store.publish("pose", {"weights.bin": src / "weights.bin"}, {}) == 2
    assert store.read_json("pose@1", "objects.json")[-1] == {"tag": "f"}
    assert store.read_bytes("pose@2", "weights.bin") == _files("f")["weights.bin"]
    (src / "sub").mkdir()
    with pytest.raises(InvalidFileName, match="is a folder"):
        store.publish("pose", src, {})


# --------------------------------------------------------------------------- tensors


@pytest.mark.parametrize("device", ["cpu", "cuda"])
def test_load_tensors_on_device(store: ModelStore, device: str) -> None:
    import safetensors.torch
    import torch

    if device == "cuda" and not torch.cuda.is_available():
        pytest.skip("CUDA is not available")

    gen = torch.Generator().manual_seed(3)
    saved = {"conv.weight": torch.randn(4, 3, 5, generator=gen), "ids": torch.arange(6, dtype=torch.int64)}
    store.publish("pose", {"scene_net.safetensors": safetensors.torch.save(saved), "objects.json": b"[]"}, {})
    for verify in (True, False):
        tensors = store.load_tensors("pose@latest", "scene_net.safetensors", device=device, verify=verify)
        assert sorted(tensors) == ["conv.weight", "ids"]
        for key, value in saved.items():
            assert tensors[key].device.type == device
            assert tensors[key].dtype == value.dtype
            assert torch.equal(tensors[key].cpu(), value)
    with pytest.raises(ValueError, match="invalid device"):
        store.load_tensors("pose", "scene_net.safetensors", device="tpu:x")
    for verify in (True, False):
        with pytest.raises(NotFound, match="no file 'object_net.safetensors'"):
            store.load_tensors("pose", "object_net.safetensors", verify=verify)
        with pytest.raises(InvalidFileName, match="invalid file name"):
            store.load_tensors("pose", "../scene_net.safetensors", verify=verify)


def test_load_tensors_refuses_corrupt_weights(store: ModelStore) -> None:
    import safetensors.torch
    import torch

    weights = safetensors.torch.save({"w": torch.zeros(64)})
    store.publish("pose", {"scene_net.safetensors": weights}, {})
    _flip(store.resolve("pose").path / "scene_net.safetensors", len(weights) - 3)
    with pytest.raises(Corrupt, match="scene_net.safetensors: sha256"):
        store.load_tensors("pose", "scene_net.safetensors")
    store.publish("pose", {"scene_net.safetensors": b"not safetensors at all"}, {})
    with pytest.raises(Corrupt, match="not a valid safetensors file"):
        store.load_tensors("pose@2", "scene_net.safetensors")


# --------------------------------------------------------------------------- CLI and root


def _cli(*args: str, root: Path | None = None, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    prefix = ["--root", str(root)] if root is not None else []
    return subprocess.run(
        [sys.executable, "-m", "model_store", *prefix, *args],
        capture_output=True,
        text=True,
        env=env or _env(),
        cwd=REPO,
        timeout=60,
    )


def test_default_root(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.delenv("POSE_MODEL_STORE", raising=False)
    assert default_root() == REPO / "model_store" / "bundled"
    assert ModelStore().root == default_root()
    monkeypatch.setenv("POSE_MODEL_STORE", str(tmp_path))
    assert default_root() == tmp_path
    assert _cli("where").stdout.strip() == str(REPO / "model_store" / "bundled")
    assert _cli("where", env=_env(POSE_MODEL_STORE=str(tmp_path))).stdout.strip() == str(tmp_path)


def test_cli_output_into_a_closed_pipe_is_not_an_error() -> None:
    """`python -m model_store list lmo --json | head -1`: the reader may be gone before the
    listing is written; the command still exits 0, without a traceback."""
    read_end, write_end = os.pipe()
    os.close(read_end)  # every write into the pipe now fails with EPIPE
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "model_store", "list", "lmo", "--json"],
            cwd=REPO,
            env=_env(),
            stdout=write_end,
            stderr=subprocess.PIPE,
            timeout=60,
        )
    finally:
        os.close(write_end)
    assert proc.returncode == 0 and b"Traceback" not in proc.stderr, proc.stderr


@pytest.mark.slow
def test_cli_end_to_end(tmp_path: Path) -> None:
    root = tmp_path / "store"
    src = tmp_path / "src"
    src.mkdir()
    for name, data in _files("cli").items():
        (src / name).write_bytes(data)
    (tmp_path / "manifest.json").write_text(json.dumps({"metrics": {"add": 0.75}, "command": "train x"}))

    out = _cli("--json", "publish", "pose", "--from", str(src), "--manifest", str(tmp_path / "manifest.json"), root=root)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["version"] == 1
    assert _cli("publish", "pose", "--from", str(src), "--manifest", '{"seed": 3}', root=root).returncode == 0
    assert _cli("publish", "pose", "--from", str(src), root=root).returncode == 0

    out = _cli("promote", "pose", "1", "production", "--json", root=root)
    assert json.loads(out.stdout) == {"name": "pose", "alias": "production", "version": 1}

    listing = json.loads(_cli("list", "--json", root=root).stdout)
    assert listing == [{"name": "pose", "versions": [1, 2, 3], "latest": 3, "aliases": {"production": 1}}]
    table = _cli("list", root=root).stdout.splitlines()
    assert table[0].split() == ["MODEL", "VERSIONS", "LATEST", "ALIASES"]
    assert table[1].split() == ["pose", "3", "3", "production=1"]
    versions = json.loads(_cli("list", "pose", "--json", root=root).stdout)
    assert [(r["version"], r["aliases"], r["files"]) for r in versions] == [(1, ["production"], 2), (2, [], 2), (3, ["latest"], 2)]
    text = _cli("list", "pose", root=root).stdout.splitlines()
    assert text[0].split()[:3] == ["VERSION", "CREATED_AT", "FILES"] and len(text) == 4

    shown = json.loads(_cli("show", "pose@production", "--json", root=root).stdout)
    assert shown["version"] == 1 and shown["manifest"]["metrics"] == {"add": 0.75}
    text = _cli("show", "pose@production", root=root).stdout
    assert "metrics.add" in text and "0.75" in text and "weights.bin" in text

    out = _cli("verify", "pose", "--json", root=root)
    assert out.returncode == 0 and json.loads(out.stdout)["ok"] is True
    assert _cli("verify", "pose@1", root=root).stdout.startswith("OK pose@1: 2 files")

    out = _cli("--json", "gc", "pose", "--keep", "1", root=root)
    assert json.loads(out.stdout)["removed"] == [2]
    assert ModelStore(root).list_versions("pose") == [1, 3]

    weights = ModelStore(root).resolve("pose@3").path / "weights.bin"
    _flip(weights, 10)
    out = _cli("verify", "pose@3", root=root)
    assert out.returncode == 1 and out.stdout == ""
    assert len(out.stderr.splitlines()) == 1 and out.stderr.startswith("error: pose@3 is corrupt: weights.bin")
    out = _cli("--json", "verify", "pose@3", root=root)
    assert out.returncode == 1 and list(json.loads(out.stdout)["problems"]) == ["weights.bin"]
    assert _cli("promote", "pose", "3", "staging", root=root).returncode == 1

    for args in (
        ["show", "nope"],
        ["show", "pose@9"],
        ["show", "../x"],
        ["promote", "pose", "1", "latest"],
        ["publish", "pose", "--from", str(tmp_path / "missing")],
        ["gc", "pose", "--keep", "0"],
    ):
        out = _cli(*args, root=root)
        assert out.returncode == 1, args
        assert len(out.stderr.splitlines()) == 1 and out.stderr.startswith("error: "), (args, out.stderr)
    assert _cli("frobnicate", root=root).returncode == 2
