"""Benchmark: synthetic RGB-D frames per second (render only, and render + write a BOP split).

python bench/synth.py [--frames 40] [--frames-per-scene 10] [--size 640x480] [--workers 1,2] [--json PATH]
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fcgf6d.objects import load_catalogue  # noqa: E402
from records import record, write_records  # noqa: E402
from training.synth.config import CameraConfig, SynthConfig  # noqa: E402
from training.synth.writer import render_scene, render_split  # noqa: E402


def cpu_seconds() -> float:
    """CPU time of this process and its finished children (contention-robust cost measure)."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


DEFAULT_MODELS = Path(__file__).resolve().parents[1] / "data" / "lmo" / "models"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--models", type=Path, default=DEFAULT_MODELS)
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--frames-per-scene", type=int, default=10)
    p.add_argument("--size", default="640x480")
    p.add_argument("--workers", default="1,2", help="comma-separated worker counts for render + write")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    w, h = (int(x) for x in args.size.lower().split("x"))
    cfg = SynthConfig(camera=CameraConfig().scaled(w, h), frames_per_scene=args.frames_per_scene)
    scenes = max(1, -(-args.frames // args.frames_per_scene))
    frames = scenes * args.frames_per_scene
    records = []
    load = os.getloadavg()

    catalogue = load_catalogue(args.models)
    start, cpu = time.perf_counter(), cpu_seconds()
    n = sum(1 for s in range(scenes) for _ in render_scene(catalogue, cfg, args.seed, s))
    took, cpu = time.perf_counter() - start, cpu_seconds() - cpu
    params = {"size": args.size, "frames": n, "frames_per_scene": args.frames_per_scene, "workers": 1, "write": False}
    records.append(record("synth", params, "frames_per_s", n / took))
    records.append(record("synth", params, "cpu_s_per_frame", cpu / n))

    for workers in (int(x) for x in args.workers.split(",")):
        with tempfile.TemporaryDirectory() as tmp:
            start, cpu = time.perf_counter(), cpu_seconds()
            render_split(args.models, Path(tmp) / "split", scenes, args.seed, cfg, workers=workers, progress=False)
            took, cpu = time.perf_counter() - start, cpu_seconds() - cpu
        params = {"size": args.size, "frames": frames, "frames_per_scene": args.frames_per_scene, "workers": workers, "write": True}
        records.append(record("synth", params, "frames_per_s", frames / took))
        records.append(record("synth", params, "cpu_s_per_frame", cpu / frames))

    print(f"load average before: {load[0]:.2f}, after: {os.getloadavg()[0]:.2f} ({os.cpu_count()} CPUs)")
    print("| size | frames | workers | writes BOP | frames/s | CPU s/frame |\n|---|---|---|---|---|---|")
    for fps, cpu_rec in zip(records[::2], records[1::2]):
        q = fps["params"]
        print(
            f"| {q['size']} | {q['frames']} | {q['workers']} | {'yes' if q['write'] else 'no'} "
            f"| {fps['value']:.2f} | {cpu_rec['value']:.3f} |"
        )
    if args.json:
        write_records(args.json, records)
    return 0


if __name__ == "__main__":
    sys.exit(main())
