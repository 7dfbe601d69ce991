"""Accuracy on a held-out BOP split: the learned estimator against the FPFH + RANSAC + ICP baseline.

    python bench/accuracy.py --split data/synth_lmo_test --model lmo@latest [--prior none gt] [--json out.json]
        [--estimator '{"hypotheses": 1}'] [--skip-baseline]

Each prior (`none`: no boxes, the detection-free path; `gt`: each instance's true visible box) is
run for both methods on the same frames and model points: FPFH sees the points inside the box,
or without one the estimator's whole-frame V_S sample. The tables give ADD(S)-0.1d, ADD-S AUC,
RRE, RTE per object and on average, and latency per object.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fcgf6d.estimator import EstimatorConfig, Frame, PoseEstimator, points_in_boxes  # noqa: E402
from fcgf6d.estimator_config import parse_estimator_settings  # noqa: E402
from fcgf6d.geometry import backproject  # noqa: E402
from fcgf6d.metrics import format_table  # noqa: E402
from model_store import ModelStore, default_root  # noqa: E402
from records import record, write_records  # noqa: E402
from training.baseline_fpfh import fpfh_pose  # noqa: E402
from training.bop import BopSplit  # noqa: E402
from training.evaluate import EvalReport, evaluate_bundle, gt_box, load_bundle_from_store, score_instance, summarise  # noqa: E402


def evaluate_fpfh(bundle, split: str, prior: str, max_frames: int | None, min_visib_fract: float = 0.1) -> EvalReport:
    """The FPFH baseline: with a prior on every (hole-filled) depth point inside the box, as
    the estimator's full-resolution crops see it (FPFH down-samples at Q itself); without one on
    the estimator's V_S sampled scene points."""
    estimator = PoseEstimator(bundle, EstimatorConfig(proposals=False))  # the whole-frame sample, not proposal crops
    pre = bundle.preprocess
    reader = BopSplit(split)
    records = []
    for index in range(min(len(reader), max_frames or len(reader))):
        sample = reader[index]
        scene = estimator.prepare(Frame(sample.rgb, sample.depth_mm, sample.K, 1.0), estimator.request())
        # The depth `prepare` hole-filled, so both methods see the same surface.
        cloud = backproject(scene.depth_mm, scene.K)
        near = cloud.points_mm[:, 2] <= pre.max_depth_mm
        full_points, full_pixels = cloud.points_mm[near], cloud.pixels[near]
        for inst in sample.instances:
            if inst.obj_id not in bundle.objects or inst.visib_fract < min_visib_fract:
                continue
            entry = bundle.objects[inst.obj_id]
            points = scene.points_mm
            if prior == "gt":
                box = gt_box(inst.mask_visib) if inst.mask_visib is not None else None
                if box is not None:
                    points = full_points[points_in_boxes(full_pixels, [box])]
            start = time.perf_counter()
            R, t, fitness = fpfh_pose(entry.points_mm.cpu().numpy(), points, bundle.preprocess.voxel_mm)
            ms = (time.perf_counter() - start) * 1e3
            records.append(
                score_instance(sample.scene_id, sample.im_id, inst, entry, R, t, fitness, float("nan"), ms, unseen_share=float("nan"))
            )  # FPFH's matches are not scored
    return summarise(bundle, records)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--split", required=True)
    parser.add_argument("--model", default="lmo@latest")
    parser.add_argument("--store", default=None)
    parser.add_argument("--prior", choices=["none", "gt"], nargs="+", default=["none", "gt"])
    parser.add_argument("--max-frames", type=int, default=None)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--skip-baseline", action="store_true")
    parser.add_argument(
        "--estimator", default=None, help="estimator settings over the checkpoint's tuned ones, JSON, e.g. '{\"hypotheses\": 1}'"
    )
    parser.add_argument("--json", default=None)
    parser.add_argument(
        "--confidence", type=Path, default=None, help="a confidence section (python -m training.calibrate --json) over the checkpoint's"
    )
    args = parser.parse_args()
    try:
        overrides = parse_estimator_settings(args.estimator) if args.estimator else {}
    except ValueError as exc:
        parser.error(f"--estimator: {exc}")
    torch.set_num_threads(args.threads)
    store = ModelStore(args.store or default_root())
    bundle = load_bundle_from_store(store, args.model, "cpu")
    if args.confidence is not None:  # a fresh calibration, tried before it is published
        bundle = bundle.with_confidence(json.loads(args.confidence.read_text()))
    cfg = EstimatorConfig(**overrides) if overrides else None
    records = []
    for prior in args.prior:
        params = {
            "model": f"{bundle.name}@{bundle.version}",
            "split": Path(args.split).name,
            "prior": prior,
            "threads": args.threads,
            "estimator": PoseEstimator(bundle, cfg).cfg.model_dump(mode="json"),
        }
        if args.confidence is not None:
            params["confidence"] = str(args.confidence)
        reports = {"fcgf6d": evaluate_bundle(bundle, args.split, cfg, prior=prior, max_frames=args.max_frames)}
        if not args.skip_baseline:
            reports["fpfh_ransac_icp"] = evaluate_fpfh(bundle, args.split, prior, args.max_frames)
        for method, report in reports.items():
            print(f"\n## {method} ({params['model']}, prior={prior})\n")
            print(format_table(report.rows, fmt="markdown"))
            for row in report.rows:
                for metric in ("ADD(S)-0.1d", "ADD-S AUC", "ms/object"):
                    value = row.get(metric)
                    if value is not None and np.isfinite(value):
                        records.append(record("accuracy", {**params, "method": method, "object": row["object"]}, metric, value))
    if args.json:
        write_records(args.json, records)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
