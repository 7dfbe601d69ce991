"""Reading a version's files, the same on every store: checked bytes, JSON, safetensors tensors.

`VersionReader` is the half of a store that needs only `resolve`, `read_manifest` and where a
file's bytes come from (`_file_bytes`, `_tensor_source`); `ModelStore` (a local folder) and
`ObjectStore` (S3) provide those.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .errors import Corrupt, InvalidFileName, NotFound
from .layout import Ref, ResolvedVersion
from .manifest import check_content
from .names import check_file_name

if TYPE_CHECKING:
    import torch

__all__ = ["VersionReader"]


class VersionReader:
    """A store's reading of version files, checked against the version's manifest."""

    def resolve(self, ref: Ref) -> ResolvedVersion:
        raise NotImplementedError

    def read_manifest(self, ref: Ref) -> dict[str, Any]:
        raise NotImplementedError

    def _file_bytes(self, resolved: ResolvedVersion, filename: str) -> bytes:
        """A version's file as stored (FileNotFoundError when absent); `read_bytes` checks it."""
        raise NotImplementedError

    def _tensor_source(self, resolved: ResolvedVersion, filename: str, verify: bool) -> bytes | Path:
        """What `load_tensors` parses: the verified bytes, or a local file when not verifying."""
        raise NotImplementedError

    def read_bytes(self, ref: Ref, filename: str, *, verify: bool = True) -> bytes:
        """The content of one file of a version.

        Args:
            verify: check the bytes read against the manifest's size and sha256 (one read:
                what is checked is what is returned). Pass False only when the caller
                verified this very `ResolvedVersion` already.

        Raises:
            NotFound: the version has no such file. Corrupt: it does not match the manifest.
        """
        resolved = self.resolve(ref)
        check_file_name(filename)
        spec = None
        if verify:
            spec = self.read_manifest(resolved)["files"].get(filename)
            if spec is None:
                raise NotFound(f"{resolved.ref} has no file {filename!r}")
        try:
            data = self._file_bytes(resolved, filename)
        except FileNotFoundError:
            if spec is not None:
                raise Corrupt(resolved.ref, {filename: "missing"}) from None
            raise NotFound(f"{resolved.ref} has no file {filename!r}") from None
        problem = check_content(data, spec) if spec is not None else None
        if problem:
            raise Corrupt(resolved.ref, {filename: problem})
        return data

    def read_json(self, ref: Ref, filename: str, *, verify: bool = True) -> Any:
        """Parse a JSON file of a version (e.g. ``objects.json``); see `read_bytes`."""
        resolved = self.resolve(ref)
        try:
            return json.loads(self.read_bytes(resolved, filename, verify=verify))
        except ValueError as exc:
            raise Corrupt(resolved.ref, {filename: f"not valid JSON ({exc})"}) from None

    def load_tensors(self, ref: Ref, filename: str, device: str | torch.device = "cpu", *, verify: bool = True) -> dict[str, torch.Tensor]:
        """Load a safetensors file of a version: tensor name -> tensor on `device`.

        Nothing is unpickled. With `verify` (default) the file's bytes are checked against
        the manifest before they are parsed, so memory briefly holds the file twice.

        Raises:
            InvalidFileName: not a ``.safetensors`` file. ValueError: bad or unavailable
            device. NotFound / Corrupt: as `read_bytes`; also when it does not parse.
        """
        import safetensors.torch
        import torch

        check_file_name(filename)
        if not filename.endswith(".safetensors"):
            raise InvalidFileName(f"load_tensors reads .safetensors files only, got {filename!r}")
        try:
            target = torch.device(device)
        except (RuntimeError, TypeError) as exc:
            raise ValueError(f"invalid device {device!r}: {exc}") from None
        if target.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"device {device!r} requested but CUDA is not available")
        resolved = self.resolve(ref)
        source = self._tensor_source(resolved, filename, verify)
        try:
            tensors = safetensors.torch.load(source) if isinstance(source, bytes) else safetensors.torch.load_file(source)
        except Exception as exc:  # safetensors raises its own SafetensorError, and others
            raise Corrupt(resolved.ref, {filename: f"not a valid safetensors file ({exc})"}) from None
        return {key: value.to(target) for key, value in tensors.items()}
