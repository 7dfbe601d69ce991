"""Benchmark: what one request costs the service in time and memory, by its shape.

Starts `python -m service` on the bundled model (admission limits lifted, so that every shape is
served) and sends each case alone, one at a time, while sampling the server's RSS every 20 ms.
Cases vary the image size, the detection boxes (random 60-140 px boxes: every pose is doubtful,
so every box also takes its fallback crops, the worst case) and the objects searched without a
box, and `max_instances`. For each case it prints the work `service.cost.request_work` predicts
(crops through the network, searches) beside the wall time and the peak RSS above idle, then the
least-squares fit of time and memory on that work: the coefficients `service.cost` uses.

    python bench/request_cost.py                      # table + fit
    python bench/request_cost.py --json cost.json     # + records {"bench": "request_cost", ...}
    python bench/request_cost.py --concurrent 8       # also: 8 clients at once of the largest admissible case
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from load import _frame_parts, start_server  # noqa: E402
from memory import measure  # noqa: E402

from fcgf6d.metrics import format_table  # noqa: E402
from records import record, write_records  # noqa: E402

LMO_IDS = (1, 5, 6, 8, 9, 10, 11, 12)


def random_boxes(count: int, width: int, height: int, seed: int = 0) -> list[dict]:
    """`count` boxes of 60-140 px at random places, cycling through the LM-O objects."""
    rng = np.random.default_rng(seed)
    boxes = []
    for i in range(count):
        w, h = (int(v) for v in rng.integers(60, 141, size=2))
        x, y = int(rng.integers(0, width - w)), int(rng.integers(0, height - h))
        boxes.append({"object_id": LMO_IDS[i % len(LMO_IDS)], "bbox": [x, y, w, h]})
    return boxes


def case_parts(frame: dict, size: tuple[int, int], boxes: int, free_objects: int, instances: int) -> dict:
    """The parts of one case: `boxes` random boxes, `free_objects` more objects without one."""
    detections = random_boxes(boxes, *size)
    boxed = sorted({d["object_id"] for d in detections})
    free = [i for i in LMO_IDS if i not in boxed][:free_objects]
    parts = dict(frame)
    text = {"objects": json.dumps(boxed + free), "max_instances": str(instances)}
    if detections:
        text["detections"] = json.dumps(detections)
    parts.update({k: (None, v.encode(), "text/plain") for k, v in text.items()})
    return parts


CASES = [  # (size, boxes, objects without a box, max_instances)
    ((640, 480), 0, 1, 1),
    ((640, 480), 0, 8, 1),
    ((640, 480), 0, 8, 2),
    ((640, 480), 0, 8, 4),
    ((640, 480), 1, 0, 1),
    ((640, 480), 8, 0, 1),
    ((640, 480), 16, 0, 1),
    ((640, 480), 32, 0, 1),
    ((640, 480), 64, 0, 1),
    ((640, 480), 16, 0, 3),
    ((1280, 960), 8, 0, 1),
    ((1280, 960), 0, 8, 1),
    ((1920, 1200), 0, 8, 1),
]


def fit(rows: list[dict], early_crops: int = 64) -> dict[str, float]:
    """`service.cost.CostModel`'s coefficients. Time: non-negative least squares, wall_s ~ a + b
    Mpx + c crops (an under-prediction only lets a request run into its timeout). Memory: the
    tightest non-negative upper envelope, extra MiB <= e + f Mpx + g min(crops, early_crops) +
    h crops on every case (a budget must not be under-predicted), by linear programming."""
    from scipy.optimize import linprog, nnls

    mpx = np.array([r["mpx"] for r in rows])
    crops = np.array([r["crops"] for r in rows], float)
    ones = np.ones_like(mpx)
    (a, b, c), _ = nnls(np.stack([ones, mpx, crops], 1), np.array([r["wall_s"] for r in rows]))
    features = np.stack([ones, mpx, np.minimum(crops, early_crops), crops], 1)
    extra = np.array([r["extra_mb"] for r in rows])
    # minimise the summed over-prediction subject to prediction >= measured, coefficients >= 0
    envelope = linprog(features.sum(0), A_ub=-features, b_ub=-extra, bounds=[(0, None)] * 4, method="highs")
    e, f, g, h = envelope.x
    return {
        "s_fixed": a,
        "s_per_mpx": b,
        "s_per_crop": c,
        "mb_fixed": e,
        "mb_per_mpx": f,
        "mb_per_early_crop": g,
        "early_crops": early_crops,
        "mb_per_crop": h,
    }


def _serve(extra: list[str]) -> tuple[subprocess.Popen, str, float]:
    """A fresh server (RSS never shrinks: each case needs its own), warmed by one small request;
    (process, url, its RSS in MiB then)."""
    import psutil

    proc, url = start_server(extra)
    warm = case_parts(_frame_parts((640, 480)), (640, 480), 1, 0, 1)
    httpx.post(f"{url}/estimate", files=warm, timeout=300)
    time.sleep(0.2)
    return proc, url, psutil.Process(proc.pid).memory_info().rss / 2**20


def _stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    proc.wait(timeout=60)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", type=Path)
    parser.add_argument("--cases", default="all", help="'all', or comma-separated case numbers (0-based) of CASES")
    parser.add_argument("--concurrent", type=int, default=0, help="clients at once of --concurrent-case under default admission (0: skip)")
    parser.add_argument("--concurrent-case", default="10,0,1", help="boxes,objects without a box,max_instances at 640x480")
    args, server_args = parser.parse_known_args(argv)

    from fcgf6d.bundle import load_bundle_from_store
    from fcgf6d.estimator import PoseEstimator
    from model_store import ModelStore, default_root
    from service.cost import RequestShape, request_work

    store = ModelStore(default_root())
    resolved = store.resolve("lmo@production")
    name = f"lmo@{resolved.version}"
    estimator = PoseEstimator(load_bundle_from_store(store, resolved, "cpu"))
    lifted = ["--max-request-cost", str(10**12), "--request-timeout-s", "600", "--no-admission-model", "--queue-size", "16"]
    frames = {size: _frame_parts(size) for size in sorted({c[0] for c in CASES})}
    chosen = range(len(CASES)) if args.cases == "all" else [int(i) for i in args.cases.split(",")]
    rows, records = [], []
    for index in chosen:
        size, boxes, free, instances = CASES[index]
        detections = random_boxes(boxes, *size)
        boxed = sorted({d["object_id"] for d in detections})
        free_ids = [i for i in LMO_IDS if i not in boxed][:free]
        shape = RequestShape(size[0] * size[1], boxes, tuple(estimator.proposal_crops(i, instances) for i in free_ids), instances)
        work = request_work(shape, estimator.fallback_crops)
        proc, url, idle_mb = _serve(lifted + server_args)
        try:
            result = measure(url, proc.pid, case_parts(frames[size], size, boxes, free, instances), timeout_s=600)
        finally:
            _stop(proc)
        row = {
            "size": f"{size[0]}x{size[1]}",
            "boxes": boxes,
            "free objects": free,
            "k": instances,
            "mpx": size[0] * size[1] / 1e6,
            "crops": work.crops,
            "searches": work.searches,
            "wall_s": result["wall_s"],
            "idle_mb": idle_mb,
            "extra_mb": result["peak_rss_mb"] - idle_mb,
            "status": result["statuses"],
        }
        rows.append(row)
        print(row, file=sys.stderr)
        params = {"model": name, "size": row["size"], "boxes": boxes, "free_objects": free, "k": instances}
        records += [
            record("request_cost", params, "wall_s", row["wall_s"]),
            record("request_cost", params, "extra_rss_mb", row["extra_mb"]),
        ]
    coefficients = fit(rows) if len(rows) >= 4 else {}
    records += [record("request_cost", {"model": name}, key, value) for key, value in coefficients.items()]
    print(f"model {name}; {len(rows)} cases, each alone on a fresh server")
    print(format_table(rows, floatfmt=".2f"))
    if coefficients:
        print("fit: " + ", ".join(f"{k} {v:.4g}" for k, v in coefficients.items()))
    if args.concurrent:
        boxes, free, instances = (int(v) for v in args.concurrent_case.split(","))
        proc, url, idle_mb = _serve(server_args)
        try:
            result = measure(
                url, proc.pid, case_parts(frames[(640, 480)], (640, 480), boxes, free, instances), clients=args.concurrent, timeout_s=600
            )
        finally:
            _stop(proc)
        params = {"model": name, "case": f"640x480, {boxes} boxes, {free} free, k {instances}", "clients": args.concurrent}
        records += [
            record("request_cost", params, "peak_rss_mb", result["peak_rss_mb"]),
            record("request_cost", params, "wall_s", result["wall_s"]),
        ]
        print(f"{args.concurrent} clients at once, {params['case']}, default admission: {result} (idle {idle_mb:.0f} MiB)")
    if args.json:
        write_records(args.json, records)
    return 0


if __name__ == "__main__":
    sys.exit(main())
