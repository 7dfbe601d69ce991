"""`bench/latency.py --url`: the HTTP mode against a real server (the tiny test model)."""

from __future__ import annotations

from pathlib import Path

import pytest

from paths import LMO_MODELS
from test_bench import _by_metric, _run_bench

pytestmark = pytest.mark.server


@pytest.mark.slow
def test_latency_bench_through_http_interleaves_servers_and_measures_throughput(service_server, tmp_path: Path) -> None:
    """`bench/latency.py --url` twice (the same server as A and B): each prior's wall time and
    stages per server, and with `--clients 2` the throughput of one and of two clients."""
    url = service_server.url
    args = ["--models-dir", str(LMO_MODELS), "--objects", "1", "--frames", "1", "--repeats", "1", "--size", "320x240"]
    args += ["--url", url, "--url", url, "--prior", "both", "--clients", "2", "--throughput-seconds", "1"]
    records = _run_bench("latency.py", *args, out=tmp_path / "h.json", timeout=600)
    assert {r["params"]["mode"] for r in records} == {"http"}
    walls = _by_metric(records, "wall_ms_p50")
    assert sorted((r["params"]["server"], r["params"]["prior"]) for r in walls) == [("A", "gt"), ("A", "none"), ("B", "gt"), ("B", "none")]
    assert all(r["value"] > 0 for r in walls)
    assert all(r["value"] > 0 for r in _by_metric(records, "rps_1_client") + _by_metric(records, "rps_2_clients"))
