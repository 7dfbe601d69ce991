"""The benchmarks run end to end on tiny settings and write the records the README promises.

Each script runs as a user runs it (``python bench/x.py ... --json PATH``, a subprocess); the test
checks the record shape with ``bench/records.py`` and that the numbers mean what they say
(success rates in [0, 1], positive times, one record per case asked for). Timings themselves are
not asserted: speed goes in the benchmarks, not in tests.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from paths import LMO_MODELS

pytestmark = pytest.mark.model

REPO = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("bench_records", REPO / "bench" / "records.py")
assert _spec is not None and _spec.loader is not None
records_module = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(records_module)


def _run_bench(script: str, *args: str, out: Path, timeout: float = 300) -> list[dict]:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, str(REPO / "bench" / script), *args, "--json", str(out)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip(), "a bench prints its table"
    records = json.loads(out.read_text())
    records_module.check_records(records)
    assert records and {r["bench"] for r in records} == {script.removesuffix(".py")}
    return records


def _by_metric(records: list[dict], metric: str) -> list[dict]:
    return [r for r in records if r["metric"] == metric]


def test_check_records_names_the_bad_record() -> None:
    good = records_module.record("x", {"a": 1}, "time_ms", 3)
    records_module.check_records([good])
    for bad, message in (
        ({**good, "value": float("nan")}, "record 1: value must be a finite number"),
        ({**good, "value": "3"}, "record 1: value must be a finite number"),
        ({**good, "metric": ""}, "record 1: bench and metric"),
        ({**good, "params": [1]}, "record 1: params must be an object"),
        ({"bench": "x", "metric": "m", "value": 1}, "record 1: want keys"),
    ):
        with pytest.raises(ValueError, match=message):
            records_module.check_records([good, bad])
    with pytest.raises(ValueError, match="must be a list"):
        records_module.check_records("not records")  # type: ignore[arg-type]


@pytest.mark.slow
def test_registration_bench_compares_both_backends(tmp_path: Path) -> None:
    records = _run_bench(
        "registration.py",
        "--models",
        str(LMO_MODELS),
        "--objects",
        "1",
        "--trials",
        "2",
        "--iterations",
        "300",
        "--pairs",
        "300",
        "--inlier-ratios",
        "0.5",
        "--devices",
        "cpu",
        "--repeats",
        "1",
        "--threads",
        "1",
        out=tmp_path / "r.json",
    )
    success = _by_metric(records, "success_rate")
    assert {r["params"]["backend"] for r in success} == {"torch", "open3d"}
    # Half the pairs right and 300 triples: both recover the poses (the torch backend runs both
    # samplings).
    assert all(r["value"] == 1.0 for r in success), success
    assert all(r["value"] > 0 for r in _by_metric(records, "time_ms_median"))


@pytest.mark.slow
def test_sparse_conv_bench_reports_time_and_memory(tmp_path: Path) -> None:
    records = _run_bench(
        "sparse_conv.py",
        "--net",
        "MinkUNet14-small",
        "--voxels",
        "2000",
        "--repeats",
        "1",
        "--passes",
        "forward",
        "--devices",
        "cpu",
        "--threads",
        "1",
        out=tmp_path / "s.json",
    )
    assert sorted(r["metric"] for r in records) == ["cpu_ms_median", "latency_ms_median", "peak_rss_mb"]
    assert all(r["value"] > 0 for r in records) and records[0]["params"]["voxels"] == 2000


@pytest.mark.slow
def test_synth_bench_counts_frames(tmp_path: Path) -> None:
    records = _run_bench(
        "synth.py",
        "--models",
        str(LMO_MODELS),
        "--frames",
        "2",
        "--frames-per-scene",
        "2",
        "--size",
        "160x120",
        "--workers",
        "1",
        out=tmp_path / "y.json",
    )
    fps = _by_metric(records, "frames_per_s")
    assert sorted(r["params"]["write"] for r in fps) == [False, True]
    assert all(r["params"]["frames"] == 2 and r["value"] > 0 for r in fps)


def _tiny_latency_args() -> list[str]:
    """bench/latency.py on one boxed object, one small frame, one run, 1 CPU thread."""
    return [
        "--models-dir",
        str(LMO_MODELS),
        "--objects",
        "1",
        "--scene-points",
        "2000",
        "--frames",
        "1",
        "--repeats",
        "1",
        "--size",
        "320x240",
        "--devices",
        "cpu",
        "--threads",
        "1",
        "--prior",
        "gt",
    ]


@pytest.mark.slow
def test_latency_bench_times_every_stage(tmp_path: Path) -> None:
    records = _run_bench("latency.py", *_tiny_latency_args(), out=tmp_path / "l.json")
    p50 = {r["metric"]: r["value"] for r in records if r["metric"].endswith("_ms_p50")}
    assert {"decode_ms_p50", "preprocess_ms_p50", "network_ms_p50", "total_ms_p50"} <= set(p50), sorted(p50)
    assert p50["total_ms_p50"] >= p50["network_ms_p50"] > 0


@pytest.mark.slow
def test_latency_bench_applies_estimator_settings_and_refuses_bad_ones(tmp_path: Path) -> None:
    """`--estimator` lays settings over the checkpoint's: with `fallback` off no time goes to it,
    and the records say which settings ran; a bad value, or a retired setting asked for, exits 2
    naming it."""
    args = _tiny_latency_args()
    records = _run_bench("latency.py", *args, "--estimator", '{"fallback": false, "ransac_iterations": 50}', out=tmp_path / "off.json")
    assert all(r["params"]["estimator"] == {"fallback": False, "ransac_iterations": 50} for r in records)
    p50 = {r["metric"]: r["value"] for r in records if r["metric"].endswith("_ms_p50")}
    assert p50["fallback_ms_p50"] == 0 and p50["registration_ms_p50"] > 0, p50
    for bad, named in (('{"fallback": 3}', "fallback"), ('{"recentre": true}', "recentre")):
        proc = subprocess.run(
            [sys.executable, str(REPO / "bench" / "latency.py"), "--estimator", bad],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert proc.returncode == 2 and "--estimator" in proc.stderr and named in proc.stderr, proc.stderr


@pytest.mark.slow
def test_proposal_recall_bench_counts_each_visible_instance(one_frame_split: Path, tmp_path: Path) -> None:
    """Every instance at least 30 % visible is counted once under its object; recall is a share,
    the first-ranked proposal's never above any proposal's, and a wider radius never finds fewer."""
    from training.bop import BopSplit

    sample = BopSplit(one_frame_split)[0]
    visible = [i for i in sample.instances if i.visib_fract >= 0.3]
    by_radius = {}
    for radius in ("0.25", "1.0"):
        records = _run_bench("proposal_recall.py", "--split", str(one_frame_split), "--radius", radius, out=tmp_path / f"{radius}.json")
        values = {(r["params"]["object"], r["metric"]): r["value"] for r in records}
        by_radius[radius] = values
        assert all(0 <= values[(o, "recall@1")] <= values[(o, "recall")] <= 1 for o, m in values if m == "recall")
    assert by_radius["1.0"][("all", "recall")] >= by_radius["0.25"][("all", "recall")]
    objects = {o for o, _ in by_radius["0.25"]} - {"all"}
    assert len(objects) == len({i.obj_id for i in visible}) and len(visible) > 0
    for bad, named in ((["--radius", "0"], "--radius"), (["--estimator", '{"proposal": {"chroma_bins": 2}}'], "chroma_bins")):
        proc = subprocess.run(
            [sys.executable, str(REPO / "bench" / "proposal_recall.py"), "--split", str(one_frame_split), *bad],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert proc.returncode == 2 and named in proc.stderr, proc.stderr


@pytest.mark.slow
def test_accuracy_bench_runs_both_methods_on_a_rendered_split(one_frame_split: Path, tmp_path: Path) -> None:
    from fcgf6d.registration import ConfidenceModel

    section = tmp_path / "confidence.json"  # a calibration tried unpublished (--confidence)
    section.write_text(json.dumps({"model": ConfidenceModel.default().model_dump(mode="json"), "threshold": 0.5}))
    records = _run_bench(
        "accuracy.py",
        "--split",
        str(one_frame_split),
        "--model",
        "lmo@production",
        "--prior",
        "gt",
        "--max-frames",
        "1",
        "--threads",
        "1",
        "--confidence",
        str(section),
        out=tmp_path / "a.json",
    )
    add = _by_metric(records, "ADD(S)-0.1d")
    assert {r["params"]["method"] for r in add} == {"fcgf6d", "fpfh_ransac_icp"}
    assert all(0.0 <= r["value"] <= 1.0 for r in add)
    assert all(r["params"]["model"].startswith("lmo@") for r in records)
    assert {r["params"].get("confidence") for r in add if r["params"]["method"] == "fcgf6d"} == {str(section)}


@pytest.mark.slow
def test_accuracy_bench_refuses_a_bad_estimator_setting(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, str(REPO / "bench" / "accuracy.py"), "--split", str(tmp_path), "--estimator", '{"hypotheses": 0}'],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and "--estimator" in proc.stderr and "hypotheses" in proc.stderr, proc.stderr


@pytest.mark.slow
def test_load_bench_against_a_server_it_starts(tmp_path: Path) -> None:
    records = _run_bench(
        "load.py",
        "--concurrency",
        "1,2",
        "--client-processes",
        "2",
        "--seconds",
        "2",
        "--objects",
        "1",
        "--size",
        "320x240",
        out=tmp_path / "d.json",
    )
    values = {r["metric"]: r["value"] for r in records}
    assert values["errors"] == 0 and values["rps"] > 0 and values["p99_ms"] >= values["p50_ms"] > 0
    assert values["peak_rss_mb"] > 100  # the server's model and torch, sampled by pid
    # The server's event-loop probe, read from /metrics (missing keys: the server did not export it).
    assert values["loop_stalls"] >= 0 and values["loop_lag_max_ms"] >= 1.0  # 1 ms: the smallest bucket
    assert records[0]["params"]["clients"] == 1 and records[0]["params"]["model"].startswith("lmo@")
    # Two clients in two processes: both levels measured, each request counted once.
    assert {r["params"]["clients"] for r in records} == {1, 2} and {r["params"]["client_processes"] for r in records} == {2}


def test_request_cost_bench_measures_each_case_on_a_fresh_server(tmp_path: Path) -> None:
    # Cases 0 and 4 (one object without a box; one box) and 2 clients at once of one box.
    records = _run_bench(
        "request_cost.py", "--cases", "0,4", "--concurrent", "2", "--concurrent-case", "1,0,1", out=tmp_path / "c.json", timeout=600
    )
    walls = _by_metric(records, "wall_s")
    assert len(walls) == 3 and all(r["value"] > 0 for r in walls)
    extra = _by_metric(records, "extra_rss_mb")
    assert len(extra) == 2 and all(r["value"] > 0 for r in extra)  # a request adds memory above idle
    assert {(r["params"]["boxes"], r["params"]["free_objects"]) for r in extra} == {(0, 1), (1, 0)}
    assert _by_metric(records, "peak_rss_mb")[0]["value"] > 300  # the server's model and torch


def test_sensor_stats_bench_compares_real_frames_with_renders(tmp_path: Path) -> None:
    records = _run_bench("sensor_stats.py", "--renders", "1", out=tmp_path / "s.json")
    by_source = {(r["params"]["source"], r["metric"]): r["value"] for r in records}
    assert {r["params"]["frames"] for r in records if r["params"]["source"] == "real"} == {2}  # both real frames
    for source in ("real", "render"):
        assert 0 <= by_source[(source, "missing")] <= 1 and 0 <= by_source[(source, "saturation")] <= 1
        assert 0 < by_source[(source, "plane_noise_mm")] < 20  # a table plane within millimetres
    assert by_source[("real", "missing_bright")] > 0  # the real sensor loses depth on bright, shiny surfaces
    # The sensor model of the sensor split: highlights that saturate and lose their depth, as the real ones do.
    config = REPO / "training" / "configs" / "synth_sensor_real.json"
    shiny = _run_bench("sensor_stats.py", "--renders", "1", "--config", str(config), out=tmp_path / "c.json")
    rendered = {r["metric"]: r["value"] for r in shiny if r["params"]["source"] == "render"}
    assert {r["params"]["config"] for r in shiny if r["params"]["source"] == "render"} == {str(config)}
    assert rendered["missing_bright"] > 0.5 and ("render", "missing_bright") not in by_source  # the default renders never saturate
