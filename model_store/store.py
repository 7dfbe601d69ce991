"""`ModelStore`: versioned, immutable model folders with aliases, on a local or shared volume.

See `model_store.layout` for the folder layout. ``latest`` is implicit: the highest version
number. Readers take no lock: a version appears by one ``rename`` of a complete, fsynced
folder, and ``aliases.json`` is replaced by rename; writers of one model serialise on its
``.lock`` file (``flock``).
"""

from __future__ import annotations

import contextlib
import json
import os
import uuid
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from . import fsio
from .backend import is_s3_uri
from .errors import Corrupt, ModelStoreError, NotFound
from .layout import ALIASES_NAME, LOCK_NAME, TMP_PREFIX, TRASH_PREFIX, VERSIONS_DIR
from .layout import GcReport, Ref, ResolvedVersion, default_root, read_aliases, version_numbers
from .manifest import build_manifest, check_files, check_import, parse_manifest
from .names import LATEST, MANIFEST_NAME, check_alias, check_model_name, parse_ref
from .reading import VersionReader
from .staging import STALE_TMP_S, FileSource, clean_leftovers, collect_files, stage_files

__all__ = ["ModelStore", "ResolvedVersion", "GcReport", "default_root"]


class ModelStore(VersionReader):
    """Models published by training and read by the service, under one root folder.

    Safe for concurrent use by several processes and hosts sharing the root (writers
    serialise on a per-model ``flock``; readers never block). See `model_store.layout`
    for the folder layout and ``docs/model_store.md`` for the guarantees.

    Args:
        root: the store folder; `default_root()` when None. Created on first publish.
        lock_timeout_s: how long a writer waits for another writer of the same model.
    """

    def __new__(cls, root: object = None, **kwargs: Any) -> ModelStore:
        # The root picks the backend: "s3://bucket/prefix" (also $POSE_MODEL_STORE) -> ObjectStore.
        if cls is ModelStore and is_s3_uri(root if root is not None else default_root()):
            from .objstore import ObjectStore

            return super().__new__(ObjectStore)
        return super().__new__(cls)

    def __init__(self, root: str | os.PathLike[str] | None = None, *, lock_timeout_s: float = 30.0) -> None:
        if lock_timeout_s <= 0:
            raise ValueError(f"lock_timeout_s must be > 0, got {lock_timeout_s}")
        self.root: Path = Path(root if root is not None else default_root())
        self.lock_timeout_s = lock_timeout_s

    def __repr__(self) -> str:
        return f"ModelStore({str(self.root)!r})"

    def location(self, resolved: ResolvedVersion) -> str:
        """Where a version's files are, for people: its folder (an ``s3://`` URI for object stores)."""
        return str(resolved.path)

    # ----------------------------------------------------------------- listing

    def _model_dir(self, name: str, must_exist: bool = True) -> Path:
        path = self.root / check_model_name(name)
        if must_exist and not path.is_dir():
            raise NotFound(f"model {name!r} not found in store {self.root}")
        return path

    def _lock(self, model_dir: Path) -> contextlib.AbstractContextManager[None]:
        return fsio.locked(model_dir / LOCK_NAME, self.lock_timeout_s)

    def list_models(self) -> list[str]:
        """Names of the models that have at least one published version, sorted."""
        if not self.root.is_dir():
            return []
        names = []
        for entry in sorted(os.scandir(self.root), key=lambda e: e.name):
            with contextlib.suppress(ValueError):
                check_model_name(entry.name)
                if entry.is_dir() and self.list_versions(entry.name):
                    names.append(entry.name)
        return names

    def list_versions(self, name: str) -> list[int]:
        """Published version numbers of a model, ascending (``[]`` when none yet)."""
        return version_numbers(self._model_dir(name) / VERSIONS_DIR)

    def aliases(self, name: str) -> dict[str, int]:
        """Alias -> version number of a model (``latest`` is implicit and not listed)."""
        return dict(sorted(read_aliases(name, self._model_dir(name))[1].items()))

    def watch_token(self, name: str) -> tuple[int, int]:
        """A cheap value that changes when an alias moves or a version is published.

        One small JSON read and one directory listing; no weights are read, so a service
        may poll it every second. Returns (alias counter, latest version or 0).
        """
        model_dir = self._model_dir(name)
        versions = self.list_versions(name)
        return read_aliases(name, model_dir)[0], (versions[-1] if versions else 0)

    # --------------------------------------------------------------- resolving

    def resolve(self, ref: Ref) -> ResolvedVersion:
        """Resolve ``name``, ``name@latest``, ``name@<n>`` or ``name@<alias>`` to one version.

        Raises:
            InvalidRef: bad syntax. NotFound: no such model, version or alias.
        """
        if isinstance(ref, ResolvedVersion):
            if not ref.path.is_dir():
                raise NotFound(f"{ref.ref} no longer exists (removed by gc?)")
            return ref
        parsed = parse_ref(ref)
        model_dir = self._model_dir(parsed.name)
        versions = self.list_versions(parsed.name)
        selector = parsed.selector
        if selector == LATEST:
            if not versions:
                raise NotFound(f"model {parsed.name!r} has no published version yet")
            version = versions[-1]
        elif isinstance(selector, int):
            version = selector
        else:
            aliases = read_aliases(parsed.name, model_dir)[1]
            if selector not in aliases:
                known = ", ".join(sorted(aliases)) or "none"
                raise NotFound(f"model {parsed.name!r} has no alias {selector!r} (aliases: {known})")
            version = aliases[selector]
        if version not in versions:
            span = ", ".join(map(str, versions[-10:])) if versions else "none"
            span = f"..., {span}" if len(versions) > 10 else span
            via = f" (alias {selector!r})" if isinstance(selector, str) and selector != LATEST else ""
            raise NotFound(f"{parsed.name}@{version}{via} not found (versions: {span})")
        return ResolvedVersion(parsed.name, version, model_dir / VERSIONS_DIR / str(version))

    # ----------------------------------------------------------------- reading

    def read_manifest(self, ref: Ref) -> dict[str, Any]:
        """The manifest of a version, with its own integrity checked (not the other files).

        Raises:
            Corrupt: the manifest is missing, damaged or edited. UnsupportedFormat: newer format.
        """
        resolved = self.resolve(ref)
        try:
            data = (resolved.path / MANIFEST_NAME).read_bytes()
        except FileNotFoundError:
            raise Corrupt(resolved.ref, {MANIFEST_NAME: "missing"}) from None
        return parse_manifest(data, resolved.ref, resolved.name, resolved.version)

    def verify(self, ref: Ref) -> dict[str, Any]:
        """Check a whole version; return its manifest when every check passes.

        Checks the format version, then that every listed file exists with the listed
        size and sha256, and that the folder holds no unlisted file.

        Raises:
            Corrupt: naming every bad file (``.problems``: file -> what is wrong).
            UnsupportedFormat: written by a newer store.
        """
        resolved = self.resolve(ref)
        manifest = self.read_manifest(resolved)
        problems = check_files(resolved.path, manifest["files"])
        if problems:
            raise Corrupt(resolved.ref, problems)
        return manifest

    def _file_bytes(self, resolved: ResolvedVersion, filename: str) -> bytes:
        """A version's file as stored (FileNotFoundError when absent); `read_bytes` checks it."""
        return (resolved.path / filename).read_bytes()

    def _tensor_source(self, resolved: ResolvedVersion, filename: str, verify: bool) -> bytes | Path:
        """What `load_tensors` parses: the verified bytes, or the file itself when not verifying."""
        if verify:
            return self.read_bytes(resolved, filename)
        path = resolved.path / filename
        if not path.is_file():
            raise NotFound(f"{resolved.ref} has no file {filename!r}")
        return path

    # ----------------------------------------------------------------- writing

    def publish(
        self,
        name: str,
        files: Mapping[str, FileSource] | str | os.PathLike[str],
        manifest: Mapping[str, Any],
    ) -> int:
        """Publish a new version of `name` and return its number (1 for the first).

        Args:
            files: file name -> content (bytes) or source path, or a folder whose files
                are all published. Names are plain (see `names.check_file_name`).
            manifest: the caller's metadata (config, preprocess, metrics, command,
                code_revision, ...); the store adds name, version, created_at, files,
                format_version.

        The files are written to ``<model>/.tmp-<uuid>/``, fsynced, then the folder is
        renamed to ``versions/<n>`` under the model lock; a rename that finds ``<n>`` taken
        retries with the next number. A crash leaves at most an ignored ``.tmp-*`` folder.

        Raises:
            InvalidRef / InvalidFileName / ValueError / TypeError: bad arguments, before
            anything is written. LockTimeout: another writer held the lock too long.
        """
        check_model_name(name)
        entries = collect_files(files)
        build_manifest(name, 1, {}, manifest)  # fail on a bad manifest before writing anything
        with self._staging(name) as (model_dir, tmp):
            specs = stage_files(tmp, entries)
            version = self._rename_into_place(name, model_dir, tmp, specs, manifest)
        self._seal(model_dir, version)
        return version

    @contextlib.contextmanager
    def _staging(self, name: str) -> Iterator[tuple[Path, Path]]:
        """(the model folder, a fresh ``.tmp-*`` folder in it) to stage a version in; the
        folder is removed when the block raises (a crash leaves it for `gc`)."""
        model_dir = self._model_dir(name, must_exist=False)
        (model_dir / VERSIONS_DIR).mkdir(parents=True, exist_ok=True)
        tmp = model_dir / f"{TMP_PREFIX}{uuid.uuid4().hex}"
        tmp.mkdir()
        try:
            yield model_dir, tmp
        except BaseException:
            if tmp.exists():
                with contextlib.suppress(OSError):
                    fsio.remove_tree(tmp)
            raise

    def _seal(self, model_dir: Path, version: int) -> None:
        """Make a version renamed into place read-only and durable."""
        versions_dir = model_dir / VERSIONS_DIR
        os.chmod(versions_dir / str(version), fsio.READ_ONLY_DIR)
        fsio.fsync_dir(versions_dir)
        fsio.fsync_dir(model_dir)
        fsio.fsync_dir(self.root)  # the model folder may be new

    def _rename_into_place(
        self, name: str, model_dir: Path, tmp: Path, specs: dict[str, dict[str, Any]], manifest: Mapping[str, Any]
    ) -> int:
        versions_dir = model_dir / VERSIONS_DIR
        manifest_path = tmp / MANIFEST_NAME
        created_at = None
        with self._lock(model_dir):
            for _ in range(1000):
                version = max(version_numbers(versions_dir, dirs_only=False), default=0) + 1
                data = build_manifest(name, version, specs, manifest, created_at)
                created_at = json.loads(data)["created_at"]
                with contextlib.suppress(FileNotFoundError):
                    manifest_path.unlink()
                fsio.write_new_file(manifest_path, data)
                os.chmod(manifest_path, fsio.READ_ONLY_FILE)
                fsio.fsync_dir(tmp)
                try:
                    # Fails when versions/<n> exists (a version is never an empty folder), so
                    # two publishers cannot share a number even where flock does not work.
                    os.rename(tmp, versions_dir / str(version))
                    return version
                except OSError as exc:
                    if not fsio.is_rename_collision(exc):
                        raise
        raise RuntimeError(f"could not find a free version number for {name!r} after 1000 tries")

    def import_version(self, name: str, version: int, manifest_bytes: bytes, files: Mapping[str, bytes]) -> None:
        """Write version `version` with exactly this manifest (``copy`` between stores keeps numbers).

        The files are checked against the manifest, staged, and the folder renamed into
        ``versions/<version>`` under the model lock, which fails when that number is taken.

        Raises:
            Corrupt: the manifest or a file does not match it. ModelStoreError: the number is taken.
        """
        check_model_name(name)
        check_import(name, version, manifest_bytes, files)
        with self._staging(name) as (model_dir, tmp):
            stage_files(tmp, [*files.items(), (MANIFEST_NAME, manifest_bytes)])
            fsio.fsync_dir(tmp)
            with self._lock(model_dir):
                try:
                    os.rename(tmp, model_dir / VERSIONS_DIR / str(version))
                except OSError as exc:
                    if fsio.is_rename_collision(exc):
                        raise ModelStoreError(f"{name}@{version} is taken in {self.root}") from None
                    raise
        self._seal(model_dir, version)

    def promote(self, name: str, version: int | str, alias: str, *, verify: bool = True) -> ResolvedVersion:
        """Point `alias` of `name` at `version` (a number, ``latest`` or another alias).

        Rewrites ``aliases.json`` atomically under the model lock and bumps its counter
        (so `watch_token` changes even when the alias already pointed there).

        Args:
            verify: refuse a version that fails `verify` (default).

        Raises:
            InvalidRef: bad alias (``latest`` is implicit). NotFound / Corrupt: bad version.
        """
        check_alias(alias)
        resolved = self.resolve(f"{name}@{version}")
        if verify:
            self.verify(resolved)
        model_dir = self._model_dir(name)
        with self._lock(model_dir):
            if not resolved.path.is_dir():  # gc may have removed it since we resolved
                raise NotFound(f"{resolved.ref} was removed while promoting it")
            counter, aliases = read_aliases(name, model_dir)
            aliases[alias] = resolved.version
            fsio.write_json_atomic(model_dir / ALIASES_NAME, {"counter": counter + 1, "aliases": aliases})
        return resolved

    def remove_alias(self, name: str, alias: str) -> None:
        """Delete `alias` of `name` (bumps the counter). Raises NotFound when it is not set."""
        check_alias(alias)
        model_dir = self._model_dir(name)
        with self._lock(model_dir):
            counter, aliases = read_aliases(name, model_dir)
            if aliases.pop(alias, None) is None:
                raise NotFound(f"model {name!r} has no alias {alias!r}")
            fsio.write_json_atomic(model_dir / ALIASES_NAME, {"counter": counter + 1, "aliases": aliases})

    def gc(self, name: str, keep: int, *, stale_tmp_s: float = STALE_TMP_S) -> GcReport:
        """Remove old versions of `name`, keeping the newest `keep` and every aliased one.

        The version ``latest`` resolves to is never removed. A removed version first
        disappears by one rename (to ``.trash-*``), so readers never see half of it. Also
        deletes ``.tmp-*`` folders of publishes that have not written for `stale_tmp_s`
        seconds (crashed ones) and leftovers of an interrupted gc.

        Raises:
            ValueError: `keep` < 1. NotFound: no such model.
        """
        if type(keep) is not int or keep < 1:
            raise ValueError(f"keep must be an int >= 1, got {keep!r}")
        model_dir = self._model_dir(name)
        versions_dir = model_dir / VERSIONS_DIR
        with self._lock(model_dir):
            versions = self.list_versions(name)
            protected = set(read_aliases(name, model_dir)[1].values()) | set(versions[-keep:])
            removed = [v for v in versions if v not in protected]
            trash = []
            for version in removed:
                trash.append(model_dir / f"{TRASH_PREFIX}{uuid.uuid4().hex}")
                os.rename(versions_dir / str(version), trash[-1])
            if removed:
                fsio.fsync_dir(versions_dir)
            cleaned = clean_leftovers(model_dir, stale_tmp_s, skip=frozenset(trash))
            for path in trash:
                fsio.remove_tree(path)
            fsio.fsync_dir(model_dir)
        return GcReport(removed=removed, kept=[v for v in versions if v in protected], cleaned=cleaned)
