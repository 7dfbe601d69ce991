"""docs/service.md's settings table says what the code does: one row per `Settings` field, with
its flag, its environment variable and its default."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from service.settings import Settings

pytestmark = pytest.mark.unit

DOC = Path(__file__).resolve().parents[1] / "docs" / "service.md"
ROW = re.compile(r"^\| `(--[^`]+)`[^|]* \| `(POSE_[A-Z0-9_.]+)` \| ([^|]*) \|")


def _rows() -> dict[str, tuple[str, str]]:
    """{env variable: (flag, default cell)} of the settings table."""
    rows = {}
    for line in DOC.read_text().splitlines():
        match = ROW.match(line)
        if match:
            rows[match.group(2)] = (match.group(1), match.group(3).strip())
    return rows


def _documented(default: object, cell: str) -> bool:
    """Whether a table cell states `default` (its first word; unset / library defaults in words)."""
    first = cell.split(" ")[0].strip("`")
    if default is None:
        return first in {"unset", "torch", "model_store.default_root()"} or "default" in cell
    if isinstance(default, bool):
        return first == str(default).lower()
    if isinstance(default, (int, float)):
        try:
            return float(first.replace(",", "")) == float(default)
        except ValueError:
            return False
    return first == str(default)


def test_every_setting_has_a_row_with_its_flag_and_variable() -> None:
    rows = _rows()
    for name in Settings.model_fields:
        if name in ("estimator", "cost"):  # nested models: one row for their fields
            assert f"POSE_{name.upper()}__" in DOC.read_text(), f"docs/service.md has no row for POSE_{name.upper()}__*"
            continue
        env = f"POSE_{name.upper()}"
        assert env in rows, f"docs/service.md has no row for {env}"
        flag = rows[env][0]
        assert flag.replace("--[no-]", "--") == "--" + name.replace("_", "-"), (env, flag)


def test_every_documented_default_is_the_code_default() -> None:
    rows = _rows()
    assert rows, "the settings table was not found"
    fields = {f"POSE_{name.upper()}": field for name, field in Settings.model_fields.items()}
    for env, (_, cell) in rows.items():
        if env.startswith("POSE_ESTIMATOR__"):
            continue  # the estimator's knobs: EstimatorConfig, whose defaults are production's
        assert env in fields, f"docs/service.md documents {env}, which Settings does not have"
        default = fields[env].get_default(call_default_factory=True)
        if env == "POSE_ADMIN_TOKEN":
            default = None  # a SecretStr | None
        assert _documented(default, cell), f"{env}: the code's default is {default!r}, docs/service.md says {cell!r}"
