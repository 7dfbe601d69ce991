"""Evaluate a published model on a BOP split with the estimator the service uses.

    python -m training.evaluate --model lmo@latest --split data/synth_lmo_test [--prior gt]

Prints the per-object table (ADD(S)-0.1d, ADD-S AUC, RRE, RTE, FMR, time) and optionally writes
it with the per-pose records (confidence features and success labels, used to calibrate the
confidence) as JSON.
"""

from __future__ import annotations

import argparse
import json
import time
from collections import Counter
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from fcgf6d.bundle import ModelBundle, ObjectEntry, load_bundle_from_store
from fcgf6d.estimator import Detection, EstimatorConfig, Frame, PoseEstimator, PoseResult
from fcgf6d.estimator_config import parse_estimator_settings
from fcgf6d.metrics import adds_auc, format_table, score_pose
from model_store import ModelStore, default_root
from training.bop import BopInstance, BopSplit
from training.validation import correct_match_share

__all__ = ["EvalReport", "PoseRecord", "evaluate_bundle", "gt_box", "load_bundle_from_store", "main", "score_instance", "summarise"]

Prior = Literal["none", "gt"]


@dataclass
class PoseRecord:
    """One ground-truth instance: what the estimator returned for it and how good it was."""

    scene_id: int
    im_id: int
    obj_id: int
    visib_fract: float
    found: bool
    add_s_mm: float  # ADD-S, inf when no pose was returned
    add_or_adds_mm: float  # ADD(S) by the object's symmetry, inf when missing
    success: bool  # ADD(S) < 0.1 d
    rre_deg: float
    rte_mm: float
    confidence: float
    inlier_ratio: float  # share of mutual feature matches within tau1 after the GT transform
    time_ms: float
    evidence: list[float] = field(default_factory=list)  # the confidence model's inputs
    # Share of those matches that are wrong, to an object point the camera does not see
    # (training.validation.correct_match_share).
    unseen_share: float = 0.0


@dataclass
class EvalReport:
    rows: list[dict[str, Any]]
    records: list[PoseRecord]
    summary: dict[str, float] = field(default_factory=dict)
    estimator: dict[str, Any] = field(default_factory=dict)  # the settings the estimator ran with

    def to_json(self) -> dict[str, Any]:
        return {"summary": self.summary, "estimator": self.estimator, "rows": self.rows, "records": [asdict(r) for r in self.records]}


def gt_box(mask: np.ndarray) -> tuple[float, float, float, float] | None:
    rows, cols = np.nonzero(mask)
    if len(rows) == 0:
        return None
    return float(cols.min()), float(rows.min()), float(cols.max() - cols.min() + 1), float(rows.max() - rows.min() + 1)


