"""The manifest of a version: how it is written and how a version is checked against it.

``manifest.json`` is the caller's metadata (training config, preprocessing, metrics,
command, code revision, ...) plus the keys the store owns:

- ``format_version``: layout version of this store (`FORMAT_VERSION`);
- ``name``, ``version``, ``created_at`` (UTC, ISO 8601);
- ``files``: ``{file name: {"sha256": hex, "size": bytes}}`` for every other file;
- ``manifest_sha256``: sha256 of the canonical JSON of the manifest without this key.

The file is written in one canonical form (sorted keys, 2-space indent, ASCII, no NaN), so
any change to its bytes is detected: it no longer parses, its digest no longer matches, or
it is no longer canonical.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import stat
from collections.abc import Mapping
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from .errors import Corrupt, InvalidFileName, UnsupportedFormat
from .fsio import sha256_file
from .names import MANIFEST_NAME, check_file_name

FORMAT_VERSION = 1
DIGEST_KEY = "manifest_sha256"
STORE_KEYS = frozenset({"format_version", "name", "version", "created_at", "files", DIGEST_KEY})

_SHA256_RE = re.compile(r"[0-9a-f]{64}")


def canonical_json(obj: Any) -> bytes:
    """The one byte form a manifest is written in (sorted keys, indent 2, ASCII, final newline)."""
    return (json.dumps(obj, indent=2, sort_keys=True, ensure_ascii=True, allow_nan=False) + "\n").encode()


def build_manifest(
    name: str,
    version: int,
    files: Mapping[str, Mapping[str, Any]],
    metadata: Mapping[str, Any],
    created_at: str | None = None,
) -> bytes:
    """Return the bytes of ``manifest.json`` for a version.

    Args:
        name, version: the model and the version number being written.
        files: file name -> {"sha256": hex, "size": bytes}, for every file but the manifest.
        metadata: the caller's keys (must not use `STORE_KEYS`; JSON-serialisable, no NaN).
        created_at: ISO 8601 UTC time; now when None.

    Raises:
        ValueError: a reserved key is used, or `metadata` is not plain JSON.
    """
    clash = sorted(STORE_KEYS & set(metadata))
    if clash:
        raise ValueError(f"manifest keys {clash} are filled in by the store; remove them from the manifest")
    try:
        body = json.loads(json.dumps(dict(metadata), allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"manifest must be plain JSON (str keys, no NaN/inf): {exc}") from None
    body.update(
        format_version=FORMAT_VERSION,
        name=name,
        version=version,
        created_at=created_at or datetime.now(timezone.utc).isoformat(timespec="seconds"),
        files={key: {"sha256": str(v["sha256"]), "size": int(v["size"])} for key, v in files.items()},
    )
    body[DIGEST_KEY] = hashlib.sha256(canonical_json(body)).hexdigest()
    return canonical_json(body)


def parse_manifest(data: bytes, ref: str, name: str, version: int) -> dict[str, Any]:
    """Parse and check the bytes of a version's ``manifest.json``.

    Checks, in order: JSON object; a known ``format_version`` (checked first, a newer
    format may change the rest); digest and canonical form; name and version match the
    folder; a well-formed ``files`` table.

    Raises:
        UnsupportedFormat: written by a newer store.
        Corrupt: anything else is wrong (reported against ``manifest.json``).
    """

    def corrupt(why: str) -> Corrupt:
        return Corrupt(ref, {MANIFEST_NAME: why})

    try:
        manifest = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise corrupt(f"not valid JSON ({exc})") from None
    if not isinstance(manifest, dict):
        raise corrupt("not a JSON object")
    fmt = manifest.get("format_version")
    if type(fmt) is not int or fmt < 1:
        raise corrupt(f"missing or invalid format_version {fmt!r}")
    if fmt > FORMAT_VERSION:
        raise UnsupportedFormat(
            f"{ref} has format_version {fmt}, but this model_store reads format_version "
            f"<= {FORMAT_VERSION}: it was published by newer code; upgrade the reader"
        )
    body = {key: value for key, value in manifest.items() if key != DIGEST_KEY}
    if manifest.get(DIGEST_KEY) != hashlib.sha256(canonical_json(body)).hexdigest():
        raise corrupt(f"content does not match its {DIGEST_KEY} (edited or damaged)")
    if canonical_json(manifest) != data:
        raise corrupt("not in canonical form (edited after publishing)")
    if manifest.get("name") != name or manifest.get("version") != version:
        raise corrupt(f"describes {manifest.get('name')!r}@{manifest.get('version')!r}, but lies in the folder of {name}@{version}")
    files = manifest.get("files")
    if not isinstance(files, dict):
        raise corrupt("'files' is not a table")
    for file_name, spec in files.items():
        try:
            check_file_name(file_name)
        except InvalidFileName as exc:
            raise corrupt(f"'files' lists {exc}") from None
        if (
            not isinstance(spec, dict)
            or not isinstance(spec.get("sha256"), str)
            or not _SHA256_RE.fullmatch(spec["sha256"])
            or type(spec.get("size")) is not int
            or spec["size"] < 0
        ):
            raise corrupt(f"'files' entry of {file_name!r} needs a sha256 hex digest and a size")
    return manifest


def check_content(data: bytes, spec: Mapping[str, Any]) -> str | None:
    """What is wrong with a file's `data` given its manifest entry, or None when it matches."""
    if len(data) != spec["size"]:
        return f"size {len(data)} bytes, manifest says {spec['size']} (truncated or replaced)"
    if hashlib.sha256(data).hexdigest() != spec["sha256"]:
        return "sha256 does not match the manifest (content changed)"
    return None


