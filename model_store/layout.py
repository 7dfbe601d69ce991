"""Where things live under a store root, and the small records describing them.

<root>/<model>/versions/<n>/manifest.json    n = 1, 2, 3, ...; read-only once published
<root>/<model>/versions/<n>/<file>           e.g. scene_net.safetensors, objects.json
<root>/<model>/aliases.json                  {"counter": 7, "aliases": {"production": 3}}
<root>/<model>/.lock                         flock'ed by writers (publish, promote, gc)
<root>/<model>/.tmp-<uuid>/                  a publish in progress (or crashed): ignored
<root>/<model>/.trash-<uuid>/                a version gc is deleting: ignored
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Union

from .errors import Corrupt
from .names import is_version_dir_name

ENV_ROOT = "POSE_MODEL_STORE"
VERSIONS_DIR = "versions"
ALIASES_NAME = "aliases.json"
LOCK_NAME = ".lock"
TMP_PREFIX = ".tmp-"
TRASH_PREFIX = ".trash-"


def default_root() -> Path | str:
    """The store root used when none is given: ``$POSE_MODEL_STORE``, else the bundled store.

    An ``s3://bucket/prefix`` value is returned as that string (a Path would collapse the ``//``).
    """
    env = os.environ.get(ENV_ROOT)
    if env and env.startswith("s3://"):
        return env
    return Path(env) if env else Path(__file__).resolve().parent / "bundled"


@dataclass(frozen=True)
class ResolvedVersion:
    """A reference resolved to one concrete, immutable version folder."""

    name: str
    version: int
    path: Path

    @property
    def ref(self) -> str:
        """``name@version``: a reference that always means this version."""
        return f"{self.name}@{self.version}"


Ref = Union[str, ResolvedVersion]


@dataclass(frozen=True)
class GcReport:
    """What `ModelStore.gc` did: version numbers removed and kept, leftover entries cleaned."""

    removed: list[int]
    kept: list[int]
    cleaned: list[str] = field(default_factory=list)


def version_numbers(versions_dir: Path, dirs_only: bool = True) -> list[int]:
    """Version numbers present in ``versions/``, ascending (``[]`` when it does not exist).

    With `dirs_only` False, any entry named like a version counts (a number is taken).
    """
    try:
        entries = list(os.scandir(versions_dir))
    except FileNotFoundError:
        return []
    return sorted(int(e.name) for e in entries if is_version_dir_name(e.name) and (not dirs_only or e.is_dir()))


def read_aliases(name: str, model_dir: Path) -> tuple[int, dict[str, int]]:
    """Read ``aliases.json``: (change counter, alias -> version); (0, {}) when absent.

    Raises:
        Corrupt: the file is not the expected JSON.
    """
    try:
        doc = json.loads((model_dir / ALIASES_NAME).read_bytes())
    except FileNotFoundError:
        return 0, {}
    except ValueError as exc:
        raise Corrupt(name, {ALIASES_NAME: f"not valid JSON ({exc})"}) from None
    counter = doc.get("counter") if isinstance(doc, dict) else None
    aliases = doc.get("aliases") if isinstance(doc, dict) else None
    if type(counter) is not int or not isinstance(aliases, dict) or not all(type(v) is int for v in aliases.values()):
        raise Corrupt(name, {ALIASES_NAME: "expected {'counter': int, 'aliases': {alias: version}}"})
    return counter, aliases
