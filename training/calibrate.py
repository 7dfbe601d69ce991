"""Calibrate the pose confidence on the negatives a client produces, and report it.

    python -m training.calibrate --model lmo@production --split data/lmo_calib \\
        [--eval-split data/lmo_heldout_test] [--real-negatives data/real_ycbv/test] [--json PATH]

A confidence is a promise: a pose at or above the threshold is right (ADD(S) < 0.1 d). It is
fitted (`ConfidenceModel.fit`) on the poses the served estimator returns for the requests a
client makes, each labelled right or wrong against the ground truth (`SAMPLE_KINDS`):

| kind | request | label |
|---|---|---|
| `true_box` | each visible instance with its visible box | ADD(S) < 0.1 d |
| `jittered_box` | that box shifted and rescaled (a sloppy detector) | ADD(S) < 0.1 d |
| `confused_box` | an object given another object's box (a detector's confusion); with one object, a distractor's box | wrong, unless the object is in the box too |
| `clutter_box` | an object given a box on the background | wrong |
| `no_box` | every catalogue object, no detections (the detection-free path) | right when within 0.1 d of an instance; absent objects wrong |

The report gives the fit's ROC AUC and recall at the threshold, the same on a held-out split,
and on real frames without any catalogue object (`--real-negatives`, BOP layout without masks:
`data/real_ycbv/test`) how many answers reach the threshold with each object given every
visible box, given random boxes on the clutter, and with no boxes.
"""

from __future__ import annotations

import argparse
import hashlib
import json
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from tqdm import tqdm

from fcgf6d.bundle import ModelBundle, load_bundle_from_store
from fcgf6d.estimator import Detection, Frame, PoseEstimator
from fcgf6d.estimator_config import EstimatorConfig, parse_estimator_settings
from fcgf6d.metrics import add_or_adds
from fcgf6d.registration import EVIDENCE_REVISION, FEATURE_NAMES, ConfidenceModel, roc_auc
from model_store import ModelStore, default_root

__all__ = ["SAMPLE_KINDS", "Sample", "calibrate", "collect_samples", "main", "real_negative_report", "score_samples"]

SAMPLE_KINDS = ("true_box", "jittered_box", "confused_box", "clutter_box", "no_box")
THRESHOLD = 0.5  # the fitted probability of a right pose at which the service says "confident"


@dataclass(frozen=True)
class Sample:
    """One returned pose: its confidence features (FEATURE_NAMES order), right or wrong, and its kind."""

    features: tuple[float, ...]
    right: bool
    kind: str


def _is_right(bundle: ModelBundle, obj_id: int, R: np.ndarray, t: np.ndarray, truths: Iterable[Any]) -> bool:
    """ADD(S) < 0.1 d against any ground-truth instance of the object."""
    entry = bundle.objects[obj_id]
    points = entry.points_mm.cpu().numpy().astype(np.float64)
    return any(
        add_or_adds(points, np.asarray(i.R, np.float64), np.asarray(i.t, np.float64).reshape(3), R, t, entry.symmetric)
        < 0.1 * entry.diameter_mm
        for i in truths
        if i.obj_id == obj_id
    )


def _box(inst: Any) -> tuple[float, float, float, float] | None:
    from training.evaluate import gt_box

    return gt_box(inst.mask_visib) if inst.mask_visib is not None else None


