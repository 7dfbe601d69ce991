"""Storage backends: the few key/value operations a store needs from where its bytes live.

A key is a ``/``-separated path relative to the store root (``lmo/versions/3/manifest.json``).
Two implementations:

- `LocalBackend`: a folder. Conditional create is ``O_EXCL`` + ``link`` (atomic, never replaces),
  replace is write-to-temp + ``rename``, compare-and-swap runs under ``flock``.
- `model_store.s3.S3Backend`: S3-compatible object storage (AWS S3, MinIO, Ceph RGW) through boto3.
  Conditional create is ``PutObject`` with ``If-None-Match: *``, compare-and-swap is
  ``If-Match: <ETag>``.

`model_store.objstore.ObjectStore` builds versions, aliases and verification on any backend; the
default folder store (`model_store.store.ModelStore` on a path) keeps its rename + flock code.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

from . import fsio

S3_SCHEME = "s3://"
# A root given as a pathlib.Path collapses "s3://b/p" to "s3:/b/p"; both spell the same bucket.
_S3_RE = re.compile(r"s3:/+(?P<bucket>[a-z0-9][a-z0-9.-]{1,61}[a-z0-9])(?:/(?P<prefix>.*))?")


@dataclass(frozen=True)
class KeyInfo:
    """One stored object: its key (relative to the store root), size in bytes, mtime (s since epoch)."""

    key: str
    size: int
    mtime: float


@runtime_checkable
class StorageBackend(Protocol):
    """What a store needs from its storage. Missing keys raise `FileNotFoundError`."""

    def describe(self) -> str:
        """Where the store lives, for messages (``/srv/models``, ``s3://bucket/prefix``)."""
        ...

    def read_bytes(self, key: str) -> bytes:
        """The whole content of `key`."""
        ...

    def read_tagged(self, key: str) -> tuple[bytes, str]:
        """(content, tag): the tag changes with every write and is what `write_bytes(if_match=)` takes."""
        ...

    def write_bytes(self, key: str, data: bytes, *, if_absent: bool = False, if_match: str | None = None) -> bool:
        """Store `data` at `key`, atomically (readers see the old or the new bytes).

        if_absent: only create (False, nothing written, when `key` exists).
        if_match: only replace the content that `read_tagged` returned with this tag (False otherwise).
        """
        ...

    def upload_file(self, key: str, path: Path) -> None:
        """Store the content of the local file `path` at `key` (streamed)."""
        ...

    def download_file(self, key: str, path: Path) -> None:
        """Write the content of `key` into the new local file `path` (streamed)."""
        ...

    def copy(self, src_key: str, dst_key: str) -> None:
        """Copy one object inside the store (server-side where the storage can)."""
        ...

    def sha256(self, key: str) -> tuple[str, int]:
        """(sha256 hex, size in bytes) of the content of `key`, streamed."""
        ...

    def list_children(self, prefix: str) -> list[str]:
        """Names directly under the folder `prefix` (``""`` = the root), sorted, without a trailing ``/``."""
        ...

    def list_keys(self, prefix: str) -> list[KeyInfo]:
        """Every object under the folder `prefix`, recursively, sorted by key."""
        ...

    def exists(self, key: str) -> bool:
        """Whether `key` holds an object."""
        ...

    def delete(self, keys: list[str]) -> None:
        """Delete these objects (missing ones are fine)."""
        ...


def is_s3_uri(root: object) -> bool:
    """Whether a store root names S3 storage (``s3://bucket/prefix``, also as a collapsed Path)."""
    return root is not None and os.fspath(root).startswith("s3:/")  # type: ignore[call-overload]


def parse_s3_uri(root: str | os.PathLike[str]) -> tuple[str, str]:
    """``s3://bucket/prefix`` -> (bucket, prefix without slashes at either end; may be ``""``).

    Raises:
        ValueError: not an s3 URI with a valid bucket name.
    """
    text = os.fspath(root)
    match = _S3_RE.fullmatch(text)
    if match is None:
        raise ValueError(f"invalid S3 store root {text!r}: expected s3://BUCKET[/PREFIX] (bucket: 3-63 of [a-z0-9.-])")
    return match["bucket"], (match["prefix"] or "").strip("/")


def check_key(key: str) -> str:
    """Return `key` if it is a relative ``/``-path without empty, ``.`` or ``..`` parts, else raise ValueError."""
    parts = key.split("/")
    if not key or any(p in ("", ".", "..") for p in parts):
        raise ValueError(f"invalid storage key {key!r}")
    return key


class LocalBackend:
    """`StorageBackend` on a local (or shared) folder. Tags are sha256 digests of the content."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)

    def describe(self) -> str:
        return str(self.root)

    def _path(self, key: str) -> Path:
        return self.root / check_key(key)

    def read_bytes(self, key: str) -> bytes:
        return self._path(key).read_bytes()

    def read_tagged(self, key: str) -> tuple[bytes, str]:
        data = self.read_bytes(key)
        return data, hashlib.sha256(data).hexdigest()

    def write_bytes(self, key: str, data: bytes, *, if_absent: bool = False, if_match: str | None = None) -> bool:
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex}")
        fsio.write_new_file(tmp, data)
        try:
            if if_absent:
                try:
                    os.link(tmp, path)  # atomic and never replaces: the file-system If-None-Match
                except FileExistsError:
                    return False
                return True
            if if_match is not None:
                # flock the folder so that read-compare-rename is one step for every writer.
                with fsio.locked(path.parent / ".lock", 30.0):
                    try:
                        current = hashlib.sha256(path.read_bytes()).hexdigest()
                    except FileNotFoundError:
                        return False
                    if current != if_match:
                        return False
                    os.replace(tmp, path)
                    return True
            os.replace(tmp, path)
            return True
        finally:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            fsio.fsync_dir(path.parent)

    def upload_file(self, key: str, path: Path) -> None:
        target = self._path(key)
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(f".{target.name}.tmp-{uuid.uuid4().hex}")
        fsio.copy_new_file(Path(path), tmp)
        os.replace(tmp, target)

    def download_file(self, key: str, path: Path) -> None:
        fsio.copy_new_file(self._path(key), Path(path))

    def copy(self, src_key: str, dst_key: str) -> None:
        self.upload_file(dst_key, self._path(src_key))

    def sha256(self, key: str) -> tuple[str, int]:
        return fsio.sha256_file(self._path(key))

    def list_children(self, prefix: str) -> list[str]:
        folder = self._path(prefix) if prefix else self.root
        try:
            return sorted(os.listdir(folder))
        except (FileNotFoundError, NotADirectoryError):
            return []

    def list_keys(self, prefix: str) -> list[KeyInfo]:
        folder = self._path(prefix) if prefix else self.root
        found = []
        for dirpath, _, filenames in os.walk(folder):
            for filename in filenames:
                path = Path(dirpath) / filename
                with contextlib.suppress(FileNotFoundError):
                    st = path.stat()
                    found.append(KeyInfo(path.relative_to(self.root).as_posix(), st.st_size, st.st_mtime))
        return sorted(found, key=lambda k: k.key)

    def exists(self, key: str) -> bool:
        return self._path(key).is_file()

    def delete(self, keys: list[str]) -> None:
        for key in keys:
            path = self._path(key)
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
            # Folders exist only as key prefixes do: drop the ones this left empty.
            for parent in path.parents:
                if parent == self.root or not parent.is_relative_to(self.root):
                    break
                try:
                    parent.rmdir()
                except OSError:  # not empty (or gone): the folders above are not empty either
                    break
