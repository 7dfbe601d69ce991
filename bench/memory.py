"""Benchmark: peak resident memory (RSS) of the service per request, up to the largest accepted.

Starts `python -m service` (default settings: the bundled model, `max_image_pixels` 1920x1200)
on a free local port and sends, one case at a time, the requests below while sampling the
server's RSS every 20 ms. The single-colour frames are the issue-21 amplification trigger (every
pixel valid: the most points per pixel); 4096x4096 is refused from its header.

    python bench/memory.py                       # table
    python bench/memory.py --json memory.json    # + records {"bench": "memory", ...}
    python bench/memory.py --cpu-threads 1       # extra flags go to `python -m service`
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

import cv2
import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from load import RssSampler, _frame_parts, start_server  # noqa: E402

from fcgf6d.metrics import format_table  # noqa: E402
from records import record, write_records  # noqa: E402


def single_colour_parts(width: int, height: int) -> dict:
    """A flat grey rgb and a constant 700 mm depth of `width` x `height` (a few KiB as PNG)."""
    fx = 1.1 * width
    rgb = cv2.imencode(".png", np.full((height, width, 3), 128, np.uint8))[1].tobytes()
    depth = cv2.imencode(".png", np.full((height, width), 700, np.uint16))[1].tobytes()
    K = {"fx": fx, "fy": fx, "cx": width / 2, "cy": height / 2}
    return {
        "rgb": ("rgb.png", rgb, "image/png"),
        "depth": ("depth.png", depth, "image/png"),
        "intrinsics": (None, json.dumps(K).encode(), "application/json"),
    }


def measure(url: str, pid: int, parts: dict, clients: int = 1, timeout_s: float = 300) -> dict:
    """Peak RSS (MiB) while `clients` send `parts` at once; wall time of the slowest and the
    answers counted by status and error code (e.g. "1 x 200, 7 x 503 overloaded")."""
    sampler = RssSampler(pid, period_s=0.02)
    sampler.start()
    time.sleep(0.1)  # one sample of the idle process before the requests
    statuses: list[str] = []
    start = time.perf_counter()

    def send() -> None:
        response = httpx.post(f"{url}/estimate", files=parts, timeout=timeout_s)
        code = response.json().get("error", {}).get("code") if response.status_code != 200 else None
        statuses.append(f"{response.status_code} {code}" if code else str(response.status_code))

    threads = [threading.Thread(target=send) for _ in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - start
    time.sleep(0.1)
    counts = {status: statuses.count(status) for status in sorted(set(statuses))}
    return {"peak_rss_mb": sampler.stop() / 2**20, "wall_s": wall, "statuses": ", ".join(f"{n} x {s}" for s, n in counts.items())}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", type=Path)
    args, server_args = parser.parse_known_args(argv)
    proc, url = start_server(server_args)
    try:
        import psutil

        model = httpx.get(f"{url}/v1/model", timeout=10).json()
        idle_mb = psutil.Process(proc.pid).memory_info().rss / 2**20
        cases = [
            ("640x480 rendered", _frame_parts((640, 480)), 1),
            ("1920x1200 rendered", _frame_parts((1920, 1200)), 1),
            ("1920x1200 single colour", single_colour_parts(1920, 1200), 1),
            ("4096x4096 single colour (refused)", single_colour_parts(4096, 4096), 1),
            ("1920x1200 single colour x4 at once", single_colour_parts(1920, 1200), 4),
        ]
        rows, records = [], [record("memory", {"model": f"{model['name']}@{model['version']}", "case": "idle"}, "rss_mb", idle_mb)]
        for name, parts, clients in cases:
            row = {"case": name, **measure(url, proc.pid, parts, clients)}
            rows.append(row)
            params = {"model": f"{model['name']}@{model['version']}", "device": model["device"], "case": name, "clients": clients}
            records += [record("memory", params, "peak_rss_mb", row["peak_rss_mb"]), record("memory", params, "wall_s", row["wall_s"])]
            print(f"{name}: {row}", file=sys.stderr)
    finally:
        proc.terminate()
        proc.wait(timeout=60)
    print(f"model {model['name']}@{model['version']} on {model['device']}; idle RSS {idle_mb:.0f} MiB")
    print(format_table(rows, floatfmt=".1f"))
    if args.json:
        write_records(args.json, records)
    return 0


if __name__ == "__main__":
    sys.exit(main())
