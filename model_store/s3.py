"""`S3Backend`: a `StorageBackend` on S3-compatible object storage (AWS S3, MinIO, Ceph RGW).

All HTTP, signing, retries and multipart transfers are boto3's. Credentials, region and endpoint
come the usual AWS way: ``AWS_ACCESS_KEY_ID`` / ``AWS_SECRET_ACCESS_KEY``, ``AWS_PROFILE``,
``AWS_REGION`` and ``AWS_ENDPOINT_URL`` (or ``AWS_ENDPOINT_URL_S3``) for MinIO and other servers.

Conditional writes (S3 since 2024, MinIO, moto): ``If-None-Match: *`` creates only when the key
is absent, ``If-Match: <ETag>`` replaces only the version that was read. A refused one answers
412 PreconditionFailed (or 409 ConditionalRequestConflict while another write to the key is in
flight); both come back as False. Every other failure (credentials, permissions, no bucket, no
network) raises `StorageUnavailable`, a `ModelStoreError`, so a service keeps serving through it.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

from .backend import KeyInfo, check_key, parse_s3_uri
from .errors import StorageUnavailable
from .fsio import CHUNK_BYTES

__all__ = ["S3Backend", "client_errors"]

_REFUSED = {"PreconditionFailed", "ConditionalRequestConflict", "412", "409"}
_MISSING = {"NoSuchKey", "404", "NotFound"}  # head_object answers a bare "404"
CONNECT_TIMEOUT_S = 5.0  # per attempt
READ_TIMEOUT_S = 15.0  # per socket read (a whole download may take longer)


def client_errors() -> tuple[type[Exception], ...]:
    """The exception classes boto3 raises (refused requests, unreachable endpoints, no credentials); () without boto3."""
    try:
        from botocore.exceptions import BotoCoreError, ClientError
    except ImportError:
        return ()
    return (BotoCoreError, ClientError)


class _Refused(Exception):
    """A conditional write was refused (412, or 409 while another write to the key is in flight)."""


def _code(exc: Exception) -> str:
    response = getattr(exc, "response", None) or {}
    return str(response.get("Error", {}).get("Code", ""))


class S3Backend:
    """Objects under ``s3://bucket/prefix``. The bucket must exist (only `create_bucket` makes one).

    Args:
        root: ``s3://bucket/prefix``.
        client: a boto3 S3 client; by default one from the environment (see the module docstring).
    """

    def __init__(self, root: str | os.PathLike[str], client: Any = None) -> None:
        self.bucket, self.prefix = parse_s3_uri(root)
        if client is None:
            try:
                import boto3
                from botocore.config import Config
            except ImportError:
                raise ImportError("an s3:// model store needs boto3: pip install 'fcgf6d-pose[s3]'") from None
            # Adaptive retries ride out a busy MinIO; boto3 reads endpoint and credentials itself.
            # Its default 60 s connect and read timeouts, times 5 attempts, let a stopped endpoint
            # hold a call for 10 minutes: a socket read that stalls fails in 15 s instead.
            config = Config(connect_timeout=CONNECT_TIMEOUT_S, read_timeout=READ_TIMEOUT_S, retries={"max_attempts": 5, "mode": "adaptive"})
            client = boto3.client("s3", config=config)
        self.client = client

    def create_bucket(self) -> bool:
        """Create the bucket when it does not exist (for a fresh MinIO); True when it was created."""
        try:
            self.client.head_bucket(Bucket=self.bucket)
            return False
        except client_errors() as exc:
            if _code(exc) not in _MISSING and _code(exc) != "NoSuchBucket":
                raise StorageUnavailable(f"s3://{self.bucket}: {exc}") from None
        self._call("create_bucket", "", Bucket=self.bucket)
        return True

    def describe(self) -> str:
        return f"s3://{self.bucket}/{self.prefix}".rstrip("/")

    def _key(self, key: str) -> str:
        check_key(key)
        return f"{self.prefix}/{key}" if self.prefix else key

    def _folder(self, prefix: str) -> str:
        base = self._key(prefix) if prefix else self.prefix
        return f"{base}/" if base else ""

    def _call(self, method: str, key: str, **kwargs: Any) -> Any:
        """One client call; a missing key -> FileNotFoundError, any other failure -> StorageUnavailable."""
        try:
            return getattr(self.client, method)(**kwargs)
        except client_errors() as exc:
            if _code(exc) in _MISSING:
                raise FileNotFoundError(f"{self.describe()}/{key}") from None
            if _code(exc) in _REFUSED:
                raise _Refused() from None
            raise StorageUnavailable(f"{self.describe()}: {method} {key or '/'} failed: {exc}") from None

    def read_tagged(self, key: str) -> tuple[bytes, str]:
        answer = self._call("get_object", key, Bucket=self.bucket, Key=self._key(key))
        return answer["Body"].read(), answer["ETag"]

    def read_bytes(self, key: str) -> bytes:
        return self.read_tagged(key)[0]

    def write_bytes(self, key: str, data: bytes, *, if_absent: bool = False, if_match: str | None = None) -> bool:
        extra: dict[str, str] = {}
        if if_absent:
            extra["IfNoneMatch"] = "*"
        elif if_match is not None:
            extra["IfMatch"] = if_match
        try:
            self._call("put_object", key, Bucket=self.bucket, Key=self._key(key), Body=bytes(data), **extra)
        except (_Refused, FileNotFoundError):  # If-Match on a key deleted meanwhile answers 404
            if not extra:
                raise
            return False
        return True

    def upload_file(self, key: str, path: Path) -> None:
        self._call("upload_file", key, Filename=str(path), Bucket=self.bucket, Key=self._key(key))

    def download_file(self, key: str, path: Path) -> None:
        if Path(path).exists():
            raise FileExistsError(f"{path} exists")
        self._call("download_file", key, Bucket=self.bucket, Key=self._key(key), Filename=str(path))

    def copy(self, src_key: str, dst_key: str) -> None:
        source = {"Bucket": self.bucket, "Key": self._key(src_key)}
        self._call("copy", src_key, CopySource=source, Bucket=self.bucket, Key=self._key(dst_key))

    def sha256(self, key: str) -> tuple[str, int]:
        body = self._call("get_object", key, Bucket=self.bucket, Key=self._key(key))["Body"]
        digest, size = hashlib.sha256(), 0
        for chunk in body.iter_chunks(CHUNK_BYTES):
            digest.update(chunk)
            size += len(chunk)
        return digest.hexdigest(), size

    def _pages(self, folder: str, **kwargs: Any) -> list[dict[str, Any]]:
        try:
            return list(self.client.get_paginator("list_objects_v2").paginate(Bucket=self.bucket, Prefix=folder, **kwargs))
        except client_errors() as exc:
            raise StorageUnavailable(f"{self.describe()}: listing {folder or '/'} failed: {exc}") from None

    def list_children(self, prefix: str) -> list[str]:
        folder = self._folder(prefix)
        names: set[str] = set()
        for page in self._pages(folder, Delimiter="/"):
            names.update(p["Prefix"][len(folder) :].rstrip("/") for p in page.get("CommonPrefixes", []))
            names.update(o["Key"][len(folder) :] for o in page.get("Contents", []))
        return sorted(n for n in names if n)

    def list_keys(self, prefix: str) -> list[KeyInfo]:
        strip = len(self.prefix) + 1 if self.prefix else 0
        found = [
            KeyInfo(obj["Key"][strip:], int(obj["Size"]), obj["LastModified"].timestamp())
            for page in self._pages(self._folder(prefix))
            for obj in page.get("Contents", [])
        ]
        return sorted(found, key=lambda k: k.key)

    def exists(self, key: str) -> bool:
        try:
            self._call("head_object", key, Bucket=self.bucket, Key=self._key(key))
        except FileNotFoundError:
            return False
        return True

    def delete(self, keys: list[str]) -> None:
        full = [self._key(k) for k in keys]
        for start in range(0, len(full), 1000):  # DeleteObjects takes at most 1000 keys
            batch = [{"Key": k} for k in full[start : start + 1000]]
            self._call("delete_objects", keys[start], Bucket=self.bucket, Delete={"Objects": batch, "Quiet": True})
