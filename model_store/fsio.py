"""Durable, atomic file-system primitives used by the store.

Everything here is safe on a volume shared by several processes and hosts: writes go to a
fresh name (``O_EXCL``), are fsynced, then renamed into place and the directory fsynced; the
only lock is ``fcntl.flock`` on a lock file (released by the kernel when the holder dies),
with a per-process `threading.Lock` in front of it because some network file systems
emulate flock with per-process POSIX locks that do not exclude threads of one process.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import shutil
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from .errors import LockTimeout

CHUNK_BYTES = 1 << 20
READ_ONLY_FILE = 0o444
READ_ONLY_DIR = 0o555

_thread_locks: dict[str, threading.Lock] = {}
_thread_locks_guard = threading.Lock()


def fsync_dir(path: Path) -> None:
    """Flush a directory's entries (new, renamed or removed names) to stable storage."""
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _open_exclusive(path: Path) -> int:
    return os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o644)


def write_new_file(path: Path, data: bytes) -> tuple[str, int]:
    """Create `path` (must not exist), write `data`, fsync; return (sha256 hex, size in bytes)."""
    fd = _open_exclusive(path)
    with os.fdopen(fd, "wb") as out:
        out.write(data)
        out.flush()
        os.fsync(out.fileno())
    return hashlib.sha256(data).hexdigest(), len(data)


def copy_new_file(src: Path, dst: Path) -> tuple[str, int]:
    """Stream `src` into a new file `dst`, hashing what is written; fsync.

    `src` may be anything readable (a regular file, a pipe). Returns (sha256 hex, size).
    """
    digest = hashlib.sha256()
    size = 0
    with open(src, "rb") as inp, os.fdopen(_open_exclusive(dst), "wb") as out:
        while chunk := inp.read(CHUNK_BYTES):
            digest.update(chunk)
            out.write(chunk)
            size += len(chunk)
        out.flush()
        os.fsync(out.fileno())
    return digest.hexdigest(), size


def sha256_file(path: Path) -> tuple[str, int]:
    """Return (sha256 hex, size in bytes) of a file, read in 1 MiB chunks."""
    digest = hashlib.sha256()
    size = 0
    with open(path, "rb") as inp:
        while chunk := inp.read(CHUNK_BYTES):
            digest.update(chunk)
            size += len(chunk)
    return digest.hexdigest(), size


def write_json_atomic(path: Path, obj: Any) -> None:
    """Replace `path` by the JSON of `obj` atomically: tmp file, fsync, rename, fsync dir.

    Readers see either the old or the new content, never a mix, also after a crash.
    """
    data = (json.dumps(obj, indent=2, sort_keys=True, allow_nan=False) + "\n").encode()
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex}")
    try:
        write_new_file(tmp, data)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    fsync_dir(path.parent)


def is_rename_collision(exc: OSError) -> bool:
    """Whether `os.rename` of a directory failed because the target already exists."""
    return exc.errno in (errno.EEXIST, errno.ENOTEMPTY)


def _thread_lock(path: Path) -> threading.Lock:
    key = os.path.abspath(path)
    with _thread_locks_guard:
        return _thread_locks.setdefault(key, threading.Lock())


@contextlib.contextmanager
def locked(lock_path: Path, timeout_s: float) -> Iterator[None]:
    """Hold an exclusive lock on `lock_path` (created if missing) for the `with` body.

    Raises:
        LockTimeout: not acquired within `timeout_s` seconds.
    """
    thread_lock = _thread_lock(lock_path)
    deadline = time.monotonic() + timeout_s
    if not thread_lock.acquire(timeout=max(timeout_s, 0.0)):
        raise LockTimeout(f"could not lock {lock_path} within {timeout_s:g} s (held in this process)")
    try:
        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o644)
        try:
            delay = 0.001
            while True:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if time.monotonic() >= deadline:
                        raise LockTimeout(f"could not lock {lock_path} within {timeout_s:g} s (another process holds it)") from None
                    time.sleep(delay)
                    delay = min(delay * 2, 0.05)
            try:
                yield
            finally:
                fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)
    finally:
        thread_lock.release()


def newest_mtime(path: Path) -> float:
    """Latest modification time (s since epoch) of a file, or of a directory and its entries."""
    newest = path.stat().st_mtime
    if not path.is_dir():
        return newest
    for entry in os.scandir(path):
        with contextlib.suppress(FileNotFoundError):
            newest = max(newest, entry.stat(follow_symlinks=False).st_mtime)
    return newest


def remove_tree(path: Path) -> None:
    """Delete a directory tree whose files and directories may be read-only."""
    # Read-only directories (versions are published 0o555) must be writable to unlink in them.
    for dirpath, _, _ in os.walk(path):
        os.chmod(dirpath, 0o755)
    shutil.rmtree(path)
