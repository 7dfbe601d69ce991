"""Latency and throughput of running servers through HTTP (`bench/latency.py --url URL [--url URL2]`).

Every request is a rendered 640x480 frame (the project's renderer, LM-O models) sent as a client
would: PNG images, intrinsics and, with boxes, the ground-truth visible boxes of its instances.
With two URLs the requests alternate between the servers (A, B, A, B, ...), so that two revisions
run in the same minutes on the same machine and drift of the machine hits both alike.

    make serve PORT=8001 &                                  # revision A
    (cd ../other-rev && make serve PORT=8002) &             # revision B
    python bench/latency.py --url http://127.0.0.1:8001 --url http://127.0.0.1:8002 --repeats 5

Per server and prior (no boxes / boxes) the table gives the median and max wall time of one request
from the client's side (encoding excluded: the bytes are built once), the server's own stage
medians (`timings_ms` of the answers) and, with `--clients 2`, the throughput of that many clients
sending at once against one client alone (`bench/load.py`'s clients, `--throughput-seconds` each).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Sequence
from typing import Any

import httpx
from load import run_level

from fcgf6d.estimator import Detection
from service.client import encode_request

__all__ = ["http_rows"]

Parts = dict[str, tuple[str | None, bytes, str]]


def request_parts(frame: tuple[bytes, bytes, Any, list[Detection]], prior: str, objects: int) -> Parts:
    """The multipart parts of one request for `frame` (rgb PNG, depth PNG, K, boxes): without
    boxes every object is asked for; with `prior` "gt" the first `objects` boxes are sent and only
    their objects asked for (as a client with a detector would)."""
    rgb, depth, K, boxes = frame
    if prior == "gt":
        sent = [{"object_id": d.object_id, "bbox": list(d.bbox)} for d in boxes[:objects]]
        asked = sorted({d.object_id for d in boxes[:objects]})
        return encode_request(rgb, depth, K, depth_scale=1.0, objects=asked, detections=sent)
    return encode_request(rgb, depth, K, depth_scale=1.0)


def post(client: httpx.Client, parts: Parts) -> tuple[float, dict[str, float]]:
    """One POST /estimate: (wall seconds, the answer's timings_ms); raises on a non-200."""
    start = time.perf_counter()
    response = client.post("/estimate", files=parts)
    wall = time.perf_counter() - start
    if response.status_code != 200:
        raise RuntimeError(f"{client.base_url} answered {response.status_code}: {response.text[:300]}")
    return wall, {k: float(v) for k, v in response.json().get("timings_ms", {}).items()}


def _throughput(url: str, parts: Sequence[Parts], clients: int, seconds: float) -> float:
    """Requests per second of `clients` clients cycling through `parts` for `seconds`
    (`bench/load.py`'s clients); raises when any answer is not a 200."""
    level = run_level(url, parts, clients, seconds)
    if level["errors"]:
        raise RuntimeError(f"throughput run against {url} with {clients} clients: answers {level['statuses']}")
    return float(level["rps"])


def http_rows(
    urls: Sequence[str],
    frames: Sequence[tuple[bytes, bytes, Any, list[Detection]]],
    priors: Sequence[str],
    objects: int,
    repeats: int,
    clients: int,
    throughput_s: float = 20.0,
    timeout_s: float = 120.0,
) -> tuple[list[dict[str, Any]], list[tuple[dict[str, Any], str, float]]]:
    """The table rows and (params, metric, value) measurements of the servers at `urls`.

    One warm-up request per server and frame, then `repeats` rounds; in each round every frame
    goes to every server in turn (interleaved). With `clients` > 1, each server's throughput with
    one client and with `clients`, `throughput_s` seconds each."""
    rows: list[dict[str, Any]] = []
    measured: list[tuple[dict[str, Any], str, float]] = []
    sessions = {url: httpx.Client(base_url=url, timeout=timeout_s) for url in urls}
    try:
        for prior in priors:
            parts = [request_parts(frame, prior, objects) for frame in frames]
            walls: dict[str, list[float]] = {url: [] for url in urls}
            stages: dict[str, list[dict[str, float]]] = {url: [] for url in urls}
            for url in urls:
                for p in parts:
                    post(sessions[url], p)  # warm-up
            for _ in range(repeats):
                for p in parts:
                    for url in urls:
                        wall, timings = post(sessions[url], p)
                        walls[url].append(wall)
                        stages[url].append(timings)
            for label, url in zip("ABCDEFGH", urls):
                params = {"url": url, "server": label, "prior": prior, "objects": objects, "frames": len(frames), "repeats": repeats}
                row: dict[str, Any] = {"server": label, "prior": prior, "wall_ms_p50": 1e3 * statistics.median(walls[url])}
                row["wall_ms_max"] = 1e3 * max(walls[url])
                for stage in ("preprocess", "proposals", "network", "proposal_crops", "registration", "total"):
                    values = [t[stage] for t in stages[url] if stage in t]
                    if values:
                        row[f"{stage}_ms"] = statistics.median(values)
                if clients > 1:
                    one = _throughput(url, parts, 1, throughput_s)
                    many = _throughput(url, parts, clients, throughput_s)
                    row["rps_1"], row[f"rps_{clients}"], row["speedup"] = one, many, many / one
                    measured += [(params, "rps_1_client", one), (params, f"rps_{clients}_clients", many)]
                measured += [(params, k, float(v)) for k, v in row.items() if k.endswith("_ms") or k.startswith("wall_")]
                rows.append(row)
    finally:
        for session in sessions.values():
            session.close()
    return rows, measured
