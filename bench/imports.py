"""Benchmark: cold import time of the service, the client and Open3D (fresh interpreters).

    python bench/imports.py [--repeats 5] [--json PATH]

Each module is imported in a new `python -c` process `--repeats` times; the table gives the median
wall time of the import alone (interpreter start excluded) and whether Open3D got loaded, so the
lazy Open3D import of the serving path stays visible.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from records import record, write_records  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MODULES = ("service.app", "service.client", "fcgf6d.estimator", "open3d")
_PROBE = (
    "import importlib, json, sys, time; t = time.perf_counter(); importlib.import_module({name!r}); "
    "print(json.dumps({{'s': time.perf_counter() - t, 'open3d': 'open3d' in sys.modules}}))"
)


def time_import(name: str) -> tuple[float, bool]:
    """(seconds to import `name` in a fresh interpreter, whether open3d was loaded by it)."""
    run = subprocess.run(
        [sys.executable, "-c", _PROBE.format(name=name)], cwd=ROOT, capture_output=True, text=True, timeout=300, check=True
    )
    out = json.loads(run.stdout.strip().splitlines()[-1])
    return float(out["s"]), bool(out["open3d"])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--modules", nargs="+", default=list(MODULES))
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1, got {args.repeats}")
    records = []
    print("| module | median import s | open3d loaded |\n|---|---|---|")
    for name in args.modules:
        runs = [time_import(name) for _ in range(args.repeats)]
        median = statistics.median(s for s, _ in runs)
        loaded = any(o for _, o in runs)
        print(f"| {name} | {median:.2f} | {'yes' if loaded else 'no'} |")
        params = {"module": name, "repeats": args.repeats}
        records += [record("imports", params, "import_s", median), record("imports", params, "open3d_loaded", float(loaded))]
    if args.json is not None:
        write_records(args.json, records)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
