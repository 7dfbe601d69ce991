"""Benchmark: throughput and latency of the HTTP service under N concurrent clients.

Starts `python -m service` on a free local port (or targets --url, which must be on 127.0.0.1),
then for each concurrency level runs N clients (threads, spread over --client-processes processes)
sending POST /estimate in a loop for T seconds. Reports requests/s, p50/p95/p99 latency, errors by status and the peak RSS of the
server process (sampled every 50 ms; needs the process: started here, or --pid), and from the
server's `pose_event_loop_lag_seconds` the level's event-loop wake-ups more than 50 ms late
(`loop_stalls`) and the bucket bound that holds the latest one (`loop_lag_max_ms`).

    python bench/load.py --concurrency 1,4,8 --seconds 10                # starts a server
    python bench/load.py --url http://127.0.0.1:8000 --pid 1234 --json out.json
"""

from __future__ import annotations

import argparse
import json
import math
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from urllib.parse import urlparse

import cv2
import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fcgf6d.metrics import format_table  # noqa: E402
from records import record, write_records  # noqa: E402
from service.client import retry_delay  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
LOOPBACK = {"127.0.0.1", "localhost", "::1"}


def _frame_parts(size: tuple[int, int]) -> dict:
    """One request's parts: a rendered frame when the renderer is available, else the warm-up frame."""
    try:
        sys.path.insert(0, str(REPO / "bench"))
        from latency import DEFAULT_MODELS, render_frames

        rgb, depth, K, _ = render_frames(DEFAULT_MODELS, 1, seed=3, size=size)[0]
    except Exception as exc:  # noqa: BLE001 - any renderer problem: fall back to the synthetic frame
        from service.warmup import synthetic_frame

        print(f"renderer unavailable ({exc}); using the synthetic warm-up frame", file=sys.stderr)
        frame = synthetic_frame(*size)
        rgb = cv2.imencode(".png", cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))[1].tobytes()
        depth, K = cv2.imencode(".png", frame.depth)[1].tobytes(), frame.K
    parts = {
        "rgb": ("rgb.png", rgb, "image/png"),
        "depth": ("depth.png", depth, "image/png"),
        "intrinsics": (None, json.dumps({"K": np.asarray(K).tolist()}).encode(), "application/json"),
    }
    return parts


class RssSampler(threading.Thread):
    """Peak resident memory (bytes) of one process, sampled until stopped."""

    def __init__(self, pid: int | None, period_s: float = 0.05) -> None:
        super().__init__(daemon=True)
        self.pid, self.period_s, self.peak = pid, period_s, 0
        self._stop_event = threading.Event()

    def run(self) -> None:
        if self.pid is None:
            return
        import psutil

        proc = psutil.Process(self.pid)
        while not self._stop_event.is_set():
            try:
                self.peak = max(self.peak, proc.memory_info().rss)
            except psutil.Error:
                return
            time.sleep(self.period_s)

    def stop(self) -> int:
        self._stop_event.set()
        self.join(timeout=5)
        return self.peak


