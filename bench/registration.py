"""RANSAC registration: the batched torch backend against Open3D at equal iteration budgets.

    python bench/registration.py [--objects 1 5 6] [--inlier-ratios 0.05 0.1 0.3]
        [--iterations 1000 10000 50000] [--trials 3] [--threads 2] [--json out.json]
        [--sampling uniform compatible]

For each LM-O object: 4,096 sampled model points, a random pose, a scene made of the
camera-facing half of the posed points (+ Gaussian noise) and uniform clutter around the object,
and K correspondences of which a chosen share are correct (the rest pair random model points
with random scene points). Both backends get the same clouds, pairs, thresholds and iteration
budget (``--sampling compatible`` adds torch runs that draw distance-compatible triples,
``fcgf6d.registration.sampling``); the table gives the ADD(S)-0.1d success rate and the median
over problems of the time of ``register`` (the fastest of ``--repeats`` runs, since the CPU may be shared), on the CPU
(``--threads`` threads for torch and Open3D's OpenMP) and on CUDA if present.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path


def _parse() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--models", default=None, help="BOP models folder (default: data/lmo/models)")
    parser.add_argument("--objects", type=int, nargs="*", default=None, help="object ids (default: all)")
    parser.add_argument("--inlier-ratios", type=float, nargs="+", default=[0.05, 0.1, 0.3])
    parser.add_argument("--iterations", type=int, nargs="+", default=[1000, 10000, 50000])
    parser.add_argument("--backends", nargs="+", default=["open3d", "torch"], choices=["open3d", "torch"])
    parser.add_argument(
        "--sampling",
        nargs="+",
        default=["uniform"],
        choices=["uniform", "compatible"],
        help="torch triple sampling (Open3D always draws uniformly)",
    )
    parser.add_argument("--devices", nargs="+", default=None, help="torch devices (default: cpu, and cuda if present)")
    parser.add_argument("--trials", type=int, default=3, help="random poses per object")
    parser.add_argument("--pairs", type=int, default=1000, help="correspondences per problem")
    parser.add_argument("--scene-points", type=int, default=20000)
    parser.add_argument("--noise-mm", type=float, default=1.0)
    parser.add_argument("--inlier-distance-mm", type=float, default=4.0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per problem; the fastest counts")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None)
    return parser.parse_args()


ARGS = _parse() if __name__ == "__main__" else None
if ARGS is not None:
    # Open3D reads its OpenMP thread count at import.
    os.environ.setdefault("OMP_NUM_THREADS", str(ARGS.threads))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fcgf6d.metrics import add_or_adds, format_table  # noqa: E402
from fcgf6d.objects import ObjectModel, load_catalogue, sample_surface  # noqa: E402
from fcgf6d.registration import RegistrationConfig, register  # noqa: E402
from fcgf6d.registration.icp import facing_camera  # noqa: E402
from records import record, write_records  # noqa: E402

DEFAULT_MODELS = Path(__file__).resolve().parents[1] / "data" / "lmo" / "models"


def make_problem(obj: ObjectModel, inlier_ratio: float, n_pairs: int, n_scene: int, noise_mm: float, rng: np.random.Generator) -> dict:
    """Model points, scene points, pairs and the true pose of one synthetic registration problem."""
    points, _, normals = sample_surface(obj, 4096, rng)
    points, normals = points.astype(np.float64), normals.astype(np.float64)
    R = Rotation.random(random_state=rng.integers(2**31)).as_matrix()
    t = np.array([rng.uniform(-100, 100), rng.uniform(-80, 80), rng.uniform(600, 1000)])
    posed = points @ R.T + t
    visible = np.flatnonzero(facing_camera(posed, normals @ R.T))
    object_part = posed[visible] + rng.normal(0.0, noise_mm, (len(visible), 3))
    half = 0.75 * obj.diameter_mm  # clutter in a box of 1.5 diameters around the object
    clutter = t + rng.uniform(-half, half, (max(0, n_scene - len(visible)), 3))
    scene = np.vstack([object_part, clutter])
    n_in = min(int(round(inlier_ratio * n_pairs)), len(visible))
    pick = rng.choice(len(visible), size=n_in, replace=False)
    inliers = np.stack([visible[pick], pick], 1)  # scene row i is the noisy copy of visible[i]
    n_out = n_pairs - n_in
    outliers = np.stack([rng.integers(0, len(points), n_out), rng.integers(0, len(scene), n_out)], 1)
    pairs = np.vstack([inliers, outliers])
    return {"points": points, "scene": scene, "pairs": pairs[rng.permutation(len(pairs))], "R": R, "t": t}


def measure(problems: list[tuple[ObjectModel, dict]], cfg: RegistrationConfig, repeats: int) -> dict:
    """Success rate (ADD(S) < 0.1 d), median time in ms (fastest of ``repeats`` per problem) and
    median hypotheses of one configuration over the problems."""
    cuda = cfg.backend == "torch" and cfg.device == "cuda"
    times, success, used = [], [], []
    for obj, p in problems:
        best = float("inf")
        for _ in range(repeats):
            if cuda:
                torch.cuda.synchronize()
            start = time.perf_counter()
            reg = register(p["points"], p["scene"], p["pairs"], cfg)
            if cuda:
                torch.cuda.synchronize()
            best = min(best, (time.perf_counter() - start) * 1e3)
        times.append(best)
        R, t = (reg.R, reg.t) if reg.ok else (None, None)
        success.append(add_or_adds(p["points"], p["R"], p["t"], R, t, obj.symmetric) < 0.1 * obj.diameter_mm)
        used.append(reg.iterations)
    return {
        "success": float(np.mean(success)),
        "median ms": float(np.median(times)),
        "median hypotheses": float(np.median(used)),
    }


def speedups(rows: list[dict]) -> list[dict]:
    """Open3D time / torch time for every torch row with an Open3D row of the same problem set."""
    out = []
    for row in rows:
        ref = next(
            (
                r
                for r in rows
                if r["backend"] == "open3d" and r["inlier ratio"] == row["inlier ratio"] and r["iterations"] == row["iterations"]
            ),
            None,
        )
        if row["backend"] != "torch" or ref is None:
            continue
        out.append(
            {
                "inlier ratio": row["inlier ratio"],
                "iterations": row["iterations"],
                "device": row["device"],
                "sampling": row["sampling"],
                "speed-up vs open3d": ref["median ms"] / max(row["median ms"], 1e-9),
                "success torch": row["success"],
                "success open3d": ref["success"],
            }
        )
    return out


def run(args: argparse.Namespace) -> list[dict]:
    torch.set_num_threads(args.threads)
    devices = args.devices or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    objects = load_catalogue(args.models or DEFAULT_MODELS, object_ids=args.objects)
    rng = np.random.default_rng(args.seed)
    problems = {
        ratio: [
            (obj, make_problem(obj, ratio, args.pairs, args.scene_points, args.noise_mm, rng))
            for obj in objects
            for _ in range(args.trials)
        ]
        for ratio in args.inlier_ratios
    }
    runs = [("open3d", "cpu", "uniform")] if "open3d" in args.backends else []
    runs += [("torch", d, s) for d in devices for s in args.sampling] if "torch" in args.backends else []
    # Warm-up: first calls pay for lazy initialisation (CUDA context, OpenMP pool).
    warm = problems[args.inlier_ratios[0]][0][1]
    for backend, device, sampling in runs:
        register(warm["points"], warm["scene"], warm["pairs"], RegistrationConfig(backend=backend, device=device, sampling=sampling))

    records, rows = [], []
    for ratio in args.inlier_ratios:
        for iterations in args.iterations:
            for backend, device, sampling in runs:
                cfg = RegistrationConfig(
                    backend=backend,
                    device=device,
                    max_iterations=iterations,
                    inlier_distance_mm=args.inlier_distance_mm,
                    seed=args.seed,
                    sampling=sampling,
                )
                result = measure(problems[ratio], cfg, args.repeats)
                params = {
                    "backend": backend,
                    "device": device,
                    "iterations": iterations,
                    "inlier_ratio": ratio,
                    "threads": args.threads,
                    "sampling": sampling,
                }
                for metric, key in (("success_rate", "success"), ("time_ms_median", "median ms")):
                    records.append(record("registration", params, metric, result[key]))
                rows.append(
                    {"inlier ratio": ratio, "iterations": iterations, "backend": backend, "device": device, "sampling": sampling, **result}
                )
                print(
                    f"ratio {ratio:.2f} iters {iterations:>6} {backend:>6}/{device:<4} {sampling:>10} "
                    f"success {result['success']:.2f} median {result['median ms']:8.1f} ms",
                    flush=True,
                )
    print()
    print(format_table(rows, fmt="markdown"))
    if speed := speedups(rows):
        print()
        print(format_table(speed, fmt="markdown"))
    return records


def main() -> int:
    args = ARGS or _parse()
    records = run(args)
    if args.json:
        write_records(args.json, records)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
