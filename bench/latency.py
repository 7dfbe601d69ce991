"""Benchmark: per-stage latency of one estimate (decode, then `fcgf6d.frames.ESTIMATE_STAGES`, total).

In-process, with the service's own decoding and the real estimator, on rendered frames; for 1,
4 and 8 objects asked for, at 20,000 and 50,000 scene points (the checkpoint's `scene_points`
is overridden; the frame may hold fewer occupied voxels, the table shows how many the network
saw), on the CPU and on CUDA when present.

    python bench/latency.py                                   # lmo@production from the default store
    python bench/latency.py --model-store /models --model lmo@3 --devices cpu --repeats 5 --json out.json
    python bench/latency.py --random-weights MinkUNet34       # no trained model needed: random weights
    python bench/latency.py --prior gt --scene-points 20000   # with detection boxes (crop-trained models)

With `--prior gt` each request carries the ground-truth visible boxes of the first N instances in
the frame as `detections` (a perfect detector) and asks for their objects; the "objects" column
then counts the instances searched, at most the frame's. As in the service, a request whose
objects all have a box sends only the crops through the network (`--whole-scene always`: the
whole-scene sample as well, the behaviour before; "points_seen" counts every point the network saw).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fcgf6d.estimator import Detection, EstimatorConfig, Frame, PoseEstimator  # noqa: E402
from fcgf6d.estimator_config import parse_estimator_settings  # noqa: E402
from fcgf6d.frames import ESTIMATE_STAGES  # noqa: E402
from fcgf6d.metrics import format_table  # noqa: E402
from fcgf6d.passes import DeviceQueue  # noqa: E402
from model_store import ModelStore, ModelStoreError, default_root  # noqa: E402
from records import record, write_records  # noqa: E402
from service.imaging import decode_depth, decode_rgb  # noqa: E402
from service.loader import load_model  # noqa: E402

DEFAULT_MODELS = Path(__file__).resolve().parents[1] / "data" / "lmo" / "models"
STAGES = ("decode", *ESTIMATE_STAGES, "total")


RenderedFrame = tuple[bytes, bytes, np.ndarray, list[Detection]]


def render_frames(models_dir: Path, count: int, seed: int, size: tuple[int, int], scene_objects: int | None = None) -> list[RenderedFrame]:
    """`count` rendered frames as (rgb PNG, depth PNG, K (3, 3), ground-truth visible boxes of the
    instances with visib_fract >= 0.1), as a client with a detector would send them.
    scene_objects: objects placed per frame (None: the renderer's default range)."""
    from fcgf6d.objects import LMO_NAMES, load_catalogue
    from training.synth.config import CameraConfig, LayoutConfig, SynthConfig
    from training.synth.writer import render_scene

    catalogue = load_catalogue(models_dir, names=LMO_NAMES)
    layout = LayoutConfig() if scene_objects is None else LayoutConfig(objects_per_scene=(scene_objects, scene_objects))
    cfg = SynthConfig(camera=CameraConfig().scaled(*size), frames_per_scene=1, layout=layout)
    frames = []
    for scene_id in range(count):
        (frame,) = render_scene(catalogue, cfg, seed, scene_id, nthreads=1)
        rgb = cv2.imencode(".png", cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))[1].tobytes()
        boxes = [Detection(i.obj_id, _box(i.bbox_visib)) for i in frame.instances if i.visib_fract >= 0.1]
        frames.append((rgb, cv2.imencode(".png", frame.depth_mm)[1].tobytes(), np.asarray(frame.K, np.float64), boxes))
    return frames


def random_weights_store(arch: str, models_dir: Path, root: Path) -> str:
    """Publish a random-weight model of `arch` (LM-O preprocessing) into `root`; returns its ref."""
    from fcgf6d.bundle import FORMAT_VERSION, PreprocessConfig, bundle_files
    from fcgf6d.nets import UNetConfig, build_unet
    from fcgf6d.objects import LMO_NAMES, load_catalogue
    from training.publish import build_object_cache

    network = UNetConfig(arch=arch)
    preprocess = PreprocessConfig(voxel_mm=2.0, scene_points=50_000, object_points=4_096)
    torch.manual_seed(0)
    scene_net, object_net = build_unet(network).eval(), build_unet(network).eval()
    objects = build_object_cache(object_net, load_catalogue(models_dir, names=LMO_NAMES), preprocess)
    manifest = {
        "checkpoint_format": FORMAT_VERSION,
        "config": {"random_weights": arch},
        "metrics": {},
        "network": network.model_dump(mode="json"),
        "preprocess": preprocess.model_dump(mode="json"),
    }
    version = ModelStore(root).publish("bench", bundle_files(scene_net, object_net, objects), manifest)
    return f"bench@{version}"


