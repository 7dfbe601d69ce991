"""A real S3 server for the tests: moto's standalone server on 127.0.0.1 (a free port), one per process.

`start_server` starts it once and creates the bucket `BUCKET`; `s3_environment` also points the
usual AWS variables at it (``AWS_ENDPOINT_URL``, dummy credentials, a region) for a block, so that
code under test, and processes it starts, find it the way they would find MinIO or AWS S3.
"""

from __future__ import annotations

import atexit
import contextlib
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import pytest

BUCKET = "models"
_ENV = {"AWS_ACCESS_KEY_ID": "test", "AWS_SECRET_ACCESS_KEY": "test", "AWS_DEFAULT_REGION": "us-east-1"}


@dataclass(frozen=True)
class S3Server:
    """The running server: `url` (its endpoint) and a `client()` to reach it directly."""

    url: str

    def client(self) -> Any:
        import boto3

        return boto3.client("s3", endpoint_url=self.url, region_name="us-east-1", aws_access_key_id="test", aws_secret_access_key="test")


_server: S3Server | None = None


def start_server() -> S3Server:
    """Start the process's moto server (once) with the bucket `BUCKET`; stopped at exit."""
    global _server
    if _server is None:
        from moto.server import ThreadedMotoServer

        logging.getLogger("werkzeug").setLevel(logging.ERROR)  # one line per request otherwise
        moto = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
        moto.start()
        host, port = moto.get_host_and_port()
        atexit.register(moto.stop)
        _server = S3Server(f"http://{host}:{port}")
        _server.client().create_bucket(Bucket=BUCKET)
    return _server


@contextlib.contextmanager
def s3_environment() -> Iterator[S3Server]:
    """The server, with the AWS variables pointing at it until the block ends (a test module's fixture)."""
    server = start_server()
    with pytest.MonkeyPatch.context() as patch:
        for key, value in {**_ENV, "AWS_ENDPOINT_URL": server.url}.items():
            patch.setenv(key, value)
        for key in ("AWS_PROFILE", "AWS_ENDPOINT_URL_S3"):
            patch.delenv(key, raising=False)
        yield server


__all__ = ["BUCKET", "S3Server", "s3_environment", "start_server"]