def evaluate_bundle(
    bundle: ModelBundle,
    split: str | Path,
    cfg: EstimatorConfig | None = None,
    prior: Prior = "none",
    max_frames: int | None = None,
    min_visib_fract: float = 0.1,
    fmr_tau1_voxels: float = 5.0,
    fmr_tau2: float = 0.05,
    unseen_voxels: float = 2.0,
    progress: bool = False,
    refine: bool = False,
) -> EvalReport:
    """Run the estimator on every frame of a BOP split and score each visible instance.

    Args:
        prior: "gt" gives the estimator each object's ground-truth visible box as a detection
            prior (the paper's "with detections" setting, with a perfect detector).
        fmr_tau1_voxels, fmr_tau2: FMR thresholds (inlier distance in voxels, inlier share).
        unseen_voxels: a wrong match whose model point is farther than this from every scene
            point in the instance's visible mask counts as unseen (`PoseRecord.unseen_share`).
    """
    estimator = PoseEstimator(bundle, cfg)
    reader = BopSplit(split)
    voxel = bundle.preprocess.voxel_mm
    records: list[PoseRecord] = []
    indices: Iterable[int] = range(min(len(reader), max_frames or len(reader)))
    if progress:
        from tqdm import tqdm

        indices = tqdm(indices, desc="evaluate", unit="frame")
    for index in indices:
        sample = reader[index]
        instances = [inst for inst in sample.instances if inst.obj_id in bundle.objects and inst.visib_fract >= min_visib_fract]
        if not instances:
            continue
        frame = Frame(rgb=sample.rgb, depth=sample.depth_mm, K=sample.K, depth_scale=1.0)
        boxes = [gt_box(inst.mask_visib) if prior == "gt" else None for inst in instances]
        start = time.perf_counter()
        counts = Counter(i.obj_id for i in instances)  # each object is solved for its instance count
        request = estimator.request(
            [i.obj_id for i in instances], [Detection(i.obj_id, b) for i, b in zip(instances, boxes) if b], refine=refine, instances=counts
        )
        scene = estimator.prepare(frame, request)
        feats = estimator.scene_features([scene])[0]
        shared_ms = (time.perf_counter() - start) * 1e3
        crops = {(c.object_id, c.bbox): (c.points_mm, c.pixels, f) for c, f in zip(scene.crops, feats.crops)}
        # Without boxes each object is solved once, for as many instances as it has here, and
        # each pose goes to the nearest of its instances (BOP's matching of estimates to truths).
        box_free: dict[int, dict[str, Any]] = {}
        if prior != "gt":
            for obj_id in sorted({i.obj_id for i in instances}):
                mine = [k for k, i in enumerate(instances) if i.obj_id == obj_id]
                start = time.perf_counter()
                found, _, _ = estimator.solve(scene, feats, request.part([obj_id], max_instances=len(mine)))
                per_instance_ms = (time.perf_counter() - start) * 1e3 / len(mine)
                free = list(mine)
                for estimate in found:
                    k = min(free, key=lambda j: float(np.linalg.norm(np.asarray(instances[j].t, np.float64).reshape(3) - estimate.t)))
                    box_free[k] = {"pose": estimate, "ms": per_instance_ms}
                    free.remove(k)
                for k in free:
                    box_free[k] = {"pose": None, "ms": per_instance_ms}
        for k, (inst, box) in enumerate(zip(instances, boxes)):
            entry = bundle.objects[inst.obj_id]
            detections = [Detection(inst.obj_id, box)] if box else []
            if prior == "gt":
                start = time.perf_counter()
                poses, _, _ = estimator.solve(scene, feats, request.part([inst.obj_id], detections))
                solve_ms = (time.perf_counter() - start) * 1e3
            else:
                poses = [box_free[k]["pose"]] if box_free[k]["pose"] is not None else []
                solve_ms = box_free[k]["ms"]
            model_points = entry.points_mm.cpu().numpy().astype(np.float64)
            R_gt, t_gt = np.asarray(inst.R, np.float64), np.asarray(inst.t, np.float64).reshape(3)
            # FMR's inlier ratio: mutual matches inside this instance's visible mask, in the
            # features the estimator matched (its detection crop, else the whole scene).
            crop = crops.get((inst.obj_id, box)) if box else None
            points_mm, pixels, cloud_feats = crop if crop else (scene.points_mm, scene.pixels, feats.whole)
            in_mask = inst.mask_visib[pixels[:, 0], pixels[:, 1]] if len(pixels) else np.zeros(0, bool)
            ratio = unseen = 0.0
            if in_mask.sum() >= 3:
                idx = np.flatnonzero(in_mask)
                ratio, _, unseen = correct_match_share(
                    entry.features,
                    cloud_feats[torch.as_tensor(idx, device=cloud_feats.device)],
                    model_points @ R_gt.T + t_gt,
                    points_mm[idx],
                    fmr_tau1_voxels * voxel,
                    unseen_voxels * voxel,
                )
            pose: PoseResult | None = poses[0] if poses else None
            rec = score_instance(
                sample.scene_id,
                sample.im_id,
                inst,
                entry,
                pose.R if pose else None,
                pose.t if pose else None,
                pose.confidence if pose else 0.0,
                ratio,
                shared_ms / len(instances) + solve_ms,
                list(pose.evidence) if pose else [],
                unseen,
            )
            records.append(rec)
    report = summarise(bundle, records, fmr_tau2)
    report.estimator = estimator.cfg.model_dump(mode="json")
    return report