def _frame_boxes(sample: Any, bundle: ModelBundle, rng: np.random.Generator, min_visib: float) -> list[tuple[str, Detection]]:
    """The boxed requests of one frame, as (kind, detection)."""
    h, w = sample.depth_mm.shape
    visible = [(i, b) for i in sample.instances if i.obj_id in bundle.objects and i.visib_fract >= min_visib and (b := _box(i))]
    present = {i.obj_id for i, _ in visible}
    requests: list[tuple[str, Detection]] = []
    for inst, (x, y, bw, bh) in visible:
        requests.append(("true_box", Detection(inst.obj_id, (x, y, bw, bh))))
        scale = rng.uniform(0.7, 1.4)
        dx, dy = rng.uniform(-0.4, 0.4, 2) * (bw, bh)
        nw, nh = bw * scale, bh * scale
        nx, ny = np.clip(x + dx + (bw - nw) / 2, 0, w - 2), np.clip(y + dy + (bh - nh) / 2, 0, h - 2)
        requests.append(("jittered_box", Detection(inst.obj_id, (float(nx), float(ny), float(min(nw, w - nx)), float(min(nh, h - ny))))))
        others = sorted(set(bundle.objects) - {inst.obj_id})
        if others:
            requests.append(("confused_box", Detection(int(rng.choice(others)), (x, y, bw, bh))))
    # A catalogue of one object has no other object to confuse it with: a detector's confusion
    # is then the object's box put on a distractor shape (one per frame, as often as true boxes).
    distractors = [b for b in getattr(sample, "distractor_boxes", []) if b[2] > 0 and b[3] > 0]
    if len(bundle.objects) == 1 and distractors:
        (only,) = bundle.objects
        for _ in visible:
            dx, dy, dw, dh = distractors[int(rng.integers(len(distractors)))]
            requests.append(("confused_box", Detection(int(only), (float(dx), float(dy), float(dw), float(dh)))))
    # A box on the background: the size of a random visible box, placed where no instance is.
    occupied = np.zeros((h, w), bool)
    for inst, _ in visible:
        occupied |= inst.mask_visib
    for _ in range(2 if visible else 0):
        _, (_, _, bw, bh) = visible[int(rng.integers(len(visible)))]
        x, y = rng.uniform(0, w - bw), rng.uniform(0, h - bh)
        if occupied[int(y) : int(y + bh), int(x) : int(x + bw)].mean() < 0.1:
            obj = int(rng.choice(sorted(set(bundle.objects) - present) or sorted(bundle.objects)))
            requests.append(("clutter_box", Detection(obj, (float(x), float(y), float(bw), float(bh)))))
    return requests


def _boxed_poses(estimator: PoseEstimator, scene: Any, feats: Any, det: Detection) -> list[Any]:
    """The poses of one boxed request; none when its box gave no crop (fewer than 3 measured
    points in it), as the service answers such a box."""
    from fcgf6d.crops import crops_of

    if not scene.has_whole and not crops_of(scene, det.object_id, [det.bbox]):
        return []
    assert scene.request is not None
    poses, _, _ = estimator.solve(scene, feats, scene.request.part([det.object_id], [det]))
    return poses


def cached_samples(estimator: PoseEstimator, split: str | Path, seed: int, max_frames: int | None, cache: Path | None) -> list[Sample]:
    """`collect_samples`, kept in `cache` (one JSON file per model, split, seed and frame count)
    so that a second run, or a refit, does not collect again."""
    if cache is None:
        return collect_samples(estimator, split, seed, max_frames)
    bundle = estimator.bundle
    # The evidence revision in the name: samples collected before a feature changed are not reused;
    # and the hashes of the ranking and of the search settings: others choose other poses.
    ranking = hashlib.sha256(estimator.ranking_model.model_dump_json().encode()).hexdigest()[:8]
    search = hashlib.sha256(estimator.cfg.model_dump_json(exclude={"evidence_features"}).encode()).hexdigest()[:8]
    name = (
        f"{bundle.name}@{bundle.version}-{Path(split).name}-seed{seed}-{max_frames or 'all'}-e{EVIDENCE_REVISION}-r{ranking}-s{search}.json"
    )
    path = cache / name
    if path.is_file():
        return [Sample(tuple(s["features"]), bool(s["right"]), s["kind"]) for s in json.loads(path.read_text())]
    samples = collect_samples(estimator, split, seed, max_frames)
    cache.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps([asdict(s) for s in samples]))
    return samples


