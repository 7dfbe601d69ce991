"""Which of an object's candidate poses a request answers with: the acceptance rule of every
instance, the choice of instances among regions, and their re-scoring by a reported confidence
(`fcgf6d.search_policy` applies them)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from fcgf6d.bundle import ObjectEntry
from fcgf6d.frames import PoseResult
from fcgf6d.registration import ConfidenceModel

__all__ = ["accepts", "choose_instances", "rescored"]


def accepts(confidence: float, found_before: int, min_confidence: float, instance_threshold: float) -> bool:
    """The acceptance rule of every instance: at least `min_confidence`, and for second and later
    instances of an object (`found_before` > 0) also the calibrated threshold."""
    return confidence >= min_confidence and (found_before == 0 or confidence >= instance_threshold)


def choose_instances(
    entry: ObjectEntry, candidates: Sequence[PoseResult | None], max_instances: int, min_confidence: float, instance_threshold: float
) -> list[PoseResult]:
    """Up to `max_instances` of one object's candidates (None: a region without a pose), most
    confident first: each at least half a diameter from those kept (else it is the same instance
    found twice), the first at least `min_confidence`, later ones also at least `instance_threshold`."""
    chosen: list[PoseResult] = []
    for pose in sorted((p for p in candidates if p is not None), key=lambda p: -p.confidence):
        if len(chosen) == max_instances or not accepts(pose.confidence, len(chosen), min_confidence, instance_threshold):
            break
        if any(np.linalg.norm(pose.t - kept.t) < 0.5 * entry.diameter_mm for kept in chosen):
            continue
        chosen.append(dataclasses.replace(pose, instance=len(chosen)))
    return chosen


def rescored(chosen: Sequence[PoseResult], model: ConfidenceModel, threshold: float, min_confidence: float) -> list[PoseResult]:
    """The chosen instances (in the ranking's order) with `model`'s confidence on their evidence,
    those that pass the acceptance rule (`accepts`) on it, renumbered."""
    kept: list[PoseResult] = []
    for pose in chosen:
        confidence = float(model(pose.evidence))
        if accepts(confidence, len(kept), min_confidence, threshold):
            kept.append(dataclasses.replace(pose, instance=len(kept), confidence=confidence))
    return kept
