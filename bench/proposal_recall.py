"""Benchmark: box-free proposal recall per object on a BOP split (issue 32).

Each frame is prepared as a client without a detector asks (every catalogue object, no boxes,
as many instances as the frame holds of it): `fcgf6d.proposals` ranks each object's candidate
regions. An instance (at least `--min-visib` visible) is *proposed* when one of its object's
proposals is centred within `--radius` x its diameter of the instance's true centre (the posed
model's bounding-box centre, where training centred its crops); the table gives, per object, the
share proposed by its first-ranked proposal and by any of them, and the mean rank of the nearest
good one. What the search never gets a crop of, it cannot pose: this is the ceiling of the
box-free answers, before the networks.

    python bench/proposal_recall.py --split runs/lmo_heldout_free [--model lmo@production] [--json out.json]
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from fcgf6d.estimator import Frame, PoseEstimator  # noqa: E402
from fcgf6d.estimator_config import EstimatorConfig, parse_estimator_settings  # noqa: E402
from fcgf6d.metrics import format_table  # noqa: E402
from model_store import ModelStore, default_root  # noqa: E402
from records import record, write_records  # noqa: E402
from training.bop import BopSplit  # noqa: E402
from training.evaluate import load_bundle_from_store  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--split", type=Path, required=True, help="BOP split folder")
    parser.add_argument("--model", default="lmo@production")
    parser.add_argument("--store", type=Path, default=None, help="default: the bundled store")
    parser.add_argument("--max-frames", type=int, default=None)
    parser.add_argument("--min-visib", type=float, default=0.3, help="instances at least this visible count")
    parser.add_argument("--radius", type=float, default=0.25, help="a proposal within this x diameter of the centre finds it")
    parser.add_argument("--estimator", default="{}", metavar="JSON", help="estimator settings over the checkpoint's")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    if not 0 < args.radius <= 2:
        parser.error(f"--radius must be in (0, 2], got {args.radius}")
    try:
        settings = parse_estimator_settings(args.estimator)
    except ValueError as exc:
        parser.error(f"--estimator: {exc}")
    bundle = load_bundle_from_store(ModelStore(args.store or default_root()), args.model, "cpu")
    estimator = PoseEstimator(bundle, EstimatorConfig.model_validate(settings))
    centres = {oid: 0.5 * (e.points_mm.numpy().min(0) + e.points_mm.numpy().max(0)) for oid, e in bundle.objects.items()}
    reader = BopSplit(args.split)
    stats: dict[int, dict[str, list[float]]] = {oid: {"first": [], "any": [], "rank": [], "proposals": []} for oid in bundle.objects}
    for index in range(min(len(reader), args.max_frames or len(reader))):
        sample = reader[index]
        counts = Counter(i.obj_id for i in sample.instances if i.obj_id in bundle.objects)
        request = estimator.request(instances=dict(counts))
        scene = estimator.prepare(Frame(sample.rgb, sample.depth_mm, sample.K, 1.0), request)
        assert scene.proposals is not None, "the model searches box-free objects in proposals (crop-trained, proposals on)"
        for inst in sample.instances:
            if inst.obj_id not in bundle.objects or not inst.visib_fract >= args.min_visib:
                continue
            entry = bundle.objects[inst.obj_id]
            truth = inst.R @ centres[inst.obj_id] + inst.t
            proposals = scene.proposals.get(inst.obj_id, [])
            near = [k for k, p in enumerate(proposals) if np.linalg.norm(p.centre_mm - truth) <= args.radius * entry.diameter_mm]
            mine = stats[inst.obj_id]
            mine["first"].append(float(bool(near) and near[0] == 0))
            mine["any"].append(float(bool(near)))
            mine["proposals"].append(float(len(proposals)))
            if near:
                mine["rank"].append(float(near[0]))
    rows, records = [], []
    params = {"split": str(args.split), "model": args.model, "radius": args.radius, "min_visib": args.min_visib, "estimator": settings}
    for oid, mine in sorted(stats.items()):
        if not mine["any"]:
            continue
        measured = {
            "proposals": float(np.mean(mine["proposals"])),
            "recall@1": float(np.mean(mine["first"])),
            "recall": float(np.mean(mine["any"])),
        }
        name = bundle.objects[oid].name
        rank = float(np.mean(mine["rank"])) if mine["rank"] else float("nan")
        rows.append({"object": name, "instances": len(mine["any"]), **measured, "rank": rank})
        records += [record("proposal_recall", {**params, "object": name}, metric, value) for metric, value in measured.items()]
    every = [v for mine in stats.values() for v in mine["any"]]
    firsts = [v for mine in stats.values() for v in mine["first"]]
    if every:
        rows.append({"object": "all", "instances": len(every), "recall@1": float(np.mean(firsts)), "recall": float(np.mean(every))})
        records += [
            record("proposal_recall", {**params, "object": "all"}, "recall@1", float(np.mean(firsts))),
            record("proposal_recall", {**params, "object": "all"}, "recall", float(np.mean(every))),
        ]
    print(f"{args.split}: {len(every)} instances (visib >= {args.min_visib}), a proposal within {args.radius} d of the centre")
    print(format_table(rows, floatfmt=".2f"))
    if args.json:
        write_records(args.json, records)
    return 0


if __name__ == "__main__":
    sys.exit(main())