def collect_samples(
    estimator: PoseEstimator,
    split: str | Path,
    seed: int,
    max_frames: int | None = None,
    min_visib: float = 0.1,
    kinds: Iterable[str] = SAMPLE_KINDS,
) -> list[Sample]:
    """The poses the estimator returns on a BOP split for each request kind, labelled."""
    from training.bop import BopSplit

    kinds = set(kinds)
    # Every feature, whichever the estimator's confidence model scores: the new fit may use any.
    if estimator.cfg.evidence_features != "all":
        estimator = PoseEstimator(estimator.bundle, estimator.cfg.model_copy(update={"evidence_features": "all"}))
    bundle = estimator.bundle
    reader = BopSplit(split)
    rng = np.random.default_rng(seed)
    samples: list[Sample] = []
    # A frame takes seconds (every request kind, the box-free search included): show how far it is.
    for index in tqdm(
        range(min(len(reader), max_frames or len(reader))), desc=f"calibrate {Path(split).name}", unit="frame", mininterval=2
    ):
        sample = reader[index]
        frame = Frame(rgb=sample.rgb, depth=sample.depth_mm, K=sample.K, depth_scale=1.0)
        requests = [(k, d) for k, d in _frame_boxes(sample, bundle, rng, min_visib) if k in kinds]
        if requests:
            dets = [d for _, d in requests]
            scene = estimator.prepare(frame, estimator.request(sorted({d.object_id for d in dets}), dets))
            feats = estimator.scene_features([scene])[0]
            for kind, det in requests:
                poses = _boxed_poses(estimator, scene, feats, det)
                samples += [Sample(p.evidence, _is_right(bundle, p.object_id, p.R, p.t, sample.instances), kind) for p in poses]
        if "no_box" in kinds:
            result = estimator.estimate(frame)
            samples += [Sample(p.evidence, _is_right(bundle, p.object_id, p.R, p.t, sample.instances), "no_box") for p in result.poses]
    return samples


def score_samples(model: ConfidenceModel, samples: list[Sample], threshold: float = THRESHOLD) -> dict[str, Any]:
    """ROC AUC, recall of right poses and false-positive rate at the threshold, overall and per kind."""
    x = np.array([s.features for s in samples], np.float64)
    y = np.array([s.right for s in samples], bool)
    p = model.predict(x)
    out: dict[str, Any] = {"samples": len(samples), "right": int(y.sum())}
    if 0 < y.sum() < len(y):
        out["roc_auc"] = float(roc_auc(p, y))
    out["recall"] = float((p[y] >= threshold).mean()) if y.any() else None
    out["false_positive_rate"] = float((p[~y] >= threshold).mean()) if (~y).any() else None
    out["per_kind"] = {
        kind: {
            "samples": int(m.sum()),
            "right": int(y[m].sum()),
            "confident_wrong": int(((p >= threshold) & ~y & m).sum()),
            "confident_right": int(((p >= threshold) & y & m).sum()),
        }
        for kind in SAMPLE_KINDS
        if (m := np.array([s.kind == kind for s in samples])).any()
    }
    return out


def _xywh(box: list[float]) -> tuple[float, float, float, float]:
    x, y, w, h = (float(v) for v in box)
    return x, y, w, h


def _read_real_frames(split: str | Path) -> list[tuple[Frame, list[tuple[float, float, float, float]]]]:
    """Frames of a BOP split without masks (rgb/, depth/, scene_camera.json, scene_gt_info.json),
    each with the visible boxes of its instances at least 30 % visible."""
    frames = []
    for scene_dir in sorted(p for p in Path(split).iterdir() if p.is_dir()):
        cameras = json.loads((scene_dir / "scene_camera.json").read_text())
        infos = json.loads((scene_dir / "scene_gt_info.json").read_text())
        for im_id, cam in sorted(cameras.items(), key=lambda kv: int(kv[0])):
            bgr = cv2.imread(str(scene_dir / "rgb" / f"{int(im_id):06d}.png"), cv2.IMREAD_COLOR)
            depth = cv2.imread(str(scene_dir / "depth" / f"{int(im_id):06d}.png"), cv2.IMREAD_UNCHANGED)
            if bgr is None or depth is None:
                raise FileNotFoundError(f"{scene_dir}: image {im_id} has no readable rgb/ or depth/ PNG")
            rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            K = np.asarray(cam["cam_K"], np.float64).reshape(3, 3)
            boxes = [_xywh(i["bbox_visib"]) for i in infos.get(im_id, []) if i.get("visib_fract", 0) >= 0.3]
            frames.append((Frame(rgb=rgb, depth=depth, K=K, depth_scale=float(cam.get("depth_scale", 1.0))), boxes))
    return frames


