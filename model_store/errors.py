"""Exceptions raised by the model store.

Every error the store raises on purpose is a `ModelStoreError`, so a caller that must keep
running (the service keeps serving its current version) catches that one class. The
subclasses also derive from the matching built-in (`ValueError`, `LookupError`,
`TimeoutError`) so generic handlers keep working.
"""

from __future__ import annotations

from collections.abc import Mapping


class ModelStoreError(Exception):
    """Base class of every error raised by `model_store`."""


class InvalidRef(ModelStoreError, ValueError):
    """A model name, reference (``name@ref``) or alias has invalid syntax."""


class InvalidFileName(ModelStoreError, ValueError):
    """A file name to publish or read is not a plain, allowed name."""


class NotFound(ModelStoreError, LookupError):
    """The model, version, alias or file does not exist."""


class Corrupt(ModelStoreError):
    """A published version failed verification.

    Attributes:
        ref: the version, as ``name@version``.
        problems: file name -> what is wrong with it (one entry per bad file).
    """

    def __init__(self, ref: str, problems: Mapping[str, str]) -> None:
        self.ref = ref
        self.problems = dict(problems)
        details = "; ".join(f"{name}: {why}" for name, why in sorted(self.problems.items()))
        super().__init__(f"{ref} is corrupt: {details}")

    @property
    def files(self) -> list[str]:
        """Names of the bad files, sorted."""
        return sorted(self.problems)


class UnsupportedFormat(ModelStoreError):
    """The version was written by a newer store (unknown ``format_version``)."""


class LockTimeout(ModelStoreError, TimeoutError):
    """The model's lock file could not be locked in time (another writer holds it)."""


class StorageUnavailable(ModelStoreError, OSError):
    """The storage behind the store (an S3 endpoint) refused or failed a request: credentials,
    permissions, a missing bucket, the network."""