def _box(bbox: Sequence[float]) -> tuple[float, float, float, float]:
    """A BOP [x, y, w, h] box (pixels) as a detection box."""
    x, y, w, h = (float(v) for v in bbox)
    return x, y, w, h


def time_once(
    estimator: PoseEstimator, frame: RenderedFrame, objects: list[int], detections: Sequence[Detection] = (), skip_whole: bool = True
) -> dict[str, float]:
    """One request's stages in ms, as the service runs them (decode -> prepare -> network -> solve)."""
    rgb_png, depth_png, K, _ = frame
    start = time.perf_counter()
    rgb, depth = decode_rgb(rgb_png, 1 << 26), decode_depth(depth_png, 1 << 26)
    decoded = time.perf_counter()
    # The service tells `prepare` the objects asked for, so that crops alone can go through the network.
    request = estimator.request(objects if skip_whole else None, detections)
    scene = estimator.prepare(Frame(rgb, depth, K, 1.0), request)
    prepared = time.perf_counter()
    # As the service: the solve sends its clouds to the device thread (estimator.use_threads) and
    # searches each object as its pass comes back, so "network" overlaps "registration".
    asked = request.part(objects, [d for d in request.detections if d.object_id in objects])
    _, _, timings = estimator.solve(scene, None, asked)
    end = time.perf_counter()
    # Every stage of ESTIMATE_STAGES (0 where it did not run: docs/service.md lists what each
    # covers); without detections `prepare` also ranks the proposals, reported on their own.
    proposals_ms = scene.timings_ms.get("proposals", 0.0)
    stages = {stage: timings.get(stage, 0.0) for stage in ESTIMATE_STAGES}
    stages.update(proposals=proposals_ms, preprocess=(prepared - decoded) * 1e3 - proposals_ms)
    return {"decode": (decoded - start) * 1e3, **stages, "total": (end - start) * 1e3, "scene_points": float(scene.network_points)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model-store", type=Path, default=None, help="default: model_store.default_root()")
    parser.add_argument("--model", default="lmo@production")
    parser.add_argument("--random-weights", metavar="ARCH", help="bench a random-weight ARCH model instead (e.g. MinkUNet34)")
    parser.add_argument("--models-dir", type=Path, default=DEFAULT_MODELS, help="BOP models folder for rendering")
    parser.add_argument("--devices", default="auto", help="comma list of cpu,cuda; auto = cpu and cuda when present")
    parser.add_argument("--objects", default="1,4,8", help="comma list of object counts")
    parser.add_argument("--scene-points", default="20000,50000", help="comma list of V_S")
    parser.add_argument("--frames", type=int, default=2)
    parser.add_argument("--size", default="640x480")
    parser.add_argument(
        "--scene-objects",
        type=int,
        default=None,
        help="objects placed in each rendered frame (default: the renderer's 3-8; 8 gives --prior gt 8 boxes to send)",
    )
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per frame (after one warm-up)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--ransac-iterations", type=int, default=None)
    parser.add_argument("--hypotheses", type=int, default=None, help="verified RANSAC poses (default: the checkpoint's)")
    parser.add_argument("--solve-threads", type=int, default=None, help="searches run at once (default: the estimator's)")
    parser.add_argument("--crop-passes", type=int, default=None, help="passes a round's crops are split into (default: the estimator's)")
    parser.add_argument(
        "--prior", choices=["none", "gt", "both"], default="none", help="gt: send the ground-truth boxes; both: one after the other"
    )
    parser.add_argument(
        "--url",
        action="append",
        default=None,
        help="bench a running server through HTTP instead (bench/latency_http.py); twice: two servers, interleaved",
    )
    parser.add_argument("--clients", type=int, default=1, help="with --url: also the throughput of this many clients at once")
    parser.add_argument("--throughput-seconds", type=float, default=20.0, help="with --clients: how long each throughput level runs")
    parser.add_argument(
        "--whole-scene",
        choices=["auto", "always"],
        default="auto",
        help="auto: as the service, only the crops go through the network when every object asked for "
        "has one; always: the whole-scene sample too (the behaviour before crops-only passes)",
    )
    parser.add_argument(
        "--estimator",
        default=None,
        metavar="JSON",
        help="estimator settings over the checkpoint's, e.g. '{\"fallback\": false}' (the flags above win)",
    )
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    try:
        settings = parse_estimator_settings(args.estimator) if args.estimator else {}
    except ValueError as exc:
        parser.error(f"--estimator: {exc}")
    if args.threads:
        torch.set_num_threads(args.threads)
    devices = (["cpu"] + (["cuda"] if torch.cuda.is_available() else [])) if args.devices == "auto" else args.devices.split(",")
    width, height = (int(v) for v in args.size.split("x"))
    priors = ["none", "gt"] if args.prior == "both" else [args.prior]
    if args.url:
        return _main_http(args, priors, (width, height))

    with tempfile.TemporaryDirectory() as tmp:
        if args.random_weights:
            store, ref = ModelStore(tmp), random_weights_store(args.random_weights, args.models_dir, Path(tmp))
        else:
            store, ref = ModelStore(args.model_store or default_root()), args.model
            try:
                store.resolve(ref)
            except ModelStoreError as exc:
                parser.error(f"{exc}; pass --model-store / --model, or --random-weights ARCH to bench random weights")
        overrides = {
            "ransac_iterations": args.ransac_iterations,
            "hypotheses": args.hypotheses,
            "solve_threads": args.solve_threads,
            "crop_passes": args.crop_passes,
        }
        cfg = EstimatorConfig.model_validate({**settings, **{k: v for k, v in overrides.items() if v is not None}})
        frames = render_frames(args.models_dir, args.frames, seed=11, size=(width, height), scene_objects=args.scene_objects)
        rows, records = [], []
        device_queue = DeviceQueue(torch_threads=torch.get_num_threads())
        for device in devices:
            loaded = load_model(store, store.resolve(ref), ref, torch.device(device), cfg, warmup=True)
            ids = sorted(loaded.bundle.objects)
            for n_points in (int(v) for v in args.scene_points.split(",")):
                bundle = dataclasses.replace(
                    loaded.bundle, preprocess=loaded.bundle.preprocess.model_copy(update={"scene_points": n_points})
                )
                estimator = PoseEstimator(bundle, cfg)
                estimator.use_threads(device_queue)
                for prior, n_objects in ((p, int(v)) for p in priors for v in args.objects.split(",")):
                    runs, searched = [], []
                    for frame in frames:
                        detections = frame[3][:n_objects] if prior == "gt" else []
                        objects = sorted({d.object_id for d in detections}) if detections else ids[:n_objects]
                        searched.append(len(detections) or len(objects))
                        skip = args.whole_scene == "auto"
                        time_once(estimator, frame, objects, detections, skip)  # warm-up (kernel maps, allocator)
                        runs += [time_once(estimator, frame, objects, detections, skip) for _ in range(args.repeats)]
                    objects = list(range(min(searched)))
                    row = {
                        "device": device,
                        "prior": prior,
                        "whole": args.whole_scene,
                        "objects": len(objects),
                        "V_S": n_points,
                        "points_seen": int(statistics.median(r["scene_points"] for r in runs)),
                    }
                    params = {
                        "model": f"{loaded.name}@{loaded.version}",
                        "device": device,
                        "prior": prior,
                        "objects": len(objects),
                        "whole_scene": args.whole_scene,
                        "scene_points": n_points,
                        "size": args.size,
                        "threads": torch.get_num_threads(),
                        "solve_threads": estimator.cfg.solve_threads,
                        "crop_passes": estimator.cfg.crop_passes,
                        "estimator": settings,
                    }
                    for stage in STAGES:
                        values = sorted(r[stage] for r in runs)
                        row[f"{stage}_ms"] = statistics.median(values)
                        records.append(record("latency", params, f"{stage}_ms_p50", row[f"{stage}_ms"]))
                        records.append(record("latency", params, f"{stage}_ms_max", values[-1]))
                    rows.append(row)
                    print(f"{device} {len(objects)} objects V_S={n_points}: total {row['total_ms']:.1f} ms", file=sys.stderr)
    print(f"model {ref}, {args.frames} frames {args.size}, {args.repeats} runs each, medians in ms")
    print(format_table(rows, floatfmt=".1f"))
    if args.json:
        write_records(args.json, records)
    return 0


def _main_http(args: argparse.Namespace, priors: list[str], size: tuple[int, int]) -> int:
    """`--url`: the servers' latency (and throughput) through HTTP, see bench/latency_http.py."""
    from latency_http import http_rows

    n_objects = max(int(v) for v in args.objects.split(","))
    scene_objects = args.scene_objects if args.scene_objects is not None else n_objects
    frames = render_frames(args.models_dir, args.frames, seed=11, size=size, scene_objects=scene_objects)
    rows, measured = http_rows(args.url, frames, priors, n_objects, args.repeats, args.clients, args.throughput_seconds)
    for label, url in zip("ABCDEFGH", args.url):
        print(f"server {label}: {url}")
    print(
        f"{args.frames} frames {args.size} with {scene_objects} objects, {args.repeats} rounds (interleaved), wall and stage medians in ms"
    )
    print(format_table(rows, floatfmt=".2f"))
    if args.json:
        write_records(args.json, [record("latency", {"mode": "http", **params}, metric, value) for params, metric, value in measured])
    return 0


if __name__ == "__main__":
    sys.exit(main())