def score_instance(
    scene_id: int,
    im_id: int,
    inst: BopInstance,
    entry: ObjectEntry,
    R: np.ndarray | None,
    t: np.ndarray | None,
    confidence: float,
    inlier_ratio: float,
    time_ms: float,
    evidence: list[float] | None = None,
    unseen_share: float = 0.0,
) -> PoseRecord:
    """Score one estimated pose (R, t; None when none was returned) against a GT instance."""
    R_gt, t_gt = np.asarray(inst.R, np.float64), np.asarray(inst.t, np.float64).reshape(3)
    if R is None or t is None:
        return PoseRecord(
            scene_id,
            im_id,
            inst.obj_id,
            float(inst.visib_fract),
            False,
            float("inf"),
            float("inf"),
            False,
            float("nan"),
            float("nan"),
            0.0,
            inlier_ratio,
            time_ms,
            unseen_share=unseen_share,
        )
    model_points = entry.points_mm.cpu().numpy().astype(np.float64)
    # The identity plus the catalogue's discrete symmetries: RRE up to an equivalent rotation.
    symmetries = np.concatenate([np.eye(4)[None], entry.symmetries_discrete]) if entry.symmetric else None
    score = score_pose(model_points, entry.diameter_mm, entry.symmetric, R_gt, t_gt, R, t, symmetries)
    return PoseRecord(
        scene_id,
        im_id,
        inst.obj_id,
        float(inst.visib_fract),
        True,
        float(score.adds_mm),
        float(score.add_s_mm),
        score.success_01d,
        float(score.rre_deg),
        float(score.rte_mm),
        float(confidence),
        inlier_ratio,
        time_ms,
        list(evidence or []),
        unseen_share,
    )


def summarise(bundle: ModelBundle, records: list[PoseRecord], fmr_tau2: float = 0.05) -> EvalReport:
    """Per-object rows and the averages over objects (ADD(S)-0.1d is averaged per object first)."""
    rows: list[dict[str, Any]] = []
    for oid in sorted({r.obj_id for r in records}):
        mine = [r for r in records if r.obj_id == oid]
        found = [r for r in mine if r.found]
        rows.append(
            {
                "object": bundle.objects[oid].name,
                "id": oid,
                "instances": len(mine),
                "ADD(S)-0.1d": float(np.mean([r.success for r in mine])),
                "ADD-S AUC": float(adds_auc(np.array([r.add_s_mm for r in mine]))),
                "RRE deg (median)": float(np.median([r.rre_deg for r in found])) if found else float("nan"),
                "RTE mm (median)": float(np.median([r.rte_mm for r in found])) if found else float("nan"),
                "FMR": float(np.mean([r.inlier_ratio >= fmr_tau2 for r in mine])),
                "inlier ratio": float(np.mean([r.inlier_ratio for r in mine])),
                "unseen share": float(np.mean([r.unseen_share for r in mine])),
                "ms/object": float(np.mean([r.time_ms for r in mine])),
            }
        )
    summary: dict[str, float] = {}
    if rows:
        for key in ("ADD(S)-0.1d", "ADD-S AUC", "FMR", "inlier ratio", "unseen share", "ms/object"):
            summary[key] = float(np.mean([row[key] for row in rows]))
        summary["instances"] = float(len(records))
        rows.append(
            {
                "object": "mean",
                "id": -1,
                "instances": len(records),
                **{k: v for k, v in summary.items() if k != "instances"},
                "RRE deg (median)": float("nan"),
                "RTE mm (median)": float("nan"),
            }
        )
    return EvalReport(rows=rows, records=records, summary=summary)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.evaluate", description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="lmo@latest", help="NAME@REF in the model store")
    parser.add_argument("--store", default=None, help="model store root (default: the bundled store)")
    parser.add_argument("--split", required=True, help="BOP split folder (scenes of rgb/, depth/, ...)")
    parser.add_argument("--prior", choices=["none", "gt"], default="none", help="detection prior")
    parser.add_argument("--max-frames", type=int, default=None)
    parser.add_argument("--backend", choices=["torch", "open3d"], default=None, help="RANSAC backend (default: the checkpoint's)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--refine", action="store_true", help="ICP refinement on the full-resolution depth")
    parser.add_argument("--json", default=None, help="write the table and per-pose records here")
    parser.add_argument(
        "--estimator", default="{}", help="estimator settings over the checkpoint's tuned ones, JSON, e.g. '{\"ransac_iterations\": 3000}'"
    )
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    args = parser.parse_args(argv)
    try:
        overrides = parse_estimator_settings(args.estimator)
        if args.backend:
            overrides["registration_backend"] = args.backend
        cfg = EstimatorConfig.model_validate(overrides) if overrides else None
    except ValueError as exc:  # json.JSONDecodeError and pydantic.ValidationError are ValueErrors
        parser.error(f"--estimator: {exc}")
    if args.threads:
        torch.set_num_threads(args.threads)
    store = ModelStore(args.store or default_root())
    bundle = load_bundle_from_store(store, args.model, args.device)
    report = evaluate_bundle(
        bundle,
        args.split,
        cfg,
        prior=args.prior,
        max_frames=args.max_frames,
        progress=True,
        refine=args.refine,
    )
    print(format_table(report.rows, fmt="markdown"))
    if args.json:
        Path(args.json).write_text(json.dumps(report.to_json(), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
