"""The object search of a request without detections: proposal crops, best-ranked first.

`PoseEstimator.prepare` ranks each object's candidate regions (`fcgf6d.proposals`) and cuts the
first-ranked crop of every object, which goes through the network with the frame. Here each
object's crops are searched in rank order; the next rank's crops of all objects still unsettled
(best pose below `EstimatorConfig.proposal_stop_confidence`, or more instances wanted) go through
the network in one batch, and so on. The poses are then chosen by confidence: most confident
first, instances at least half a diameter apart, later instances only above the calibrated
threshold.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence

import numpy as np
import torch

from fcgf6d.bundle import ModelBundle, ObjectEntry
from fcgf6d.crops import cut_crop, in_box_region
from fcgf6d.frames import Cancelled, PoseResult, PreparedScene, SceneCrop, SceneFeatures
from fcgf6d.proposals import proposal_detections
from fcgf6d.search import CloudFeatures, ObjectSearch, pose_result

__all__ = ["choose_instances", "search_proposals"]


def search_proposals(
    bundle: ModelBundle,
    searches: dict[int, ObjectSearch],
    cloud_features: CloudFeatures,
    scene: PreparedScene,
    scene_feats: SceneFeatures,
    max_instances: int,
    stop_confidence: float,
    seed: int,
    timings: dict[str, float],
    should_stop: Callable[[], bool] | None = None,
) -> dict[int, dict[int, PoseResult | None]]:
    """Each object's pose candidates by proposal rank, {rank: its crop's pose, or None where the
    crop gave none}, with the ranks searched, for every object of `searches`.

    Args:
        searches: {object id: its ObjectSearch}; scene: prepared with `proposals` (rank-0 crops
            in `scene.crops`); scene_feats: its features.
        max_instances: > 1 searches every proposal; 1 stops an object at its first pose of at
            least `stop_confidence`.
        timings: adds the later ranks' cut and network pass to "proposal_crops" (the searches add
            to "registration").
        should_stop: checked before each crop's network pass and search; True raises `Cancelled`.
    """
    assert scene.proposals is not None and scene.crop_source is not None
    candidates: dict[int, dict[int, PoseResult | None]] = {obj_id: {} for obj_id in searches}
    ranked: list[tuple[SceneCrop, torch.Tensor]] = list(zip(scene.crops, scene_feats.crops))
    ranks = max((len(p) for p in scene.proposals.values()), default=0)
    for rank in range(ranks):
        if rank > 0:
            unsettled = {
                obj_id for obj_id, found in candidates.items()
                if max_instances > 1 or not any(p is not None and p.confidence >= stop_confidence for p in found.values())
            }
            dets = [d for d in proposal_detections(scene.proposals, rank) if d.object_id in unsettled]
            if not dets:
                break
            _stop_if(should_stop, rank)
            start = time.perf_counter()
            rng = np.random.default_rng(seed + rank)
            crops = []
            for det in dets:
                crop = cut_crop(*scene.crop_source, None, det, bundle, rng)
                if crop is None:
                    candidates[det.object_id][rank] = None
                else:
                    crops.append(crop)
            ranked = list(zip(crops, cloud_features(crops)))
            timings["proposal_crops"] += (time.perf_counter() - start) * 1e3
        for crop, feats in ranked:
            _stop_if(should_stop, rank)
            search = searches.get(crop.object_id)
            if search is None:
                continue
            best = None
            if crop.in_box.any():
                region_mm, region_feats, _ = in_box_region(crop, feats)
                best = search.best(scene, region_mm, region_feats, np.arange(len(region_mm)))
            candidates[crop.object_id][rank] = None if best is None else pose_result(search.entry, 0, best)
    return candidates


def _stop_if(should_stop: Callable[[], bool] | None, rank: int) -> None:
    if should_stop is not None and should_stop():
        raise Cancelled(f"the proposal search stopped at rank {rank}")


def choose_instances(
    entry: ObjectEntry, candidates: Sequence[PoseResult | None], max_instances: int, min_confidence: float, instance_threshold: float
) -> list[PoseResult]:
    """Up to `max_instances` of one object's candidates (None: a crop without a pose), most
    confident first: each at least half a diameter from those kept (else it is the same instance
    found twice), the first at least `min_confidence`, later ones also at least `instance_threshold`."""
    chosen: list[PoseResult] = []
    for pose in sorted((p for p in candidates if p is not None), key=lambda p: -p.confidence):
        if len(chosen) == max_instances or pose.confidence < min_confidence or (chosen and pose.confidence < instance_threshold):
            break
        if any(np.linalg.norm(pose.t - kept.t) < 0.5 * entry.diameter_mm for kept in chosen):
            continue
        chosen.append(dataclasses.replace(pose, instance=len(chosen)))
    return chosen
