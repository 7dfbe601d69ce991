"""Benchmark: the box-free search's stop rule, proposals per object and per-crop cost, on a BOP split.

Each frame is asked for every catalogue object without detections, as a client without a
detector asks (`max_instances` 1). Every object's first `--max-rank` proposal crops are searched
(no early stop), and each crop's pose is scored against the frame's instances of that object
(ADD(S) < 0.1 d of the nearest) and kept with its confidence and its depth-agreeing support
(`fcgf6d.exclusion.support_cells`). Because a crop's pose does not depend on which other crops were
searched, any stop rule can then be replayed exactly, round by round as `SearchPolicy` runs it:
for each (proposals per object, per grey-ish object, stop confidence, least colour score of a
later rank, scene exclusion share or none) the table gives the share of present
objects answered within 0.1 d, the absent objects answered at or above the calibrated threshold,
and the crops searched per frame (the cost: one search plus, after rank 0, one crop's share of a
batched network pass).

    python bench/proposal_search.py --split data/lmo_tune2 [--estimator '{"hypotheses": 4}'] [--json out.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fcgf6d.estimator import EstimatorConfig, Frame, PoseEstimator  # noqa: E402
from fcgf6d.estimator_config import parse_estimator_settings  # noqa: E402
from fcgf6d.exclusion import excluded_candidates  # noqa: E402
from fcgf6d.frames import StageTimes  # noqa: E402
from fcgf6d.metrics import format_table  # noqa: E402
from fcgf6d.proposals import is_neutral  # noqa: E402
from model_store import ModelStore, default_root  # noqa: E402
from records import record, write_records  # noqa: E402
from training.bop import BopSplit  # noqa: E402
from training.evaluate import load_bundle_from_store, score_instance  # noqa: E402


@dataclass
class Trace:
    """One object asked for in one frame: per searched rank, the crop's (confidence, success)."""

    frame: int
    obj_id: int
    present: bool
    neutral: bool
    ranks: list[tuple[float, bool]]
    scores: list[float] = dataclasses.field(default_factory=list)  # each rank's proposal score
    reported: list[float] = dataclasses.field(default_factory=list)  # each rank's reported confidence (outline included)
    poses: list[list[float] | None] = dataclasses.field(default_factory=list)  # each rank's pose: R row-major (9) then t mm (3)
    supports: list[list[int]] = dataclasses.field(default_factory=list)  # each rank's support_cells ([] without a pose)


def trace_split(estimator: PoseEstimator, split: Path, max_frames: int | None) -> tuple[list[Trace], dict[str, float]]:
    """Every object's per-rank candidates on each frame, and the summed stage timings (ms)."""
    bundle = estimator.bundle
    reader = BopSplit(split)
    traces: list[Trace] = []
    totals: dict[str, float] = {"frames": 0.0, "crops": 0.0}
    for index in range(min(len(reader), max_frames or len(reader))):
        sample = reader[index]
        frame = Frame(rgb=sample.rgb, depth=sample.depth_mm, K=sample.K, depth_scale=1.0)
        start = time.perf_counter()
        scene = estimator.prepare(frame, estimator.request())
        network_start = time.perf_counter()
        feats = estimator.scene_features([scene])[0]
        totals["network_ms"] = totals.get("network_ms", 0.0) + (time.perf_counter() - network_start) * 1e3
        objects = [(entry, None) for _, entry in sorted(bundle.objects.items())]
        regions, timings = estimator.policy.search(scene, feats, objects, 1, 0.0, False)
        totals["total_ms"] = totals.get("total_ms", 0.0) + (time.perf_counter() - start) * 1e3
        for stage in ("preprocess", "proposals"):
            totals[f"{stage}_ms"] = totals.get(f"{stage}_ms", 0.0) + scene.timings_ms.get(stage, 0.0)
        for stage, ms in timings.items():
            totals[f"{stage}_ms"] = totals.get(f"{stage}_ms", 0.0) + ms
        totals["frames"] += 1
        policy = estimator.policy
        for oid, searched in regions.items():
            entry = bundle.objects[oid]
            instances = [i for i in sample.instances if i.obj_id == oid and i.visib_fract >= 0.1]
            ranks: list[tuple[float, bool]] = []
            reported: list[float] = []
            poses: list[list[float] | None] = []
            supports: list[list[int]] = []
            # The reported confidence of each rank's pose, as `SearchPolicy.solve` reports a chosen one.
            scorer = policy.object_search(entry, False, StageTimes(["registration"]))
            for region in searched:  # the object's proposals, by rank
                pose = region.best
                if pose is None:
                    ranks.append((0.0, False))
                    reported.append(0.0)
                    poses.append(None)
                    supports.append([])
                    continue
                totals["crops"] += 1
                ok = any(score_instance(0, 0, inst, entry, pose.R, pose.t, pose.confidence, 0.0, 0.0).success for inst in instances)
                ranks.append((pose.confidence, ok))
                reported.append(policy.report(scorer, scene, [pose], 0.0)[0].confidence)
                poses.append([*map(float, np.asarray(pose.R).ravel()), *map(float, np.asarray(pose.t).ravel())])
                supports.append([int(c) for c in scorer.support(scene, pose)])
            scores = [float(p.score) for p in (scene.proposals or {}).get(oid, [])][: len(ranks)]
            traces.append(
                Trace(index, oid, bool(instances), is_neutral(entry.colors.cpu().numpy()), ranks, scores, reported, poses, supports)
            )
    return traces, totals


