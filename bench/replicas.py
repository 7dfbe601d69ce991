"""Benchmark: N service replicas behind a load balancer hot-reload a new alias in an S3 bucket.

Everything runs here, on loopback, as real processes: an S3 server (moto's standalone server), the
bucket seeded with the bundled production version (`model_store.copy`), N ``python -m service``
replicas following ``lmo@production`` in it (each with its own verified local cache), and a small
round-robin load balancer that, like Envoy in the compose `scale` profile, sends requests only to
replicas whose GET /readyz answered 200 at its last check. C client threads post one rendered frame
(one object with its detection box) through the balancer in a loop. After `--before` seconds a new
version (the same networks, republished) is published, then `production` moved to it; the bench
records when each replica starts answering with it (polling each one's /v1/model) and keeps the
load on for `--after` seconds after the last one switched.

Reports: requests, failed requests (any answer but 200, any transport error), the switch time of
every replica after the alias moved (goal: all within 2 poll intervals), latency percentiles.

    python bench/replicas.py --replicas 3 --clients 4 --poll-s 2 --json runs/bench/replicas.json
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import IO

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fcgf6d.metrics import format_table  # noqa: E402
from records import record, write_records  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
BUCKET = "models"
S3_ENV = {"AWS_ACCESS_KEY_ID": "bench", "AWS_SECRET_ACCESS_KEY": "bench", "AWS_DEFAULT_REGION": "us-east-1"}


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _wait(predicate, timeout_s: float, what: str, proc: subprocess.Popen | None = None) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise SystemExit(f"{what}: the process exited with {proc.returncode}")
        try:
            if predicate():
                return
        except httpx.TransportError:
            pass
        time.sleep(0.1)
    raise SystemExit(f"timed out after {timeout_s:.0f} s waiting for {what}")


class Balancer(ThreadingHTTPServer):
    """Round robin over the backends whose /readyz answered 200 at the last check (every `check_s`)."""

    daemon_threads = True

    def __init__(self, backends: list[str], check_s: float = 0.5) -> None:
        super().__init__(("127.0.0.1", 0), _Proxy)
        self.backends, self.check_s = backends, check_s
        self.ready: list[str] = []
        self._turn = itertools.count()
        self._stop = threading.Event()
        self._local = threading.local()
        threading.Thread(target=self._check, daemon=True).start()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server_address[1]}"

    def _check(self) -> None:
        with httpx.Client(timeout=2) as client:
            while not self._stop.is_set():
                ready = []
                for backend in self.backends:
                    try:
                        if client.get(f"{backend}/readyz").status_code == 200:
                            ready.append(backend)
                    except httpx.TransportError:
                        pass
                self.ready = ready
                self._stop.wait(self.check_s)

    def pick(self) -> str | None:
        ready = self.ready
        return ready[next(self._turn) % len(ready)] if ready else None

    def client(self) -> httpx.Client:
        if not hasattr(self._local, "client"):
            self._local.client = httpx.Client(timeout=120)
        return self._local.client

    def stop(self) -> None:
        self._stop.set()
        self.shutdown()
        self.server_close()


class _Proxy(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"

    def _forward(self) -> None:
        server: Balancer = self.server  # type: ignore[assignment]
        body = self.rfile.read(int(self.headers.get("Content-Length", 0)))
        backend = server.pick()
        if backend is None:
            status, headers, content = 503, {"content-type": "application/json"}, b'{"error": {"code": "no_ready_replica"}}'
        else:
            try:
                answer = server.client().request(
                    self.command,
                    f"{backend}{self.path}",
                    content=body,
                    headers={k: v for k, v in self.headers.items() if k.lower() in ("content-type", "accept")},
                )
                status, headers, content = answer.status_code, {"content-type": answer.headers.get("content-type", "")}, answer.content
            except httpx.TransportError:
                status, headers, content = 502, {"content-type": "application/json"}, b'{"error": {"code": "bad_gateway"}}'
        self.send_response(status)
        for key, value in headers.items():
            self.send_header(key, value)
        self.send_header("Content-Length", str(len(content)))
        self.end_headers()
        self.wfile.write(content)

    do_GET = do_POST = _forward

    def log_message(self, *args: object) -> None:  # quiet
        pass


def _seed_bucket(s3_url: str, root: str) -> str:
    """Copy the bundled production version into `root`; return its ref (lmo@N)."""
    import boto3

    from model_store import ModelStore
    from model_store.copy import copy_store

    boto3.client("s3", endpoint_url=s3_url).create_bucket(Bucket=BUCKET)
    bundled = ModelStore(REPO / "model_store" / "bundled")
    copy_store(bundled, ModelStore(root), ref="lmo@production")
    return ModelStore(root).resolve("lmo@production").ref


def _republish(root: str) -> int:
    """Publish the production version's files again as a new version (not promoted yet)."""
    from model_store import STORE_KEYS, ModelStore

    store = ModelStore(root)
    current = store.resolve("lmo@production")
    manifest = store.read_manifest(current)
    files = {name: store.read_bytes(current, name) for name in manifest["files"]}
    extra = {k: v for k, v in manifest.items() if k not in STORE_KEYS}
    return store.publish("lmo", files, {**extra, "republished_by": "bench/replicas.py"})


