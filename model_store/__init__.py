"""Versioned model store: how training hands checkpoints to the service.

A store is a folder (local, or a volume shared by several service replicas) or an S3 bucket
prefix (``s3://bucket/prefix``, see `model_store.objstore`) holding
``<model>/versions/<n>/`` (immutable: a manifest plus safetensors/JSON files) and
``<model>/aliases.json`` (``production`` -> 3, ...). It knows only files and manifests.

    store = ModelStore()                      # $POSE_MODEL_STORE or the bundled store
    n = store.publish("lmo", {"scene_net.safetensors": path, ...}, {"config": {...}})
    store.promote("lmo", n, "production")
    version = store.resolve("lmo@production")
    manifest = store.verify(version)
    tensors = store.load_tensors(version, "scene_net.safetensors", "cuda", verify=False)

Importing this package does not import torch (only `ModelStore.load_tensors` does).
"""

from .errors import (
    Corrupt,
    InvalidFileName,
    InvalidRef,
    LockTimeout,
    ModelStoreError,
    NotFound,
    StorageUnavailable,
    UnsupportedFormat,
)
from .manifest import FORMAT_VERSION, STORE_KEYS
from .names import LATEST, MANIFEST_NAME, parse_ref
from .layout import ENV_ROOT, GcReport, ResolvedVersion, default_root
from .store import ModelStore

__all__ = [
    "ENV_ROOT",
    "FORMAT_VERSION",
    "LATEST",
    "MANIFEST_NAME",
    "STORE_KEYS",
    "Corrupt",
    "GcReport",
    "InvalidFileName",
    "InvalidRef",
    "LockTimeout",
    "ModelStore",
    "ModelStoreError",
    "NotFound",
    "ResolvedVersion",
    "StorageUnavailable",
    "UnsupportedFormat",
    "default_root",
    "parse_ref",
]