def _excluded(frame: list[Trace], searched: dict[int, list[int]], share: float | None, confidence: float) -> dict[int, set[int]]:
    """The searched ranks scene exclusion removes ({trace index: ranks}), as `SearchPolicy._exclude`."""
    if share is None:
        return {}
    ranks = {i: [r for r in searched[i] if frame[i].ranks[r][0] > 0] for i in searched}  # ranks with a pose
    removed = excluded_candidates(
        {i: [frame[i].ranks[r][0] for r in rs] for i, rs in ranks.items()},
        lambda i, n: np.asarray(frame[i].supports[ranks[i][n]], np.int64),
        share,
        confidence,
    )
    return {i: {ranks[i][n] for n in gone} for i, gone in removed.items()}


def replay(
    traces: list[Trace],
    per_object: int,
    per_neutral: int,
    stop: float,
    min_score: float,
    threshold: float,
    exclusion: float | None = None,
    exclusion_confidence: float = 0.7,
) -> dict[str, float]:
    """The stop rule (per_object, per_neutral, stop, min_score) and scene exclusion (share or None)
    replayed on the traces, frame by frame in rounds as `SearchPolicy` runs them."""
    success, false_pos, crops = [], [], 0
    frames: dict[int, list[Trace]] = {}
    for t in traces:
        frames.setdefault(t.frame, []).append(t)
    for frame in frames.values():
        searched = {i: [0] for i, t in enumerate(frame) if t.ranks}
        excluded = _excluded(frame, searched, exclusion, exclusion_confidence)
        active = set(searched)
        for rank in range(1, max((len(t.ranks) for t in frame), default=0)):
            for i in sorted(active):
                t, limit = frame[i], per_neutral if frame[i].neutral else per_object
                settled = any(t.ranks[r][0] >= stop and r not in excluded.get(i, ()) for r in searched[i])
                if settled or rank >= min(limit, len(t.ranks)) or t.scores[rank] < min_score:
                    active.discard(i)
                else:
                    searched[i].append(rank)
            if not active:
                break
            excluded = _excluded(frame, searched, exclusion, exclusion_confidence)
        for i, t in enumerate(frame):
            kept = [t.ranks[r] for r in searched.get(i, []) if r not in excluded.get(i, ())]
            crops += len(searched.get(i, []))
            best = max(kept, key=lambda c: c[0], default=(0.0, False))
            if t.present:
                success.append(best[1] and best[0] > 0)
            else:
                false_pos.append(best[0] >= threshold)
    return {
        "ADD(S)-0.1d": float(np.mean(success)) if success else float("nan"),
        "absent >= threshold": float(np.mean(false_pos)) if false_pos else float("nan"),
        "crops/frame": crops / max(len(frames), 1),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--split", type=Path, required=True)
    parser.add_argument("--model", default="lmo@production")
    parser.add_argument("--store", default=None)
    parser.add_argument("--max-frames", type=int, default=None)
    parser.add_argument("--max-rank", type=int, default=6, help="proposal crops searched per object in the trace")
    parser.add_argument("--per-object", default="2,3,4", help="comma list of proposals_per_object to replay")
    parser.add_argument("--per-neutral", default="4,6", help="comma list of proposals_per_neutral_object to replay")
    parser.add_argument("--stop", default="0.6,0.7,0.8,0.9", help="comma list of proposal_stop_confidence to replay")
    parser.add_argument("--min-score", default="-1e9,-50,0", help="comma list of proposal_min_score to replay (-1e9: every rank)")
    parser.add_argument("--exclusion", default="none", help="comma list of proposal_exclusion_share to replay (none: off)")
    parser.add_argument("--exclusion-confidence", type=float, default=0.7, help="proposal_exclusion_confidence of the replays")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--estimator", default="{}", help="estimator settings over the checkpoint's, JSON (per-crop search)")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--traces", type=Path, default=None, help="also write the per-object traces here (JSON)")
    parser.add_argument("--replay", type=Path, default=None, help="replay these traces (--traces of an earlier run) instead of searching")
    parser.add_argument(
        "--confidence", type=Path, default=None, help="a confidence section (python -m training.calibrate --json) over the checkpoint's"
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    overrides = parse_estimator_settings(args.estimator)
    bundle = load_bundle_from_store(ModelStore(args.store or default_root()), args.model, "cpu")
    if args.confidence is not None:  # a fresh calibration, tried before it is published
        bundle = bundle.with_confidence(json.loads(args.confidence.read_text()))
    # Every proposal searched: no stop (a confidence never reaches 1), max_rank of them per object.
    cfg = EstimatorConfig.model_validate(
        {**overrides, "proposals_per_object": args.max_rank, "proposals_per_neutral_object": args.max_rank, "proposal_stop_confidence": 1.0}
    )
    estimator = PoseEstimator(bundle, cfg)
    base = {"split": str(args.split), "model": args.model, "estimator": overrides, "max_rank": args.max_rank}
    if args.confidence is not None:
        base["confidence"] = str(args.confidence)
    records = []
    if args.replay is not None:
        traces = [Trace(**t) for t in json.loads(args.replay.read_text())]
        print(f"replaying {len(traces)} traces of {args.replay}")
    else:
        traces, totals = trace_split(estimator, args.split, args.max_frames)
        frames = max(totals["frames"], 1.0)
        per_crop_ms = (totals["registration_ms"] + totals["proposal_crops_ms"]) / max(totals["crops"], 1.0)
        records.append(record("proposal_search", base, "ms_per_crop", per_crop_ms))
        print(
            f"{int(frames)} frames, {int(totals['crops'])} crops searched; per frame: "
            + ", ".join(f"{k[:-3]} {v / frames:.0f} ms" for k, v in totals.items() if k.endswith("_ms"))
            + f"; {per_crop_ms:.0f} ms per crop (search + later-rank network share)"
        )
    threshold = estimator.reported_threshold
    rows = []
    grid = itertools.product(
        [int(v) for v in args.per_object.split(",")],
        [int(v) for v in args.per_neutral.split(",")],
        [float(v) for v in args.stop.split(",")],
        [float(v) for v in args.min_score.split(",")],
        [None if v == "none" else float(v) for v in args.exclusion.split(",")],
    )
    for per_object, per_neutral, stop, min_score, share in grid:
        result = replay(
            traces,
            min(per_object, args.max_rank),
            min(per_neutral, args.max_rank),
            stop,
            min_score,
            threshold,
            share,
            args.exclusion_confidence,
        )
        params = {**base, "per_object": per_object, "per_neutral": per_neutral, "stop": stop, "min_score": min_score, "exclusion": share}
        rows.append(
            {
                "per object": per_object,
                "per grey-ish": per_neutral,
                "stop": stop,
                "min score": min_score,
                "exclusion": share or "off",
                **result,
            }
        )
        records.extend(record("proposal_search", params, metric, value) for metric, value in result.items() if np.isfinite(value))
    print(format_table(rows, fmt="markdown"))
    if args.json:
        write_records(args.json, records)
    if args.traces:
        args.traces.write_text(json.dumps([dataclasses.asdict(t) for t in traces]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