def _request_parts() -> dict:
    sys.path.insert(0, str(REPO / "bench"))
    from latency import DEFAULT_MODELS, render_frames

    rgb, depth, K, boxes = render_frames(DEFAULT_MODELS, 1, seed=3, size=(640, 480), scene_objects=3)[0]
    box = boxes[0]
    return {
        "rgb": ("rgb.png", rgb, "image/png"),
        "depth": ("depth.png", depth, "image/png"),
        "intrinsics": (None, json.dumps({"K": K.tolist()}).encode(), "application/json"),
        "objects": (None, json.dumps([box.object_id]).encode(), "application/json"),
        "detections": (None, json.dumps([{"object_id": box.object_id, "bbox": list(box.bbox)}]).encode(), "application/json"),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--replicas", type=int, default=3)
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--poll-s", type=float, default=2.0, help="the replicas' POSE_RELOAD_POLL_S")
    parser.add_argument("--before", type=float, default=5.0, help="seconds of load before the alias moves")
    parser.add_argument("--after", type=float, default=5.0, help="seconds of load after the last replica switched")
    parser.add_argument("--logs", type=Path, help="write each replica's JSON log (level info) to DIR/replica-<i>.log")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    if not (1 <= args.replicas <= 8 and 1 <= args.clients <= 16 and args.poll_s > 0):
        parser.error("want 1-8 replicas, 1-16 clients and --poll-s > 0")

    procs: list[subprocess.Popen] = []
    work = Path(tempfile.mkdtemp(prefix="bench-replicas-"))
    s3_port = _free_port()
    s3_url = f"http://127.0.0.1:{s3_port}"
    env = {**os.environ, **S3_ENV, "AWS_ENDPOINT_URL": s3_url, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    os.environ.update({**S3_ENV, "AWS_ENDPOINT_URL": s3_url})
    balancer = None
    try:
        procs.append(
            subprocess.Popen(
                [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(s3_port)],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                env=env,
            )
        )
        _wait(lambda: httpx.get(s3_url, timeout=1).status_code < 500, 60, "the S3 server", procs[0])
        root = f"s3://{BUCKET}/bench"
        first = _seed_bucket(s3_url, root)
        parts = _request_parts()
        urls = []
        start_load = time.perf_counter()
        for i in range(args.replicas):
            port = _free_port()
            replica_env = {**env, "POSE_MODEL_CACHE": str(work / f"cache-{i}")}
            log: int | IO[str] = subprocess.DEVNULL
            if args.logs:
                args.logs.mkdir(parents=True, exist_ok=True)
                log = open(args.logs / f"replica-{i}.log", "w")  # noqa: SIM115 - closed with the process
            procs.append(
                subprocess.Popen(
                    [
                        sys.executable,
                        "-m",
                        "service",
                        "--host",
                        "127.0.0.1",
                        "--port",
                        str(port),
                        "--model-store",
                        root,
                        "--model",
                        "lmo@production",
                        "--device",
                        "cpu",
                        "--reload-poll-s",
                        str(args.poll_s),
                        "--cpu-threads",
                        "1",
                        "--solve-workers",
                        "1",
                        "--log-level",
                        "info" if args.logs else "warning",
                    ],
                    cwd=REPO,
                    env=replica_env,
                    stdout=log,
                    stderr=log,
                )
            )
            urls.append(f"http://127.0.0.1:{port}")
        for url, proc in zip(urls, procs[1:]):
            _wait(lambda url=url: httpx.get(f"{url}/readyz", timeout=2).status_code == 200, 300, f"{url} ready", proc)
        startup_s = time.perf_counter() - start_load
        balancer = Balancer(urls)
        threading.Thread(target=balancer.serve_forever, daemon=True).start()
        _wait(lambda: len(balancer.ready) == len(urls), 30, "the balancer to see every replica ready")

        answers: list[tuple[float, int | str, str | None, float]] = []
        stop = threading.Event()
        lock = threading.Lock()

        def client() -> None:
            with httpx.Client(base_url=balancer.url, timeout=120) as http:
                while not stop.is_set():
                    t0 = time.perf_counter()
                    try:
                        response = http.post("/estimate", files=parts)
                        status: int | str = response.status_code
                        version = response.json()["model"]["version"] if status == 200 else None
                    except (httpx.TransportError, ValueError) as exc:
                        status, version = type(exc).__name__, None
                    with lock:
                        answers.append((t0, status, version, time.perf_counter() - t0))

        threads = [threading.Thread(target=client, daemon=True) for _ in range(args.clients)]
        for thread in threads:
            thread.start()
        time.sleep(args.before)
        new_version = _republish(root)
        from model_store import ModelStore

        moved_at = time.perf_counter()  # switch times count from the alias move, not the upload
        ModelStore(root).promote("lmo", new_version, "production", verify=False)
        switched: dict[str, float] = {}
        deadline = moved_at + 60 + 4 * args.poll_s
        with httpx.Client(timeout=5) as http:
            while len(switched) < len(urls) and time.perf_counter() < deadline:
                for url in urls:
                    if url not in switched and http.get(f"{url}/v1/model").json()["version"] == str(new_version):
                        switched[url] = time.perf_counter() - moved_at
                time.sleep(0.05)
        time.sleep(args.after)
        stop.set()
        for thread in threads:
            thread.join(timeout=120)
    finally:
        if balancer is not None:
            balancer.stop()
        for proc in reversed(procs):
            proc.terminate()
        for proc in procs:
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()

    failed = [a for a in answers if a[1] != 200]
    latencies = sorted(a[3] for a in answers if a[1] == 200)
    after = [a for a in answers if a[0] > moved_at + max(switched.values(), default=0.0) and a[1] == 200]
    switch = sorted(switched.values())
    row = {
        "replicas": args.replicas,
        "clients": args.clients,
        "poll_s": args.poll_s,
        "requests": len(answers),
        "failed": len(failed),
        "switched": len(switch),
        "switch_max_s": max(switch, default=float("nan")),
        "switch_min_s": min(switch, default=float("nan")),
        "goal_s": 2 * args.poll_s,
        "p50_ms": statistics.median(latencies) * 1e3 if latencies else float("nan"),
        "p95_ms": latencies[int(0.95 * (len(latencies) - 1))] * 1e3 if latencies else float("nan"),
        "rps": len(latencies) / (answers[-1][0] - answers[0][0]) if len(answers) > 1 else float("nan"),
        "startup_s": startup_s,
    }
    stale = sum(1 for a in after if a[2] != str(new_version))
    print(f"{first} -> lmo@{new_version}; {len(after)} answers after the last switch, {stale} of them by the old version")
    if failed:
        print(f"failed answers: {sorted({str(a[1]) for a in failed})}", file=sys.stderr)
    print(format_table([row], floatfmt=".2f"))
    if args.json:
        params = {
            "replicas": args.replicas,
            "clients": args.clients,
            "poll_s": args.poll_s,
            "model": first,
            "device": "cpu",
            "balancer": "round robin over ready replicas",
        }
        metrics = ["requests", "failed", "switched", "switch_max_s", "switch_min_s", "p50_ms", "p95_ms", "rps", "startup_s"]
        write_records(
            args.json,
            [record("replicas", params, m, row[m]) for m in metrics if row[m] == row[m]]
            + [record("replicas", params, "stale_after_switch", stale)],
        )
    return 0 if not failed and len(switch) == args.replicas else 1


if __name__ == "__main__":
    sys.exit(main())
