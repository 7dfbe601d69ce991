"""Loading a model version from the store: resolve -> verify -> manifest -> tensors -> bundle -> warm-up.

Everything here is blocking (file reads, hashing, torch): the service calls it in a worker
thread, beside the version that keeps serving.
"""

from __future__ import annotations

import datetime as dt
import logging
import time
from dataclasses import dataclass
from typing import Any

import torch

from fcgf6d.bundle import ModelBundle, load_bundle_from_store
from fcgf6d.estimator import EstimatorConfig, PoseEstimator
from fcgf6d.probes import PROBES_JSON, PROBES_TENSORS, Probe, read_probes
from model_store import LATEST, ModelStore, NotFound, ResolvedVersion, parse_ref
from service.logging import log_fields
from service.model_cache import localize
from service.warmup import warm_up

__all__ = ["LoadedModel", "Uncalibrated", "is_calibrated", "load_model", "resolve_device", "resolve_served"]

log = logging.getLogger("service.loader")


class Uncalibrated(ValueError):
    """The version has no calibrated confidence and the service was not told to serve it anyway."""


def is_calibrated(manifest: dict[str, Any]) -> bool:
    """Whether the manifest holds a fitted confidence section (`training.calibrate`)."""
    section = manifest.get("confidence")
    return isinstance(section, dict) and isinstance(section.get("model"), dict)


@dataclass(frozen=True)
class LoadedModel:
    """A verified, loaded and warmed-up version with its estimator (immutable; swapped whole).

    ref: the reference the service serves (e.g. "lmo@production").
    resolved: the concrete version it resolved to.
    """

    bundle: ModelBundle
    estimator: PoseEstimator
    ref: str
    resolved: ResolvedVersion
    loaded_at: str
    load_ms: float
    warmup_ms: float

    @property
    def name(self) -> str:
        return self.bundle.name

    @property
    def version(self) -> str:
        return self.bundle.version

    @property
    def manifest(self) -> dict[str, Any]:
        return self.bundle.manifest

    @property
    def calibrated(self) -> bool:
        return is_calibrated(self.bundle.manifest)


def resolve_device(setting: str) -> torch.device:
    """`auto` -> cuda when available else cpu; `cuda[:N]` must be available.

    Raises:
        ValueError: CUDA asked for but not available.
    """
    if setting == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(setting)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {setting!r} requested but CUDA is not available (use --device cpu or auto)")
    return device


def resolve_served(store: ModelStore, ref: str, fallback_latest: bool) -> tuple[ResolvedVersion, str]:
    """Resolve the served reference; when its alias does not exist and `fallback_latest`, use NAME@latest
    (an alias that exists but names a missing version raises NotFound).

    Returns:
        (the version, a note saying how it was chosen, e.g. "lmo@production -> 3").

    Raises:
        NotFound: no such model / version (or no alias and no fallback).
    """
    try:
        resolved = store.resolve(ref)
        return resolved, f"{ref} -> {resolved.version}"
    except NotFound as exc:
        parsed = parse_ref(ref)
        is_alias = isinstance(parsed.selector, str) and parsed.selector != LATEST
        if not (fallback_latest and is_alias):
            raise
        # Only a missing alias falls back; an alias that points at a missing version is an
        # error (the current model keeps serving), never a silent switch to an unpromoted latest.
        try:
            dangling = parsed.selector in store.aliases(parsed.name)
        except NotFound:  # no such model at all: resolving latest below says so
            dangling = False
        if dangling:
            raise exc
        resolved = store.resolve(f"{parsed.name}@{LATEST}")
        return resolved, f"{ref} -> {resolved.version} (fallback to latest: {exc})"


def _probes(store: ModelStore, resolved: ResolvedVersion, manifest: dict[str, Any]) -> tuple[list[Probe], int]:
    """The version's probe poses (none for versions published before them), read after verify."""
    if not (manifest.get("probes") or {}).get("count"):
        return [], 0
    tensors = store.load_tensors(resolved, PROBES_TENSORS, "cpu", verify=False)
    return read_probes(tensors, store.read_json(resolved, PROBES_JSON, verify=False))


def load_model(
    store: ModelStore,
    resolved: ResolvedVersion,
    ref: str,
    device: torch.device,
    estimator_cfg: EstimatorConfig,
    warmup: bool = True,
    allow_uncalibrated: bool = False,
) -> LoadedModel:
    """Verify every file of `resolved`, build its bundle on `device` and warm it up.

    Raises:
        Uncalibrated: the version has no confidence section and not `allow_uncalibrated`.
        model_store.ModelStoreError: missing or corrupt files (verify runs first, so nothing
            unverified is parsed); ValueError: tensors that do not fit the manifest's network;
            WarmupError or any estimator error: the version does not run.
    """
    start = time.perf_counter()
    try:
        # An s3:// store: download and verify into the local cache; the served ref stays `resolved`.
        source_store, source = localize(store, resolved)
        bundle = load_bundle_from_store(source_store, source, device)
        probes, min_agreeing = _probes(source_store, source, bundle.manifest)
    except ValueError as exc:
        raise ValueError(f"{resolved.ref}: {exc}") from exc
    if not allow_uncalibrated and not is_calibrated(bundle.manifest):
        raise Uncalibrated(
            f"{resolved.ref} has no calibrated confidence (no 'confidence' section in its manifest), so its "
            "confidences mean nothing; calibrate it (python -m training.onboard, or training.calibrate + "
            "training.publish --confidence), or serve it anyway with --allow-uncalibrated (POSE_ALLOW_UNCALIBRATED=true)"
        )
    estimator = PoseEstimator(bundle, estimator_cfg)
    warmup_ms = warm_up(estimator, probes=probes, min_agreeing=min_agreeing) if warmup else 0.0
    load_ms = (time.perf_counter() - start) * 1e3
    log.info(
        "model loaded",
        extra=log_fields(
            model=bundle.name,
            version=bundle.version,
            device=str(device),
            objects=len(bundle.objects),
            load_ms=round(load_ms, 1),
            warmup_ms=round(warmup_ms, 1),
        ),
    )
    return LoadedModel(
        bundle=bundle,
        estimator=estimator,
        ref=ref,
        resolved=resolved,
        loaded_at=dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        load_ms=load_ms,
        warmup_ms=warmup_ms,
    )
