"""Appearance evidence (colour and normal agreement) and the confidence model's named features."""

from __future__ import annotations

import numpy as np
import pytest

from fcgf6d.registration import (
    FEATURE_NAMES,
    GEOMETRIC_FEATURE_NAMES,
    ConfidenceModel,
    Observation,
    Registration,
    depth_normals,
    pose_evidence,
)
from fcgf6d.registration.appearance import appearance_agreement, chromaticity

pytestmark = pytest.mark.unit

K = np.array([[500.0, 0, 80], [0, 500, 60], [0, 0, 1]])


def _plane_depth(tilt: float = 0.0) -> np.ndarray:
    """(120, 160) depth of a plane at 800 mm, tilted about the camera's y axis by `tilt` (z grows with x)."""
    cols = np.arange(160)[None, :].repeat(120, 0)
    x_over_z = (cols - K[0, 2]) / K[0, 0]
    return (800.0 / (1.0 - np.tan(tilt) * x_over_z)).astype(np.float32)


def test_depth_normals_of_a_plane_face_the_camera_along_its_normal() -> None:
    normals = depth_normals(_plane_depth(), K)
    inner = normals[5:-5, 5:-5].reshape(-1, 3)
    np.testing.assert_allclose(inner, np.tile([0, 0, -1], (len(inner), 1)), atol=1e-6)
    tilted = depth_normals(_plane_depth(np.deg2rad(30)), K)[60, 80]
    assert abs(np.dot(tilted, [np.sin(np.deg2rad(30)), 0, -np.cos(np.deg2rad(30))])) == pytest.approx(1.0, abs=1e-3)
    holes = _plane_depth()
    holes[50:60, 50:60] = 0
    assert not depth_normals(holes, K)[49:61, 49:61].any(axis=-1)[1:-1, 1:-1].any()
    with pytest.raises(ValueError, match="depth_mm"):
        depth_normals(np.zeros(5), K)


def test_colour_agreement_ignores_brightness_and_rejects_another_hue() -> None:
    rgb = np.zeros((4, 4, 3), np.uint8)
    rgb[..., 0], rgb[..., 1], rgb[..., 2] = 120, 60, 30  # a dim orange
    rows, cols = np.array([0, 1, 2, 3]), np.array([0, 1, 2, 3])
    orange = np.tile([0.9, 0.45, 0.225], (4, 1))  # the same chromaticity, brighter
    blue = np.tile([0.1, 0.2, 0.9], (4, 1))
    assert appearance_agreement(orange, None, rows, cols, rgb, None).colour_agreement == 1.0
    assert appearance_agreement(blue, None, rows, cols, rgb, None).colour_agreement == 0.0
    assert appearance_agreement(orange[:0], None, rows[:0], cols[:0], rgb, None).colour_agreement == 0.0
    np.testing.assert_allclose(chromaticity(np.array([[2.0, 1.0, 1.0]])), [[0.5, 0.25]], atol=1e-6)


def test_pose_evidence_sees_a_matching_and_a_mismatching_patch() -> None:
    """A flat square model patch posed on the plane agrees in depth; its colour and normals
    agree when they are the image's, not otherwise."""
    depth = _plane_depth()
    rgb = np.full((120, 160, 3), (200, 40, 40), np.uint8)
    grid = np.stack(np.meshgrid(np.linspace(-40, 40, 30), np.linspace(-40, 40, 30)), -1).reshape(-1, 2)
    points = np.column_stack([grid, np.zeros(len(grid))])
    normals = np.tile([0.0, 0.0, -1.0], (len(points), 1))
    reg = Registration(
        R=np.eye(3),
        t=np.array([0.0, 0.0, 800.0]),
        inlier_count=50,
        inlier_ratio=0.5,
        rmse_mm=2.0,
        inlier_pairs=np.zeros((0, 2), np.int64),
        iterations=1,
        ok=True,
        backend="torch",
    )
    seen = Observation(rgb, depth_normals(depth, K))
    red = pose_evidence(
        reg, points, normals, np.eye(3), reg.t, depth, K, 10.0, colors=np.tile([0.8, 0.16, 0.16], (len(points), 1)), observation=seen
    )
    assert red.agree_ratio > 0.95 and red.colour_agreement > 0.95 and red.normal_agreement > 0.99
    green = pose_evidence(
        reg, points, normals, np.eye(3), reg.t, depth, K, 10.0, colors=np.tile([0.1, 0.8, 0.1], (len(points), 1)), observation=seen
    )
    assert green.colour_agreement == 0.0
    # Tilted model normals (the pose's surface is not the image's) lower the normal agreement.
    side = np.tile([np.sin(1.2), 0.0, -np.cos(1.2)], (len(points), 1))
    tilted = pose_evidence(
        reg, points, side, np.eye(3), reg.t, depth, K, 10.0, colors=np.tile([0.8, 0.16, 0.16], (len(points), 1)), observation=seen
    )
    assert tilted.normal_agreement == pytest.approx(np.cos(1.2), abs=0.02)
    # Without an observation the appearance features are 0, the geometric ones unchanged.
    plain = pose_evidence(reg, points, normals, np.eye(3), reg.t, depth, K, 10.0)
    assert plain.colour_agreement == plain.normal_agreement == 0.0 and plain.agree_ratio == red.agree_ratio


def test_a_geometric_confidence_model_scores_full_feature_rows_as_before() -> None:
    rng = np.random.default_rng(0)
    rows = rng.uniform(0, 1, (20, len(FEATURE_NAMES)))
    old = ConfidenceModel.default()
    assert old.feature_names == GEOMETRIC_FEATURE_NAMES
    np.testing.assert_allclose(old.predict(rows), old.predict(rows[:, : len(GEOMETRIC_FEATURE_NAMES)]))
    assert old(rows[0]) == pytest.approx(float(old.predict(rows[:1])[0]))
    labels = (rows[:, FEATURE_NAMES.index("colour_agreement")] > 0.5).astype(float)
    fitted = ConfidenceModel.fit(rows, labels, feature_names=FEATURE_NAMES)
    assert fitted.weights[FEATURE_NAMES.index("colour_agreement")] > 0
    colour_only = ConfidenceModel.fit(rows, labels, feature_names=("colour_agreement",))
    assert colour_only.predict(rows).shape == (20,)
    with pytest.raises(ValueError, match="unknown confidence features"):
        ConfidenceModel(feature_names=("shininess",), weights=(1.0,), bias=0.0)
    with pytest.raises(ValueError, match="features must be"):
        old.predict(rows[:, :3])