def check_files(version_dir: Path, files: Mapping[str, Mapping[str, Any]]) -> dict[str, str]:
    """Compare a version folder with its manifest's ``files`` table.

    Returns:
        file name -> problem, for files that are missing, not regular files, of the wrong
        size or sha256, and for entries the manifest does not list. Empty when all match.
    """
    problems: dict[str, str] = {}
    for entry in os.scandir(version_dir):
        if entry.name != MANIFEST_NAME and entry.name not in files:
            kind = "directory" if entry.is_dir(follow_symlinks=False) else "file"
            problems[entry.name] = f"unlisted {kind} (not in the manifest)"
    for file_name, spec in files.items():
        path = version_dir / file_name
        try:
            st = path.lstat()
        except FileNotFoundError:
            problems[file_name] = "missing"
            continue
        if not stat.S_ISREG(st.st_mode):
            problems[file_name] = "not a regular file"
        elif st.st_size != spec["size"]:
            problems[file_name] = f"size {st.st_size} bytes, manifest says {spec['size']} (truncated or replaced)"
        elif sha256_file(path)[0] != spec["sha256"]:
            problems[file_name] = "sha256 does not match the manifest (content changed)"
    return problems


def check_import(name: str, version: int, manifest_bytes: bytes, files: Mapping[str, bytes]) -> dict[str, Any]:
    """Check a whole version given as bytes (what `import_version` writes); return its manifest.

    Raises:
        Corrupt: the manifest is not `name@version`'s, a file is missing or unlisted, or one does
            not match its size and sha256. UnsupportedFormat: written by a newer store.
    """
    ref = f"{name}@{version}"
    manifest = parse_manifest(manifest_bytes, ref, name, version)
    listed = manifest["files"]
    problems = {n: "missing" for n in set(listed) - set(files)}
    problems.update({n: "unlisted file (not in the manifest)" for n in set(files) - set(listed)})
    for file_name in set(files) & set(listed):
        problem = check_content(files[file_name], listed[file_name])
        if problem:
            problems[file_name] = problem
    if problems:
        raise Corrupt(ref, problems)
    return manifest
