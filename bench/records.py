"""Benchmark records: the one JSON shape every script in bench/ writes with ``--json PATH``.

A file is a list of records ``{"bench": str, "params": {..}, "metric": str, "value": number}``,
one per measured number, so that results of different runs and machines concatenate and compare
by (bench, params, metric). The scripts import this module by name: ``python bench/x.py`` puts
bench/ on ``sys.path``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = ["check_records", "record", "write_records"]


def record(bench: str, params: Mapping[str, Any], metric: str, value: float) -> dict[str, Any]:
    """One record; ``params`` is copied, so a caller may reuse and change its dict."""
    return {"bench": bench, "params": dict(params), "metric": metric, "value": float(value)}


def check_records(records: Sequence[Mapping[str, Any]]) -> None:
    """Raise ValueError naming the first record that is not of the shape above, or whose value
    is not a finite number (NaN and infinity are not JSON)."""
    if not isinstance(records, Sequence) or isinstance(records, (str, bytes)):
        raise ValueError(f"records must be a list, got {type(records).__name__}")
    for index, rec in enumerate(records):
        if not isinstance(rec, Mapping) or set(rec) != {"bench", "params", "metric", "value"}:
            keys = sorted(rec) if isinstance(rec, Mapping) else type(rec).__name__
            raise ValueError(f"record {index}: want keys bench, metric, params, value; got {keys}")
        if not (isinstance(rec["bench"], str) and rec["bench"] and isinstance(rec["metric"], str) and rec["metric"]):
            raise ValueError(f"record {index}: bench and metric must be non-empty strings: {rec}")
        if not isinstance(rec["params"], Mapping):
            raise ValueError(f"record {index}: params must be an object: {rec}")
        value = rec["value"]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"record {index}: value must be a finite number: {rec}")


def write_records(path: str | Path, records: Sequence[Mapping[str, Any]]) -> None:
    """Check ``records`` and write them to ``path`` as a JSON list (parent folders created)."""
    check_records(records)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(list(records), indent=1) + "\n")
