"""The instance rules (fcgf6d.instances), on hand-made poses (no network)."""

from __future__ import annotations

import numpy as np
import pytest

from fcgf6d.frames import PoseResult
from fcgf6d.registration import FEATURE_NAMES, ConfidenceModel
from fcgf6d.instances import accepts, rescored

pytestmark = pytest.mark.unit

AGREEMENT = FEATURE_NAMES.index("surface_agreement")
# Reports sigmoid(10 * agreement - 5): agreement 0.5 -> 0.5.
REPORTER = ConfidenceModel(feature_names=("surface_agreement",), weights=(10.0,), bias=-5.0)


def _pose(instance: int, ranked: float, agreement: float) -> PoseResult:
    evidence = [0.0] * len(FEATURE_NAMES)
    evidence[AGREEMENT] = agreement
    return PoseResult(1, "ape", instance, np.eye(3), np.array([0.0, 0.0, 500.0 + 100 * instance]), ranked, 20, tuple(evidence))


def test_the_acceptance_rule() -> None:
    assert accepts(0.2, 0, min_confidence=0.0, instance_threshold=0.5)  # a first instance needs only the floor
    assert not accepts(0.2, 1, min_confidence=0.0, instance_threshold=0.5)  # later ones the threshold too
    assert not accepts(0.6, 0, min_confidence=0.7, instance_threshold=0.5)


def test_rescored_poses_carry_the_reported_confidence_and_keep_the_ranking_order() -> None:
    chosen = [_pose(0, 0.99, 0.9), _pose(1, 0.98, 0.2), _pose(2, 0.97, 0.8)]
    kept = rescored(chosen, REPORTER, threshold=0.5, min_confidence=0.0)
    # The second pose reports 0.05: below the threshold as a second instance, so it is dropped and
    # the third becomes instance 1; order and poses are the ranking's.
    assert [p.instance for p in kept] == [0, 1]
    assert [p.t[2] for p in kept] == [500.0, 700.0]
    np.testing.assert_allclose([p.confidence for p in kept], REPORTER.predict(np.array([chosen[0].evidence, chosen[2].evidence])))
    # The caller's floor applies to the reported score, not to the ranking's.
    assert rescored(chosen[:1], REPORTER, threshold=0.5, min_confidence=0.99) == []
    first_doubtful = rescored([_pose(0, 0.99, 0.3), _pose(1, 0.9, 0.9)], REPORTER, threshold=0.5, min_confidence=0.0)
    assert [round(p.confidence, 3) for p in first_doubtful] == [0.119, 0.982]