def _random_boxes(rng: np.random.Generator, size: tuple[int, int], count: int) -> list[tuple[float, float, float, float]]:
    """`count` boxes (x, y, w, h) anywhere in an image of `size` (h, w), 40-200 px a side: boxes
    a detector might put on clutter."""
    h, w = size
    boxes = []
    for _ in range(count):
        bw, bh = rng.uniform(40, [min(200, w), min(200, h)]) if w > 40 and h > 40 else (w, h)
        boxes.append((float(rng.uniform(0, w - bw)), float(rng.uniform(0, h - bh)), float(bw), float(bh)))
    return boxes


def real_negative_report(
    estimator: PoseEstimator, split: str | Path, threshold: float = THRESHOLD, random_boxes: int = 5, seed: int = 0
) -> dict[str, Any]:
    """On real frames that hold no catalogue object: every answer is wrong. Counts the answers
    at or above the threshold with each object given each visible box (decoys), each of
    `random_boxes` random boxes per frame (clutter, drawn from `seed`), and no box at all."""
    rng = np.random.default_rng(seed)
    scores: dict[str, list[float]] = {"decoy_boxes": [], "random_boxes": [], "no_boxes": []}
    for frame, boxes in tqdm(_read_real_frames(split), desc="real negatives", unit="frame", mininterval=2):
        ids = sorted(estimator.bundle.objects)
        for kind, kind_boxes in (("decoy_boxes", boxes), ("random_boxes", _random_boxes(rng, np.shape(frame.depth)[:2], random_boxes))):
            dets = [Detection(obj, box) for box in kind_boxes for obj in ids]
            if not dets:
                continue
            scene = estimator.prepare(frame, estimator.request(ids, dets))
            feats = estimator.scene_features([scene])[0]
            for det in dets:
                scores[kind].append(max((p.confidence for p in _boxed_poses(estimator, scene, feats, det)), default=0.0))
        result = estimator.estimate(frame)
        found = {p.object_id: p.confidence for p in result.poses}
        scores["no_boxes"] += [found.get(obj, 0.0) for obj in ids]

    def summary(values: list[float]) -> dict[str, Any]:
        return {"answers": len(values), "confident": int(sum(v >= threshold for v in values)), "max": float(max(values, default=0.0))}

    return {"split": str(split), **{kind: summary(values) for kind, values in scores.items()}}


def _estimator(bundle: ModelBundle, settings: dict[str, Any] | None) -> PoseEstimator:
    """The bundle's estimator with `settings` (validated `EstimatorConfig` fields) over its tuned ones."""
    return PoseEstimator(bundle, EstimatorConfig.model_validate(settings) if settings else None)


