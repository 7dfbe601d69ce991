"""Benchmark: MinkUNet forward / forward+backward latency and peak memory on surface-like voxels.

Each (net, voxels, device, pass) case runs in its own subprocess so that the peak RSS of one
case does not hide another's. Surface-like clouds: points on a table plane and on spheres resting
on it, quantised at Q = 2 mm, cropped to the wanted number of voxels around the scene centre.

    python bench/sparse_conv.py                      # MinkUNet34, 20k and 50k voxels, 2 threads
    python bench/sparse_conv.py --net MinkUNet14-small --voxels 20000 --json out.json
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fcgf6d.features import make_sparse_batch  # noqa: E402
from fcgf6d.nets import ARCH_PRESETS, UNetConfig, build_unet  # noqa: E402
from records import record, write_records  # noqa: E402

VOXEL_MM = 2.0


def surface_voxels(n_voxels: int, rng: np.random.Generator) -> np.ndarray:
    """(n_voxels, 3) int32 unique voxel coordinates of a table-top-like surface scene at 2 mm."""
    area_mm2 = 1.6 * n_voxels * VOXEL_MM**2  # a little more surface than needed, then crop
    sphere_r = rng.uniform(25.0, 60.0, size=6)
    sphere_area = float(np.sum(4 * np.pi * sphere_r**2))
    half = 0.5 * np.sqrt(max(area_mm2 - 0.5 * sphere_area, 0.25 * area_mm2))
    n_pts = int(8 * area_mm2 / VOXEL_MM**2)
    n_plane = int(n_pts * (2 * half) ** 2 / ((2 * half) ** 2 + sphere_area))
    plane = np.column_stack([rng.uniform(-half, half, (n_plane, 2)), rng.normal(0.0, 0.3, n_plane)])
    parts = [plane]
    centres = np.column_stack([rng.uniform(-0.7 * half, 0.7 * half, (6, 2)), sphere_r])
    for c, r in zip(centres, sphere_r, strict=True):
        m = int((n_pts - n_plane) * r**2 / np.sum(sphere_r**2))
        d = rng.normal(size=(m, 3))
        parts.append(c + r * d / np.linalg.norm(d, axis=1, keepdims=True))
    pts = np.concatenate(parts)
    vox = np.unique(np.floor(pts / VOXEL_MM).astype(np.int32), axis=0)
    dist = np.linalg.norm(vox[:, :2].astype(np.float64), axis=1)
    vox = vox[np.argsort(dist, kind="stable")[:n_voxels]]
    return vox[rng.permutation(vox.shape[0])]


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _reset_peak_rss() -> bool:
    """Reset the kernel's peak-RSS mark (VmHWM) of this process; False where unsupported."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _peak_rss_mb(reset_ok: bool) -> float:
    if reset_ok:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def run_case(net_name: str, voxels: int, device: str, threads: int, pass_: str, repeats: int) -> dict:
    """Time one case in this process; returns latencies (ms) and the peak memory delta (MB)."""
    torch.set_num_threads(threads)
    rng = np.random.default_rng(0)
    coords = surface_voxels(voxels, rng)
    colors = rng.uniform(0, 1, (coords.shape[0], 3)).astype(np.float32)
    torch.manual_seed(0)
    net = build_unet(UNetConfig(arch=net_name, in_channels=3)).to(device)
    is_cuda = device.startswith("cuda")

    def step() -> None:
        x = make_sparse_batch([torch.from_numpy(coords)], [torch.from_numpy(colors)], device)
        if pass_ == "forward":
            net.eval()
            with torch.no_grad():
                net(x)
        else:
            net.train()
            net.zero_grad(set_to_none=True)
            net(x).feats.square().mean().backward()
        if is_cuda:
            torch.cuda.synchronize()

    base_mb = _rss_mb()
    reset_ok = _reset_peak_rss()
    if is_cuda:
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base_cuda = torch.cuda.memory_allocated()
    step()  # warm-up
    times, cpu_times = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        step()
        times.append((time.perf_counter() - t0) * 1e3)
        cpu_times.append((time.process_time() - c0) * 1e3)
    if is_cuda:
        peak = (torch.cuda.max_memory_allocated() - base_cuda) / 2**20
    else:
        peak = _peak_rss_mb(reset_ok) - base_mb
    return {
        "voxels_actual": int(coords.shape[0]),
        "median_ms": statistics.median(times),
        "min_ms": min(times),
        "cpu_ms": statistics.median(cpu_times),
        "peak_mb": peak,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    parser.add_argument("--net", nargs="+", default=["MinkUNet34"], choices=sorted(ARCH_PRESETS))
    parser.add_argument("--voxels", nargs="+", type=int, default=[20000, 50000])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--passes", nargs="+", default=["forward", "forward_backward"], choices=["forward", "forward_backward"])
    parser.add_argument("--devices", nargs="+", default=None, help="default: cpu, and cuda if present")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--worker", type=str, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args.worker is not None:
        net_name, voxels, device, threads, pass_ = json.loads(args.worker)
        print(json.dumps(run_case(net_name, voxels, device, threads, pass_, args.repeats)))
        return

    devices = args.devices or (["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
    records: list[dict] = []
    rows = []
    for net_name in args.net:
        for voxels in args.voxels:
            for device in devices:
                for pass_ in args.passes:
                    spec = json.dumps([net_name, voxels, device, args.threads, pass_])
                    proc = subprocess.run(
                        [sys.executable, __file__, "--worker", spec, "--repeats", str(args.repeats)],
                        check=True,
                        capture_output=True,
                        text=True,
                    )
                    res = json.loads(proc.stdout.strip().splitlines()[-1])
                    params = {
                        "net": net_name,
                        "voxels": voxels,
                        "device": device,
                        "threads": args.threads if device == "cpu" else None,
                        "pass": pass_,
                    }
                    mem_metric = "peak_rss_mb" if device == "cpu" else "peak_cuda_mb"
                    records += [
                        record("sparse_conv", params, "latency_ms_median", round(res["median_ms"], 1)),
                        record("sparse_conv", params, "cpu_ms_median", round(res["cpu_ms"], 1)),
                        record("sparse_conv", params, mem_metric, round(res["peak_mb"], 1)),
                    ]
                    rows.append(
                        (net_name, res["voxels_actual"], device, pass_, res["median_ms"], res["min_ms"], res["cpu_ms"], res["peak_mb"])
                    )
                    print(
                        f"{net_name:18s} {res['voxels_actual']:>7d} {device:5s} {pass_:17s} "
                        f"median {res['median_ms']:8.1f} ms  min {res['min_ms']:8.1f} ms  "
                        f"cpu {res['cpu_ms']:8.1f} ms  peak +{res['peak_mb']:7.1f} MB",
                        flush=True,
                    )
    load = os.getloadavg()
    print(f"\nthreads={args.threads}  load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    print(f"{'net':18s} {'voxels':>7s} {'dev':5s} {'pass':17s} {'median ms':>10s} {'min ms':>9s} {'cpu ms':>9s} {'peak MB':>8s}")
    for r in rows:
        print(f"{r[0]:18s} {r[1]:>7d} {r[2]:5s} {r[3]:17s} {r[4]:10.1f} {r[5]:9.1f} {r[6]:9.1f} {r[7]:8.1f}")
    print("cpu ms: process CPU time of all threads (less sensitive to other load than wall time)")
    if args.json is not None:
        write_records(args.json, records)


if __name__ == "__main__":
    main()
