"""`ObjectStore`: the model store on any `StorageBackend` (S3 for ``s3://`` roots), without rename or flock.

The keys are the folder store's layout, plus two kinds of store-private objects::

    <model>/versions/<n>/manifest.json   written LAST: a version exists exactly when its manifest does
    <model>/versions/<n>/<file>          the version's files
    <model>/versions/<n>/.claim          conditional create (If-None-Match: *): who owns number n
    <model>/aliases.json                 replaced with If-Match on the ETag that was read
    <model>/.tmp-<uuid>/<file>           a publish's uploads before it owns a number

Publish: upload every file under ``.tmp-<uuid>/`` (hashing it), claim the next free number by a
conditional create of ``versions/<n>/.claim`` (a refused claim retries with n+1, so concurrent
publishers never share a number), copy the files into ``versions/<n>/`` server-side, write the
manifest last, delete the staging objects. A publisher that dies leaves a claimed number without a
manifest: never visible, its number skipped, its objects removed by `gc` once stale. A folder tree
copied into a bucket verbatim (``aws s3 sync model_store/bundled s3://b/p``) is a valid store.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
import uuid
from collections.abc import Callable, Mapping
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING, Any

from .backend import KeyInfo, LocalBackend, StorageBackend, is_s3_uri
from .errors import Corrupt, ModelStoreError, NotFound
from .fsio import sha256_file
from .layout import ALIASES_NAME, TMP_PREFIX, VERSIONS_DIR, GcReport, Ref, ResolvedVersion, default_root
from .manifest import build_manifest, check_import, parse_manifest
from .names import LATEST, MANIFEST_NAME, check_alias, check_model_name, is_version_dir_name, parse_ref
from .staging import STALE_TMP_S, FileSource, collect_files
from .store import ModelStore

if TYPE_CHECKING:
    pass

__all__ = ["CLAIM_NAME", "ObjectStore"]

CLAIM_NAME = ".claim"
_CAS_TRIES = 100


def _aliases_doc(name: str, data: bytes | None) -> tuple[int, dict[str, int]]:
    if data is None:
        return 0, {}
    try:
        doc = json.loads(data)
    except ValueError as exc:
        raise Corrupt(name, {ALIASES_NAME: f"not valid JSON ({exc})"}) from None
    counter = doc.get("counter") if isinstance(doc, dict) else None
    aliases = doc.get("aliases") if isinstance(doc, dict) else None
    if type(counter) is not int or not isinstance(aliases, dict) or not all(type(v) is int for v in aliases.values()):
        raise Corrupt(name, {ALIASES_NAME: "expected {'counter': int, 'aliases': {alias: version}}"})
    return counter, aliases


def _encode_aliases(counter: int, aliases: Mapping[str, int]) -> bytes:
    return (json.dumps({"counter": counter, "aliases": dict(aliases)}, indent=2, sort_keys=True) + "\n").encode()


class ObjectStore(ModelStore):
    """`ModelStore` API on a `StorageBackend`; ``ModelStore("s3://bucket/prefix")`` returns one.

    Args:
        root: ``s3://bucket/prefix``, a `StorageBackend` (e.g. `LocalBackend`), or a folder (its
            `LocalBackend`); `default_root()` when None.
        lock_timeout_s: unused (no locks: writers coordinate by conditional writes); kept for the API.
    """

    def __init__(self, root: str | os.PathLike[str] | StorageBackend | None = None, *, lock_timeout_s: float = 30.0) -> None:
        if lock_timeout_s <= 0:
            raise ValueError(f"lock_timeout_s must be > 0, got {lock_timeout_s}")
        if root is None:
            root = default_root()
        if isinstance(root, StorageBackend):
            self.backend: StorageBackend = root
        elif is_s3_uri(root):
            from .s3 import S3Backend

            self.backend = S3Backend(root)  # type: ignore[arg-type]
        else:
            self.backend = LocalBackend(root)
        self.root = self.backend.describe()  # type: ignore[assignment]
        self.lock_timeout_s = lock_timeout_s

    def __repr__(self) -> str:
        return f"ObjectStore({self.root!r})"

    def location(self, resolved: ResolvedVersion) -> str:
        return f"{self.root}/{resolved.path}"

    # ----------------------------------------------------------------- listing

    def _scan(self, name: str) -> dict[int, dict[str, KeyInfo]]:
        """Version number -> file name -> object, for every number in use (claimed or published)."""
        check_model_name(name)
        found: dict[int, dict[str, KeyInfo]] = {}
        for info in self.backend.list_keys(f"{name}/{VERSIONS_DIR}"):
            parts = info.key.split("/")
            if len(parts) == 4 and is_version_dir_name(parts[2]):
                found.setdefault(int(parts[2]), {})[parts[3]] = info
        return found

    def list_models(self) -> list[str]:
        names = []
        for child in self.backend.list_children(""):
            try:
                check_model_name(child)
            except ValueError:
                continue
            if self.list_versions(child):
                names.append(child)
        return names

    def list_versions(self, name: str) -> list[int]:
        return sorted(n for n, files in self._scan(name).items() if MANIFEST_NAME in files)

    def _read_aliases(self, name: str) -> tuple[int, dict[str, int], str | None]:
        try:
            data, tag = self.backend.read_tagged(f"{check_model_name(name)}/{ALIASES_NAME}")
        except FileNotFoundError:
            return 0, {}, None
        counter, aliases = _aliases_doc(name, data)
        return counter, aliases, tag

    def aliases(self, name: str) -> dict[str, int]:
        return dict(sorted(self._read_aliases(name)[1].items()))

    def alias_counter(self, name: str) -> int:
        return self._read_aliases(name)[0]

    def watch_token(self, name: str) -> tuple[int, int]:
        """(alias counter, latest version or 0): one GET and one LIST, no weights read."""
        versions = self.list_versions(name)
        return self._read_aliases(name)[0], (versions[-1] if versions else 0)

    # --------------------------------------------------------------- resolving

    def _version_key(self, name: str, version: int) -> str:
        return f"{name}/{VERSIONS_DIR}/{version}"

    def resolve(self, ref: Ref) -> ResolvedVersion:
        if isinstance(ref, ResolvedVersion):
            if not self.backend.exists(f"{ref.path}/{MANIFEST_NAME}"):
                raise NotFound(f"{ref.ref} no longer exists (removed by gc?)")
            return ref
        parsed = parse_ref(ref)
        versions = self.list_versions(parsed.name)
        selector = parsed.selector
        if not versions and not self.backend.list_children(parsed.name):
            raise NotFound(f"model {parsed.name!r} not found in store {self.root}")
        if selector == LATEST:
            if not versions:
                raise NotFound(f"model {parsed.name!r} has no published version yet")
            version = versions[-1]
        elif isinstance(selector, int):
            version = selector
        else:
            aliases = self._read_aliases(parsed.name)[1]
            if selector not in aliases:
                known = ", ".join(sorted(aliases)) or "none"
                raise NotFound(f"model {parsed.name!r} has no alias {selector!r} (aliases: {known})")
            version = aliases[selector]
        if version not in versions:
            span = ", ".join(map(str, versions[-10:])) if versions else "none"
            via = f" (alias {selector!r})" if isinstance(selector, str) and selector != LATEST else ""
            raise NotFound(f"{parsed.name}@{version}{via} not found (versions: {span})")
        return ResolvedVersion(parsed.name, version, PurePosixPath(self._version_key(parsed.name, version)))  # type: ignore[arg-type]

    # ----------------------------------------------------------------- reading

    def read_manifest(self, ref: Ref) -> dict[str, Any]:
        resolved = self.resolve(ref)
        try:
            data = self.backend.read_bytes(f"{resolved.path}/{MANIFEST_NAME}")
        except FileNotFoundError:
            raise Corrupt(resolved.ref, {MANIFEST_NAME: "missing"}) from None
        return parse_manifest(data, resolved.ref, resolved.name, resolved.version)

    def verify(self, ref: Ref) -> dict[str, Any]:
        """Check the manifest, then the size and sha256 of every listed object, and that no other is there."""
        resolved = self.resolve(ref)
        manifest = self.read_manifest(resolved)
        listed = manifest["files"]
        present = self._scan(resolved.name).get(resolved.version, {})
        problems: dict[str, str] = {}
        for file_name in present:
            if file_name != MANIFEST_NAME and not file_name.startswith(".") and file_name not in listed:
                problems[file_name] = "unlisted file (not in the manifest)"
        for file_name, spec in listed.items():
            info = present.get(file_name)
            if info is None:
                problems[file_name] = "missing"
            elif info.size != spec["size"]:
                problems[file_name] = f"size {info.size} bytes, manifest says {spec['size']} (truncated or replaced)"
            elif self.backend.sha256(f"{resolved.path}/{file_name}")[0] != spec["sha256"]:
                problems[file_name] = "sha256 does not match the manifest (content changed)"
        if problems:
            raise Corrupt(resolved.ref, problems)
        return manifest

    def _file_bytes(self, resolved: ResolvedVersion, filename: str) -> bytes:
        return self.backend.read_bytes(f"{resolved.path}/{filename}")

    def _tensor_source(self, resolved: ResolvedVersion, filename: str, verify: bool) -> bytes | Path:
        return self.read_bytes(resolved, filename, verify=verify)  # objects are always read whole

    # ----------------------------------------------------------------- writing

    def _claim(self, name: str, version: int, token: str) -> bool:
        """Take number `version` by a conditional create; False when someone else holds it."""
        return self.backend.write_bytes(f"{self._version_key(name, version)}/{CLAIM_NAME}", token.encode(), if_absent=True)

    def publish(
        self,
        name: str,
        files: Mapping[str, FileSource] | str | os.PathLike[str],
        manifest: Mapping[str, Any],
    ) -> int:
        """Publish the next version of `name` (see the module docstring for the steps); return its number."""
        check_model_name(name)
        entries = collect_files(files)
        build_manifest(name, 1, {}, manifest)  # fail on a bad manifest before writing anything
        token = uuid.uuid4().hex
        staging = f"{name}/{TMP_PREFIX}{token}"
        specs: dict[str, dict[str, Any]] = {}
        try:
            for file_name, source in entries:
                specs[file_name] = self._upload(f"{staging}/{file_name}", source)
            version = max(self._scan(name), default=0) + 1
            while not self._claim(name, version, token):
                version += 1
            target = self._version_key(name, version)
            for file_name in specs:
                self.backend.copy(f"{staging}/{file_name}", f"{target}/{file_name}")
            data = build_manifest(name, version, specs, manifest)
            if not self.backend.write_bytes(f"{target}/{MANIFEST_NAME}", data, if_absent=True):
                raise ModelStoreError(f"{name}@{version} got a manifest from another writer although this one claimed it")
        finally:
            self.backend.delete([f"{staging}/{file_name}" for file_name in specs])
        return version

    def _upload(self, key: str, source: FileSource) -> dict[str, Any]:
        """Store one file's content at `key`; return its {"sha256", "size"}."""
        if isinstance(source, (bytes, bytearray, memoryview)):
            data = bytes(source)
            self.backend.write_bytes(key, data)
            return {"sha256": hashlib.sha256(data).hexdigest(), "size": len(data)}
        path = Path(source)
        if not path.is_file():  # a pipe or device: spool it so that what is hashed is what is sent
            with tempfile.NamedTemporaryFile() as spool:
                spool.write(path.read_bytes())
                spool.flush()
                return self._upload(key, Path(spool.name))
        digest, size = sha256_file(path)
        self.backend.upload_file(key, path)
        return {"sha256": digest, "size": size}

    def import_version(self, name: str, version: int, manifest_bytes: bytes, files: Mapping[str, bytes]) -> None:
        """Write version `version` with exactly this manifest (``copy`` between stores keeps numbers).

        Raises:
            Corrupt: the manifest or a file does not match. ModelStoreError: the number is taken.
        """
        check_import(name, version, manifest_bytes, files)
        if not self._claim(name, version, uuid.uuid4().hex):
            raise ModelStoreError(f"{name}@{version} is taken in {self.root}")
        target = self._version_key(name, version)
        for file_name, data in files.items():
            self.backend.write_bytes(f"{target}/{file_name}", data)
        self.backend.write_bytes(f"{target}/{MANIFEST_NAME}", manifest_bytes, if_absent=True)

    def _update_aliases(self, name: str, change: Callable[[dict[str, int]], None]) -> None:
        """Read-modify-write ``aliases.json`` by compare-and-swap, retried on a concurrent change."""
        key = f"{name}/{ALIASES_NAME}"
        for _ in range(_CAS_TRIES):
            counter, aliases, tag = self._read_aliases(name)
            change(aliases)
            data = _encode_aliases(counter + 1, aliases)
            if self.backend.write_bytes(key, data, if_absent=tag is None, if_match=tag):
                return
            time.sleep(0.01 * (1 + uuid.uuid4().int % 5))  # jitter, so that racing writers spread out
        raise ModelStoreError(f"{key}: {_CAS_TRIES} concurrent changes in a row; try again")

    def promote(self, name: str, version: int | str, alias: str, *, verify: bool = True) -> ResolvedVersion:
        check_alias(alias)
        resolved = self.resolve(f"{name}@{version}")
        if verify:
            self.verify(resolved)

        def point(aliases: dict[str, int]) -> None:
            aliases[alias] = resolved.version

        self._update_aliases(name, point)
        return resolved

    def remove_alias(self, name: str, alias: str) -> None:
        check_alias(alias)
        if alias not in self._read_aliases(name)[1]:
            raise NotFound(f"model {name!r} has no alias {alias!r}")

        def drop(aliases: dict[str, int]) -> None:
            if aliases.pop(alias, None) is None:
                raise NotFound(f"model {name!r} has no alias {alias!r}")

        self._update_aliases(name, drop)

    def gc(self, name: str, keep: int, *, stale_tmp_s: float = STALE_TMP_S) -> GcReport:
        """Remove old versions (manifest first, so each disappears at once) and stale uploads.

        Claims stay, so a number is never handed out twice.
        """
        if type(keep) is not int or keep < 1:
            raise ValueError(f"keep must be an int >= 1, got {keep!r}")
        scan = self._scan(name)
        if not scan:
            raise NotFound(f"model {name!r} not found in store {self.root}")
        versions = sorted(n for n, files in scan.items() if MANIFEST_NAME in files)
        protected = set(self._read_aliases(name)[1].values()) | set(versions[-keep:])
        removed = [v for v in versions if v not in protected]
        for version in removed:
            target = self._version_key(name, version)
            self.backend.delete([f"{target}/{MANIFEST_NAME}"])
            self.backend.delete([f"{target}/{f}" for f in scan[version] if f not in (MANIFEST_NAME, CLAIM_NAME)])
        now = time.time()
        cleaned = []
        for version, files in scan.items():  # claimed by a publisher that died before its manifest
            if MANIFEST_NAME not in files and now - max(i.mtime for i in files.values()) > stale_tmp_s:
                stale = [f for f in files if f != CLAIM_NAME]
                if stale:
                    self.backend.delete([f"{self._version_key(name, version)}/{f}" for f in stale])
                    cleaned.append(f"{VERSIONS_DIR}/{version}")
        for child in self.backend.list_children(name):
            if child.startswith(TMP_PREFIX):
                infos = self.backend.list_keys(f"{name}/{child}")
                if infos and now - max(i.mtime for i in infos) > stale_tmp_s:
                    self.backend.delete([i.key for i in infos])
                    cleaned.append(child)
        return GcReport(removed=removed, kept=[v for v in versions if v in protected], cleaned=sorted(cleaned))
