"""A local cache of versions from a remote (``s3://``) model store, verified before they are used.

The service resolves and watches the remote store (one GET of ``aliases.json`` and one LIST per
poll) but loads weights from local disk: `localize` downloads a version into a local folder store
and returns that store and version. The cache is a plain `ModelStore` per remote root::

    $POSE_MODEL_CACHE/<sha256(remote root)[:16]>/<model>/versions/<n>/...

- A version already cached with the same manifest is reused (after `verify`: a damaged cached file
  is downloaded again). A file whose sha256 some cached version already holds is copied locally
  instead of downloaded (versions that share their networks download them once).
- Every downloaded file is checked against the remote manifest as it is read, then written by
  `ModelStore.import_version` (staged, renamed into place): a failed or corrupt download leaves no
  cached version, raises `ModelStoreError`, and the service keeps serving its old model.
- The cache keeps the version last localized (alias ``served``) and the newest `KEEP` others.

Local stores pass through unchanged.
"""

from __future__ import annotations

import hashlib
import logging
import os
import time
from pathlib import Path

from model_store import Corrupt, ModelStore, ModelStoreError, NotFound, ResolvedVersion
from model_store.manifest import canonical_json
from model_store.objstore import ObjectStore
from service.logging import log_fields

__all__ = ["CACHE_ENV", "KEEP", "cache_store", "default_cache_dir", "localize"]

log = logging.getLogger("service.model_cache")

CACHE_ENV = "POSE_MODEL_CACHE"
KEEP = 2
SERVED_ALIAS = "served"


def default_cache_dir() -> Path:
    """``$POSE_MODEL_CACHE``, else ``$XDG_CACHE_HOME/fcgf6d-models`` (``~/.cache/fcgf6d-models``)."""
    env = os.environ.get(CACHE_ENV)
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "fcgf6d-models"


def cache_store(remote: ModelStore, cache_dir: Path | None = None) -> ModelStore:
    """The local folder store that caches `remote` (one per remote root, so numbers never mix)."""
    digest = hashlib.sha256(str(remote.root).encode()).hexdigest()[:16]
    return ModelStore((cache_dir or default_cache_dir()) / digest)


def _cached_files(cache: ModelStore, name: str) -> dict[str, tuple[ResolvedVersion, str]]:
    """sha256 -> (cached version, file name) for every file of every cached version of `name`."""
    found: dict[str, tuple[ResolvedVersion, str]] = {}
    if name not in cache.list_models():
        return found
    for version in cache.list_versions(name):
        try:
            resolved = cache.resolve(f"{name}@{version}")
            for file_name, spec in cache.read_manifest(resolved)["files"].items():
                found.setdefault(spec["sha256"], (resolved, file_name))
        except ModelStoreError:  # a damaged cached version is simply not a source
            continue
    return found


def _reuse(cache: ModelStore, name: str, version: int, manifest: dict) -> ResolvedVersion | None:
    """The cached `name@version` when it has this manifest and verifies; a bad one is removed."""
    try:
        resolved = cache.resolve(f"{name}@{version}")
    except NotFound:
        return None
    try:
        if cache.verify(resolved) == manifest:
            return resolved
        problem = "another manifest"
    except ModelStoreError as exc:
        problem = str(exc)
    log.warning("cached version dropped", extra=log_fields(version=resolved.ref, error=problem))
    from model_store import fsio

    fsio.remove_tree(resolved.path)  # a cache entry, never a store of record
    return None


def localize(store: ModelStore, resolved: ResolvedVersion, cache_dir: Path | None = None) -> tuple[ModelStore, ResolvedVersion]:
    """The store and version to load `resolved` from: itself when local, else a verified local copy.

    Raises:
        ModelStoreError: the remote version is missing, unreadable or corrupt (nothing is cached then).
    """
    if not isinstance(store, ObjectStore):
        return store, resolved
    cache = cache_store(store, cache_dir)
    name, version = resolved.name, resolved.version
    manifest = store.read_manifest(resolved)
    cached = _reuse(cache, name, version, manifest)
    if cached is None:
        start = time.perf_counter()
        have = _cached_files(cache, name)
        files: dict[str, bytes] = {}
        downloaded = 0
        for file_name, spec in manifest["files"].items():
            local = have.get(spec["sha256"])
            if local is not None:
                try:
                    files[file_name] = cache.read_bytes(local[0], local[1])
                    continue
                except ModelStoreError:
                    pass  # damaged since: download it
            files[file_name] = store.read_bytes(resolved, file_name)  # checked against the manifest
            downloaded += len(files[file_name])
        try:
            cache.import_version(name, version, canonical_json(manifest), files)
        except Corrupt:
            raise
        except ModelStoreError:
            if _reuse(cache, name, version, manifest) is None:  # another process cached it meanwhile?
                raise
        cached = cache.resolve(f"{name}@{version}")
        log.info(
            "model version cached",
            extra=log_fields(
                version=resolved.ref,
                store=str(store.root),
                cache=str(cache.root),
                downloaded_bytes=downloaded,
                ms=round((time.perf_counter() - start) * 1e3, 1),
            ),
        )
    cache.promote(name, version, SERVED_ALIAS, verify=False)  # verified by _reuse or just written
    cache.gc(name, keep=KEEP)
    return cache, cached
