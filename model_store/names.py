"""Syntax of model names, aliases, file names and references (``name``, ``name@ref``).

Names end up as path components on a shared volume, so they are checked against a short
whitelist before any path is built: no separators, no ``..``, no leading dot (dot-names are
the store's own temporary and lock files).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from .errors import InvalidFileName, InvalidRef

LATEST = "latest"
MANIFEST_NAME = "manifest.json"

_NAME_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,127}")
_ALIAS_RE = re.compile(r"[A-Za-z][A-Za-z0-9_.-]{0,63}")
_VERSION_RE = re.compile(r"[1-9][0-9]{0,17}")


def check_model_name(name: str) -> str:
    """Return `name` if it is a valid model name, else raise `InvalidRef`.

    Allowed: 1-128 characters from ``[A-Za-z0-9_.-]``, not starting with ``.`` or ``-``,
    without ``..``.
    """
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name) or ".." in name:
        raise InvalidRef(
            f"invalid model name {name!r}: use 1-128 characters from [A-Za-z0-9_.-], starting with a letter, digit or '_', without '..'"
        )
    return name


def check_alias(alias: str) -> str:
    """Return `alias` if it is a valid alias name, else raise `InvalidRef`.

    An alias starts with a letter (so it never looks like a version number), uses
    ``[A-Za-z0-9_.-]`` and is not the implicit ``latest``.
    """
    if not isinstance(alias, str) or not _ALIAS_RE.fullmatch(alias) or ".." in alias:
        raise InvalidRef(f"invalid alias {alias!r}: use 1-64 characters from [A-Za-z0-9_.-], starting with a letter, without '..'")
    if alias == LATEST:
        raise InvalidRef(f"alias {LATEST!r} is implicit (the highest version) and cannot be set")
    return alias


def check_file_name(name: str) -> str:
    """Return `name` if it may be a file of a version, else raise `InvalidFileName`.

    A plain name (no directories): 1-128 characters from ``[A-Za-z0-9_.-]``, not starting
    with ``.`` or ``-``, without ``..``, and not the reserved ``manifest.json``.
    """
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name) or ".." in name:
        raise InvalidFileName(
            f"invalid file name {name!r}: use a plain name of 1-128 characters from "
            "[A-Za-z0-9_.-], starting with a letter, digit or '_', no path separators or '..'"
        )
    if name == MANIFEST_NAME:
        raise InvalidFileName(f"{MANIFEST_NAME!r} is written by the store; pass its content as `manifest`")
    return name


def is_version_dir_name(name: str) -> bool:
    """Whether a directory entry under ``versions/`` is a version (``1``, ``2``, ...)."""
    return _VERSION_RE.fullmatch(name) is not None


@dataclass(frozen=True)
class ParsedRef:
    """A reference split into its model name and selector.

    Attributes:
        name: the model name.
        selector: ``"latest"``, a version number (int) or an alias name.
    """

    name: str
    selector: int | str


def parse_ref(ref: str) -> ParsedRef:
    """Parse ``name``, ``name@latest``, ``name@<version>`` or ``name@<alias>``.

    Raises:
        InvalidRef: the syntax is wrong (the message shows the expected forms).
    """
    if not isinstance(ref, str):
        raise InvalidRef(f"model reference must be a string, got {type(ref).__name__}")
    name, sep, selector = ref.partition("@")
    expected = "expected NAME, NAME@latest, NAME@<version> or NAME@<alias>"
    if sep and (not selector or "@" in selector):
        raise InvalidRef(f"invalid model reference {ref!r}: {expected}")
    try:
        check_model_name(name)
    except InvalidRef as exc:
        raise InvalidRef(f"invalid model reference {ref!r}: {exc}") from None
    if not sep or selector == LATEST:
        return ParsedRef(name, LATEST)
    if selector.isdigit():
        if not _VERSION_RE.fullmatch(selector):
            raise InvalidRef(f"invalid version {selector!r} in {ref!r}: versions are 1, 2, 3, ...")
        return ParsedRef(name, int(selector))
    try:
        check_alias(selector)
    except InvalidRef as exc:
        raise InvalidRef(f"invalid model reference {ref!r}: {exc}") from None
    return ParsedRef(name, selector)
