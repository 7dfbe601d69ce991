"""Pose metrics on hand-computed cases."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from fcgf6d.metrics import (
    PoseScore,
    accuracy_per_object,
    add,
    add_or_adds,
    adds,
    adds_auc,
    fmr,
    format_table,
    inlier_ratio,
    rre_deg,
    rte_mm,
    score_pose,
)

pytestmark = pytest.mark.unit


def rot(axis: list[float], deg: float) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.asarray(axis, np.float64) / np.linalg.norm(axis) * np.deg2rad(deg))
    return R


@pytest.fixture
def cloud() -> np.ndarray:
    return np.random.default_rng(0).uniform(-50, 50, size=(500, 3))


def test_add_of_a_translation_offset_is_that_offset(cloud: np.ndarray) -> None:
    R = rot([0.3, -1, 0.5], 40)
    t = np.array([10.0, -20.0, 700.0])
    assert add(cloud, R, t, R, t + [3.0, 4.0, 0.0]) == pytest.approx(5.0)
    assert add(cloud, R, t, R, t) == pytest.approx(0.0)


def test_add_of_a_rotation_about_a_point_matches_the_chord_lengths() -> None:
    # Two points at radius 10 about the z axis rotated by 90 degrees move by 10 * sqrt(2) each.
    pts = np.array([[10.0, 0, 0], [0, -10.0, 0]])
    assert add(pts, np.eye(3), np.zeros(3), rot([0, 0, 1], 90), np.zeros(3)) == pytest.approx(10 * math.sqrt(2))


def test_symmetric_object_rotated_by_its_symmetry_has_zero_adds_but_positive_add() -> None:
    # A regular 8-gon prism (sampled vertices) is symmetric under 45-degree turns about z.
    ang = np.arange(8) * np.pi / 4
    ring = np.stack([30 * np.cos(ang), 30 * np.sin(ang), np.zeros(8)], axis=1)
    pts = np.concatenate([ring, ring + [0, 0, 40]])
    R_gt, t_gt = rot([1, 0.2, 0], 30), np.array([0, 0, 500.0])
    R_est = R_gt @ rot([0, 0, 1], 45)
    assert adds(pts, R_gt, t_gt, R_est, t_gt) == pytest.approx(0.0, abs=1e-9)
    assert add(pts, R_gt, t_gt, R_est, t_gt) == pytest.approx(2 * 30 * math.sin(np.pi / 8))
    assert add_or_adds(pts, R_gt, t_gt, R_est, t_gt, symmetric=True) == pytest.approx(0.0, abs=1e-9)
    assert add_or_adds(pts, R_gt, t_gt, R_est, t_gt, symmetric=False) > 20


def test_missing_estimate_is_infinite_everywhere(cloud: np.ndarray) -> None:
    assert add(cloud, np.eye(3), np.zeros(3), None, None) == math.inf
    assert adds(cloud, np.eye(3), np.zeros(3), None, np.zeros(3)) == math.inf
    assert rre_deg(np.eye(3), None) == math.inf and rte_mm(np.zeros(3), None) == math.inf
    score = score_pose(cloud, 100.0, False, np.eye(3), np.zeros(3), None, None)
    assert not score.success_01d and score.add_s_mm == math.inf


def test_bad_shapes_are_rejected(cloud: np.ndarray) -> None:
    with pytest.raises(ValueError, match="points_mm"):
        add(cloud[:, :2], np.eye(3), np.zeros(3), np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match="estimate"):
        add(cloud, np.eye(3), np.zeros(3), np.eye(4), np.zeros(3))


def test_auc_all_perfect_is_100_all_missing_is_0() -> None:
    assert adds_auc([0.0] * 10) == pytest.approx(100.0)
    assert adds_auc([math.inf] * 10) == 0.0
    assert adds_auc([150.0, 101.0]) == 0.0  # beyond the 100 mm range counts as failure


def test_auc_follows_the_voc_step_rule() -> None:
    # Sorted errors 20, 60 -> precisions 0.5, 1; area 20 * 0.5 + 40 * 1 + 40 * 1 = 90 of 100.
    assert adds_auc([60.0, 20.0]) == pytest.approx(90.0)
    # One missing pose of two caps the curve at 0.5: 20 * 0.5 + 80 * 0.5 = 50.
    assert adds_auc([20.0, math.inf]) == pytest.approx(50.0)
    # Many uniform errors in [0, 100]: close to the true area under a linear ramp, 50.
    errs = np.linspace(0, 100, 10001)
    assert adds_auc(errs) == pytest.approx(50.0, abs=0.05)


def test_accuracy_per_object_averages_objects_not_instances() -> None:
    errors = {1: [1.0, 2.0, 50.0, 60.0], 2: [5.0], 3: [math.inf, 1.0]}
    per, mean = accuracy_per_object(errors, {1: 100.0, 2: 40.0, 3: 100.0})
    assert per == {1: 0.5, 2: 0.0, 3: 0.5}
    assert mean == pytest.approx((0.5 + 0.0 + 0.5) / 3)
    with pytest.raises(ValueError, match="diameter"):
        accuracy_per_object({4: [1.0]}, {})


def test_rre_of_a_known_rotation_and_symmetry_aware_rre() -> None:
    R_gt = rot([0.2, 1, -0.4], 70)
    assert rre_deg(R_gt, R_gt @ rot([1, 2, 3], 25)) == pytest.approx(25.0)
    assert rre_deg(R_gt, R_gt) == pytest.approx(0.0, abs=1e-6)
    flip = np.eye(4)
    flip[:3, :3] = rot([0, 0, 1], 180)
    syms = np.stack([np.eye(4), flip])
    R_est = R_gt @ rot([0, 0, 1], 175)
    assert rre_deg(R_gt, R_est) == pytest.approx(175.0)
    assert rre_deg(R_gt, R_est, syms) == pytest.approx(5.0)


def test_rte() -> None:
    assert rte_mm([1.0, 2.0, 3.0], [4.0, 6.0, 3.0]) == pytest.approx(5.0)


def test_inlier_ratio_and_fmr() -> None:
    rng = np.random.default_rng(1)
    obj = rng.uniform(-40, 40, (100, 3))
    R, t = rot([1, 1, 0], 33), np.array([5.0, -3.0, 600.0])
    scene = obj @ R.T + t
    scene[:30] += [0.0, 0.0, 50.0]  # 30 wrong matches
    assert inlier_ratio(obj, scene, R, t, tau1_mm=10.0) == pytest.approx(0.7)
    assert inlier_ratio(np.zeros((0, 3)), np.zeros((0, 3)), R, t, 10.0) == 0.0
    assert fmr([0.7, 0.04, 0.05, 0.0]) == pytest.approx(0.5)
    with pytest.raises(ValueError):
        inlier_ratio(obj, scene[:5], R, t, 10.0)


def test_format_table_markdown_and_json() -> None:
    rows = [{"object": "ape", "add": 1.234, "n": 3}, {"object": "can", "add": math.inf, "n": 0}]
    md = format_table(rows)
    assert md.splitlines()[0] == "| object | add | n |"
    assert "| ape | 1.23 | 3 |" in md and "| can | inf | 0 |" in md
    data = json.loads(format_table(rows, fmt="json"))
    assert data[1] == {"object": "can", "add": None, "n": 0}
    score = PoseScore(1.0, 0.5, 0.5, 2.0, 3.0, True)
    assert "add_s_mm" in format_table([score])
