"""Writing a version before it becomes visible, and cleaning up what crashed writers leave.

A publish writes every file into ``<model>/.tmp-<uuid>/`` (``O_EXCL``, fsync, read-only);
`ModelStore.publish` then renames that folder into ``versions/<n>``.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Union

from . import fsio
from .errors import InvalidFileName, NotFound
from .layout import ALIASES_NAME, TMP_PREFIX, TRASH_PREFIX
from .names import check_file_name

FileSource = Union[bytes, bytearray, memoryview, str, "os.PathLike[str]"]
STALE_TMP_S = 3600.0


def collect_files(files: Mapping[str, FileSource] | str | os.PathLike[str]) -> list[tuple[str, FileSource]]:
    """Validate what to publish: a mapping name -> bytes | path, or a folder (all its files).

    Raises:
        InvalidFileName: a bad name, or a folder where a file is expected.
        NotFound: a source path does not exist. TypeError / ValueError: wrong types, nothing given.
    """
    if isinstance(files, (str, os.PathLike)):
        folder = Path(files)
        if not folder.is_dir():
            raise NotFound(f"folder to publish {folder} does not exist")
        entries: list[tuple[str, FileSource]] = []
        for path in sorted(folder.iterdir()):
            if path.is_dir():
                raise InvalidFileName(f"{path} is a folder: a version holds plain files only")
            entries.append((path.name, path))
    elif isinstance(files, Mapping):
        entries = list(files.items())
    else:
        raise TypeError(f"files must be a mapping name -> Path | bytes or a folder, got {type(files).__name__}")
    if not entries:
        raise ValueError("nothing to publish: no files given")
    for name, source in entries:
        check_file_name(name)
        if isinstance(source, (str, os.PathLike)):
            if not os.path.exists(source):
                raise NotFound(f"file to publish {source} (as {name!r}) does not exist")
            if os.path.isdir(source):
                raise InvalidFileName(f"{source} (as {name!r}) is a folder, not a file")
        elif not isinstance(source, (bytes, bytearray, memoryview)):
            raise TypeError(f"file {name!r}: expected bytes or a path, got {type(source).__name__}")
    return entries


def stage_files(tmp: Path, entries: list[tuple[str, FileSource]]) -> dict[str, dict[str, Any]]:
    """Write `entries` into the new folder `tmp`; return name -> {"sha256", "size"} of what was written.

    Source paths are streamed (they may be pipes); every file is fsynced and made read-only.
    """
    specs: dict[str, dict[str, Any]] = {}
    for file_name, source in entries:
        target = tmp / file_name
        if isinstance(source, (bytes, bytearray, memoryview)):
            digest, size = fsio.write_new_file(target, bytes(source))
        else:
            digest, size = fsio.copy_new_file(Path(source), target)
        os.chmod(target, fsio.READ_ONLY_FILE)
        specs[file_name] = {"sha256": digest, "size": size}
    return specs


def _age_s(path: Path, now: float) -> float:
    try:
        return now - fsio.newest_mtime(path)
    except FileNotFoundError:  # renamed into place or removed while we looked
        return 0.0


def clean_leftovers(model_dir: Path, stale_tmp_s: float, skip: frozenset[Path] = frozenset()) -> list[str]:
    """Delete what crashed writers left in `model_dir`; return the names deleted.

    ``.trash-*`` (an interrupted gc) always; ``.tmp-*`` folders (publishes) and aliases
    tmp files only when nothing in them changed for `stale_tmp_s` seconds, since a live
    publisher may still be writing. Call with the model lock held.
    """
    cleaned = []
    now = time.time()
    for entry in sorted(os.scandir(model_dir), key=lambda e: e.name):
        path = Path(entry.path)
        if path in skip:
            continue
        if entry.name.startswith(TRASH_PREFIX) or (entry.name.startswith(TMP_PREFIX) and _age_s(path, now) > stale_tmp_s):
            fsio.remove_tree(path)
        elif entry.name.startswith(f".{ALIASES_NAME}.tmp-") and _age_s(path, now) > stale_tmp_s:
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
        else:
            continue
        cleaned.append(entry.name)
    return cleaned
