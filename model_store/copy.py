"""Copy every version and alias of one store into another (folder <-> bucket, bucket <-> bucket).

``python -m model_store copy model_store/bundled s3://models/store``. Version numbers and manifests
are kept byte for byte (aliases refer to numbers), so a copy verifies in the target exactly as in the
source. Each source file is verified as it is read; a version already in the target with the same
manifest is skipped (a second run copies only what is new), one with a different manifest is a conflict.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .errors import ModelStoreError, NotFound
from .manifest import canonical_json
from .store import ModelStore

__all__ = ["CopyReport", "copy_store"]


@dataclass
class CopyReport:
    """What `copy_store` did, per model: version numbers copied / already there, aliases set."""

    copied: dict[str, list[int]] = field(default_factory=dict)
    skipped: dict[str, list[int]] = field(default_factory=dict)
    aliases: dict[str, dict[str, int]] = field(default_factory=dict)
    bytes: int = 0


def _same_manifest(dst: ModelStore, name: str, version: int, manifest: dict) -> bool:
    """Whether `dst` holds `name@version` with this manifest; False when it does not have it."""
    try:
        return dst.read_manifest(f"{name}@{version}") == manifest
    except NotFound:
        return False


def copy_store(src: ModelStore, dst: ModelStore, models: list[str] | None = None, ref: str | None = None) -> CopyReport:
    """Copy `models` (default: all) from `src` to `dst`: every version, then the aliases.

    With `ref` (``lmo@production``) only that one version is copied, with the aliases that point at it
    (what a serving image or a bucket for replicas needs).

    Raises:
        ModelStoreError: a version number is taken in `dst` by a different version;
            Corrupt: a source file does not match its manifest (nothing of that version is written).
    """
    report = CopyReport()
    only = src.resolve(ref) if ref is not None else None
    names = [only.name] if only is not None else models if models is not None else src.list_models()
    for name in names:
        report.copied[name], report.skipped[name] = [], []
        for version in [only.version] if only is not None else src.list_versions(name):
            resolved = src.resolve(f"{name}@{version}")
            manifest = src.read_manifest(resolved)
            if _same_manifest(dst, name, version, manifest):
                report.skipped[name].append(version)
                continue
            if version in (dst.list_versions(name) if name in dst.list_models() else []):
                raise ModelStoreError(f"{name}@{version} exists in {dst.root} with another manifest: not overwritten")
            files = {f: src.read_bytes(resolved, f) for f in manifest["files"]}
            dst.import_version(name, version, canonical_json(manifest), files)
            report.copied[name].append(version)
            report.bytes += sum(len(d) for d in files.values()) + len(canonical_json(manifest))
        report.aliases[name] = {a: v for a, v in src.aliases(name).items() if only is None or v == only.version}
        current = dst.aliases(name)
        for alias, version in report.aliases[name].items():
            if current.get(alias) != version:
                dst.promote(name, version, alias, verify=False)  # every file was verified as it was read
    return report