def _clients(
    url: str, parts: dict | Sequence[dict], clients: int, deadline: float, honour_retry_after: bool
) -> tuple[list[float], list[float], dict[str, int]]:
    """`clients` threads posting until `deadline` (time.monotonic, system-wide): the latencies (s)
    of 200s and of 503s, and a count per status. Several `parts`: each client cycles through
    them, client i starting at the i-th."""
    bodies = [parts] if isinstance(parts, dict) else list(parts)
    latencies: list[float] = []
    rejected: list[float] = []  # latencies of 503 answers: shedding load must be fast
    statuses: dict[str, int] = {}
    lock = threading.Lock()

    def client(offset: int) -> None:
        with httpx.Client(base_url=url, timeout=120) as http:
            sent = 0
            while time.monotonic() < deadline:
                start = time.perf_counter()
                retry_after = 0.0
                body = bodies[(offset + sent) % len(bodies)]
                sent += 1
                try:
                    response = http.post("/estimate", files=body)
                    status = str(response.status_code)
                    retry_after = float(response.headers.get("retry-after", 0)) if status == "503" else 0.0
                except httpx.TransportError as exc:
                    status = type(exc).__name__
                elapsed = time.perf_counter() - start
                with lock:
                    statuses[status] = statuses.get(status, 0) + 1
                    if status == "200":
                        latencies.append(elapsed)
                    elif status == "503":
                        rejected.append(elapsed)
                delay = retry_delay(503, retry_after, 0, math.inf) if honour_retry_after and retry_after > 0 else None
                if delay is not None:  # as PoseClient(retries=..) waits
                    time.sleep(max(0.0, min(delay, deadline - time.monotonic())))

    threads = [threading.Thread(target=client, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return latencies, rejected, statuses


def run_level(
    url: str, parts: dict | Sequence[dict], clients: int, seconds: float, honour_retry_after: bool = False, processes: int = 1
) -> dict:
    """`clients` clients posting for `seconds`; latencies of 200s and 503s and a count per status.
    With `honour_retry_after` a client waits the Retry-After of a 503 (capped by the level's end)
    before its next request, as `PoseClient(retries=..)` does. With `processes` > 1 the clients
    are spread over that many processes: in one process 24 client threads share one GIL, and a
    client's own wait for it counts in the latency it measures."""
    start = time.monotonic()
    deadline = start + seconds
    if processes <= 1:
        latencies, rejected, statuses = _clients(url, parts, clients, deadline, honour_retry_after)
    else:
        shares = [clients // processes + (i < clients % processes) for i in range(processes)]
        shares = [n for n in shares if n]
        latencies, rejected, statuses = [], [], {}
        with ProcessPoolExecutor(len(shares)) as pool:
            for lat, rej, st in pool.map(_clients, *zip(*[(url, parts, n, deadline, honour_retry_after) for n in shares])):
                latencies += lat
                rejected += rej
                for k, v in st.items():
                    statuses[k] = statuses.get(k, 0) + v
    wall = time.monotonic() - start
    lat = sorted(latencies)

    def pct(q: float) -> float:
        return lat[min(len(lat) - 1, int(q * len(lat)))] * 1e3 if lat else float("nan")

    return {
        "clients": clients,
        "requests": sum(statuses.values()),
        "ok": len(lat),
        "errors": sum(statuses.values()) - len(lat),
        "rps": len(lat) / wall,
        "p50_ms": statistics.median(lat) * 1e3 if lat else float("nan"),
        "p95_ms": pct(0.95),
        "p99_ms": pct(0.99),
        "p50_503_ms": statistics.median(rejected) * 1e3 if rejected else float("nan"),
        "p99_503_ms": sorted(rejected)[min(len(rejected) - 1, int(0.99 * len(rejected)))] * 1e3 if rejected else float("nan"),
        "max_503_ms": max(rejected) * 1e3 if rejected else float("nan"),
        "statuses": statuses,
    }


def loop_lag_buckets(url: str) -> dict[float, float]:
    """{upper bound s: cumulative count} of the server's `pose_event_loop_lag_seconds` (empty for
    a server without it)."""
    from prometheus_client.parser import text_string_to_metric_families

    text = httpx.get(f"{url}/metrics", timeout=10).text
    return {
        float(sample.labels["le"]): sample.value
        for family in text_string_to_metric_families(text)
        if family.name == "pose_event_loop_lag_seconds"
        for sample in family.samples
        if sample.name.endswith("_bucket")
    }


def loop_lag_summary(before: dict[float, float], after: dict[float, float], stall_s: float = 0.05) -> dict[str, float]:
    """The level's event-loop wake-ups later than `stall_s`, and the smallest bucket bound (ms)
    that holds every wake-up of the level (nan without the metric)."""
    if not after:
        return {"loop_stalls": float("nan"), "loop_lag_max_ms": float("nan")}
    delta = {le: after[le] - before.get(le, 0.0) for le in sorted(after)}
    total = delta[math.inf]
    over = total - max((n for le, n in delta.items() if le <= stall_s), default=0.0)
    bound = next((le for le, n in delta.items() if n >= total), math.inf)
    return {"loop_stalls": over, "loop_lag_max_ms": bound * 1e3}


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def start_server(extra: list[str]) -> tuple[subprocess.Popen, str]:
    port = _free_port()
    # stderr goes to a file, not a pipe nobody reads: under overload every 503 logs a warning,
    # and a full pipe would block the server's event loop on its next log line.
    log = tempfile.TemporaryFile(mode="w+")
    proc = subprocess.Popen(
        [sys.executable, "-m", "service", "--port", str(port), "--log-level", "warning", *extra],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=log,
        text=True,
    )
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            log.seek(0)
            raise SystemExit(f"the server exited: {log.read()[-2000:]}")
        try:
            if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                return proc, url
        except httpx.TransportError:
            pass
        time.sleep(0.25)
    proc.kill()
    raise SystemExit("the server was not ready within 300 s")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--url", help="a running server on 127.0.0.1 (default: start one)")
    parser.add_argument("--pid", type=int, help="the running server's pid, for its peak RSS")
    parser.add_argument("--concurrency", default="1,4,8", help="comma list of client counts")
    parser.add_argument("--seconds", type=float, default=10.0, help="duration of each level (at most 600)")
    parser.add_argument("--objects", type=int, default=0, help="ask for the first N objects of the catalogue (0 = every object)")
    parser.add_argument("--size", default="640x480")
    parser.add_argument("--honour-retry-after", action="store_true", help="clients wait a 503's Retry-After before retrying")
    parser.add_argument("--client-processes", type=int, default=1, help="spread the clients over this many processes")
    parser.add_argument("--json", type=Path)
    args, server_args = parser.parse_known_args(argv)  # the rest goes to `python -m service`
    if not 0 < args.seconds <= 600:
        parser.error("--seconds must be in (0, 600]")
    proc = None
    if args.url:
        if urlparse(args.url).hostname not in LOOPBACK:
            parser.error("--url must point at this machine (127.0.0.1): the load test is local only")
        url, pid = args.url.rstrip("/"), args.pid
    else:
        proc, url = start_server(server_args)
        pid = proc.pid
    try:
        model = httpx.get(f"{url}/v1/model", timeout=10).json()
        objects = [o["id"] for o in httpx.get(f"{url}/v1/objects", timeout=10).json()["objects"]]
        width, height = (int(v) for v in args.size.split("x"))
        parts = _frame_parts((width, height))
        if args.objects:
            parts["objects"] = (None, json.dumps(objects[: args.objects]).encode(), "text/plain")
        rows, records = [], []
        for clients in (int(v) for v in args.concurrency.split(",")):
            sampler = RssSampler(pid)
            sampler.start()
            lag_before = loop_lag_buckets(url)
            row = run_level(url, parts, clients, args.seconds, args.honour_retry_after, args.client_processes)
            row["peak_rss_mb"] = sampler.stop() / 2**20 if pid else float("nan")
            row.update(loop_lag_summary(lag_before, loop_lag_buckets(url)))
            statuses = row.pop("statuses")
            rows.append(row)
            params = {
                "model": f"{model['name']}@{model['version']}",
                "device": model["device"],
                "clients": clients,
                "seconds": args.seconds,
                "objects": args.objects or len(objects),
                "size": args.size,
                "honour_retry_after": args.honour_retry_after,
                "client_processes": args.client_processes,
            }
            metrics = ("rps", "p50_ms", "p95_ms", "p99_ms", "errors", "p50_503_ms", "p99_503_ms", "max_503_ms", "peak_rss_mb")
            for metric in (*metrics, "loop_stalls", "loop_lag_max_ms"):
                if math.isfinite(row[metric]):  # no peak RSS for a --url server without --pid
                    records.append(record("load", params, metric, row[metric]))
            print(f"{clients} clients: {row['rps']:.2f} req/s, statuses {statuses}", file=sys.stderr)
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(timeout=60)
    print(f"model {model['name']}@{model['version']} on {model['device']}, {args.seconds:.0f} s per level")
    print(format_table(rows, floatfmt=".1f"))
    if args.json:
        write_records(args.json, records)
    return 0


if __name__ == "__main__":
    sys.exit(main())