def calibrate(
    bundle: ModelBundle,
    splits: list[str | Path],
    seed: int,
    eval_split: str | Path | None = None,
    real_negatives: str | Path | None = None,
    max_frames: int | None = None,
    feature_names: tuple[str, ...] = FEATURE_NAMES,
    eval_max_frames: int | None = None,
    samples_out: dict[str, list[Sample]] | None = None,
    cache: Path | None = None,
    ranking: str = "kept",
    estimator_settings: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Fit the confidence on `splits` (never the test split) and report it: the manifest's
    `confidence` section ({"model", "threshold", "calibration"}, and "ranking"). `samples_out`,
    when given, receives the labelled samples ("fit", "held_out").

    The samples are the poses that `bundle`'s ranking confidence chose. With `ranking` "kept" the
    section keeps that one as its "ranking", so the service's search stays the one the fit saw
    and the fitted model only reports; with "fitted" the new model chooses too (and the search
    it changes was never calibrated). `estimator_settings` (validated `EstimatorConfig` fields)
    lie over the checkpoint's tuned ones, to calibrate under the search a version will publish."""
    if ranking not in ("kept", "fitted"):
        raise ValueError(f"ranking must be 'kept' or 'fitted', got {ranking!r}")
    estimator = _estimator(bundle, estimator_settings)
    fit_samples = [s for i, split in enumerate(splits) for s in cached_samples(estimator, split, seed + i, max_frames, cache)]
    labels = np.array([s.right for s in fit_samples], bool)
    if not 0 < labels.sum() < len(labels):
        raise ValueError(f"the calibration splits gave {int(labels.sum())} right of {len(labels)} poses: both outcomes are needed")
    # Monotone: a feature whose weight would contradict its meaning is left out (FEATURE_SIGNS).
    x = np.array([s.features for s in fit_samples])
    model = ConfidenceModel.fit(x, labels.astype(np.float64), feature_names=feature_names, monotone=True)
    left_out = [n for n in feature_names if n not in model.feature_names]
    report: dict[str, Any] = {
        "splits": [str(s) for s in splits],
        "seed": seed,
        "left_out": left_out,
        "fit": score_samples(model, fit_samples),
    }
    if samples_out is not None:
        samples_out["fit"] = fit_samples
    section: dict[str, Any] = {"model": model.model_dump(mode="json"), "threshold": THRESHOLD, "calibration": report}
    if ranking == "kept":
        section["ranking"] = {"model": estimator.ranking_model.model_dump(mode="json"), "threshold": estimator.ranking_threshold}
    # The new confidence in the searches that follow (the caller's bundle keeps its own).
    scored = _estimator(bundle.with_confidence(section), estimator_settings)
    if eval_split is not None:
        held_out = cached_samples(scored, eval_split, seed + 1000, eval_max_frames, None)
        report["held_out"] = {"split": str(eval_split), **score_samples(model, held_out)}
        if samples_out is not None:
            samples_out["held_out"] = held_out
    if real_negatives is not None:
        report["real_negatives"] = real_negative_report(scored, real_negatives)
    return section


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.calibrate", description=__doc__.split("\n")[0])
    parser.add_argument("--model", default="lmo@production", help="NAME@REF in the model store")
    parser.add_argument("--store", default=None, help="model store root (default: the bundled store)")
    parser.add_argument("--split", action="append", required=True, help="calibration BOP split (repeat for several renderers)")
    parser.add_argument("--eval-split", default=None, help="held-out BOP split to report on")
    parser.add_argument("--real-negatives", default=None, help="real frames without catalogue objects (BOP layout, no masks)")
    parser.add_argument("--max-frames", type=int, default=None, help="frames of each calibration split")
    parser.add_argument("--eval-max-frames", type=int, default=None, help="frames of the held-out split")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--json", default=None, help="write the confidence section here")
    parser.add_argument("--samples", default=None, help="write the labelled samples here (JSON)")
    parser.add_argument("--cache", type=Path, default=None, help="keep each calibration split's samples here (reused when present)")
    parser.add_argument("--collect-only", action="store_true", help="fill --cache with the splits' samples, fit nothing")
    parser.add_argument("--estimator", default=None, help="estimator settings over the checkpoint's tuned ones, JSON")
    parser.add_argument(
        "--ranking",
        choices=("kept", "fitted"),
        default="kept",
        help="which confidence chooses among candidate poses: kept (the one the samples were collected under) or fitted (the new one)",
    )
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        settings = parse_estimator_settings(args.estimator) if args.estimator else None
    except ValueError as exc:
        parser.error(f"--estimator: {exc}")
    bundle = load_bundle_from_store(ModelStore(args.store or default_root()), args.model)
    if args.collect_only:
        if args.cache is None:
            parser.error("--collect-only needs --cache")
        estimator = _estimator(bundle, settings)
        for i, split in enumerate(args.split):
            print(f"{split}: {len(cached_samples(estimator, split, args.seed + i, args.max_frames, args.cache))} samples")
        return 0
    samples: dict[str, list[Sample]] = {}
    section = calibrate(
        bundle,
        args.split,
        args.seed,
        args.eval_split,
        args.real_negatives,
        args.max_frames,
        eval_max_frames=args.eval_max_frames,
        samples_out=samples,
        cache=args.cache,
        ranking=args.ranking,
        estimator_settings=settings,
    )
    if args.samples:
        Path(args.samples).write_text(json.dumps({k: [asdict(s) for s in v] for k, v in samples.items()}))
    print(json.dumps(section["calibration"], indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(section, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
