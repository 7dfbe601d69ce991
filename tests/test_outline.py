"""Outline evidence: the measured surface ends at a right pose's outline, carries on past a fit on clutter."""

from __future__ import annotations

import numpy as np
import pytest

from fcgf6d.registration import depth_normals
from fcgf6d.registration.outline import NO_EVIDENCE, outline_continuity

pytestmark = pytest.mark.unit

K = np.array([[500.0, 0, 80], [0, 500, 60], [0, 0, 1]])
POSE_T = np.array([0.0, 0.0, 800.0])


def _square_patch(half_mm: float = 30.0, n: int = 40) -> np.ndarray:
    """(n*n, 3) points of a flat square in the model's z = 0 plane, mm."""
    grid = np.stack(np.meshgrid(np.linspace(-half_mm, half_mm, n), np.linspace(-half_mm, half_mm, n)), -1).reshape(-1, 2)
    return np.column_stack([grid, np.zeros(len(grid))])


def _patch_mask(points: np.ndarray) -> np.ndarray:
    """(120, 160) bool: the pixels the patch covers at POSE_T (its projected square)."""
    cols = np.arange(160)[None, :].repeat(120, 0)
    rows = np.arange(120)[:, None].repeat(160, 1)
    x, y = (cols - K[0, 2]) * 800.0 / K[0, 0], (rows - K[1, 2]) * 800.0 / K[1, 1]
    half = np.abs(points[:, 0]).max()
    return (np.abs(x) <= half) & (np.abs(y) <= half)


def test_a_patch_of_a_larger_surface_continues_past_its_outline() -> None:
    points = _square_patch()
    wall = np.full((120, 160), 800.0, np.float32)  # the patch fits a wall that goes on
    assert outline_continuity(points, np.eye(3), POSE_T, wall, K, tol_mm=10.0) == pytest.approx(1.0)


def test_an_object_in_front_of_the_background_does_not() -> None:
    points = _square_patch()
    scene = np.full((120, 160), 1200.0, np.float32)
    scene[_patch_mask(points)] = 800.0
    assert outline_continuity(points, np.eye(3), POSE_T, scene, K, tol_mm=10.0) == pytest.approx(0.0)
    # An occluder in front of the ring is not a continuation either.
    scene[:, :20] = 500.0
    assert outline_continuity(points, np.eye(3), POSE_T, scene, K, tol_mm=10.0) == pytest.approx(0.0)


def _on_a_support(points: np.ndarray) -> tuple[np.ndarray, int]:
    """(120, 160) depth of the patch before a far background, standing on a support at its own
    depth below it, and the patch's bottom pixel row."""
    scene = np.full((120, 160), 1200.0, np.float32)
    mask = _patch_mask(points)
    scene[mask] = 800.0
    bottom = int(np.flatnonzero(mask.any(1)).max())
    scene[bottom + 1 :, :] = 800.0
    return scene, bottom


def test_a_support_under_the_object_continues_only_its_lower_edge() -> None:
    points = _square_patch()
    scene, _ = _on_a_support(points)
    share = outline_continuity(points, np.eye(3), POSE_T, scene, K, tol_mm=10.0)
    assert 0.1 < share < 0.5


def test_a_support_meeting_the_object_at_an_angle_is_a_crease_not_a_continuation() -> None:
    points = _square_patch()
    scene, bottom = _on_a_support(points)  # continuous in depth below the object
    normals = np.zeros((120, 160, 3), np.float32)
    normals[...] = (0.0, 0.0, -1.0)
    tilted = np.deg2rad(60.0)
    normals[bottom + 1 :, :] = (0.0, -np.sin(tilted), -np.cos(tilted))  # a table seen at 60 degrees
    by_depth = outline_continuity(points, np.eye(3), POSE_T, scene, K, tol_mm=10.0)
    assert by_depth > 0.1
    assert outline_continuity(points, np.eye(3), POSE_T, scene, K, tol_mm=10.0, normal_map=normals) == pytest.approx(0.0)
    # The same plane carrying on (normals alike) still continues; unknown normals never do.
    flat = np.broadcast_to(np.array([0.0, 0.0, -1.0], np.float32), (120, 160, 3))
    assert outline_continuity(points, np.eye(3), POSE_T, scene, K, tol_mm=10.0, normal_map=flat) == pytest.approx(by_depth)
    wall = np.full((120, 160), 800.0, np.float32)
    assert outline_continuity(points, np.eye(3), POSE_T, wall, K, tol_mm=10.0, normal_map=flat) == pytest.approx(1.0)
    assert outline_continuity(points, np.eye(3), POSE_T, wall, K, tol_mm=10.0, normal_map=np.zeros((120, 160, 3))) == 0.0
    with pytest.raises(ValueError, match="normal_map"):
        outline_continuity(points, np.eye(3), POSE_T, wall, K, tol_mm=10.0, normal_map=np.zeros((120, 160)))


def test_ring_pixels_without_depth_are_ignored_and_no_ring_is_no_evidence() -> None:
    points = _square_patch()
    scene = np.full((120, 160), 1200.0, np.float32)
    scene[_patch_mask(points)] = 800.0
    scene[:60] = 0  # the upper half of the ring unmeasured
    assert outline_continuity(points, np.eye(3), POSE_T, scene, K, tol_mm=10.0) == pytest.approx(0.0)
    assert outline_continuity(points, np.eye(3), POSE_T, np.zeros((120, 160)), K, tol_mm=10.0) == NO_EVIDENCE
    behind = np.array([0.0, 0.0, -800.0])
    assert outline_continuity(points, np.eye(3), behind, scene, K, tol_mm=10.0) == NO_EVIDENCE
    outside = np.array([5000.0, 0.0, 800.0])
    assert outline_continuity(points, np.eye(3), outside, scene, K, tol_mm=10.0) == NO_EVIDENCE


def test_bad_arguments_name_the_shape() -> None:
    depth = np.full((120, 160), 800.0)
    with pytest.raises(ValueError, match=r"points_mm must be \(N, 3\)"):
        outline_continuity(np.zeros((5, 2)), np.eye(3), POSE_T, depth, K, 10.0)
    with pytest.raises(ValueError, match="depth_mm"):
        outline_continuity(_square_patch(), np.eye(3), POSE_T, depth[0], K, 10.0)
    with pytest.raises(ValueError, match="K must be"):
        outline_continuity(_square_patch(), np.eye(3), POSE_T, depth, K[:2], 10.0)
    with pytest.raises(ValueError, match="tol_mm"):
        outline_continuity(_square_patch(), np.eye(3), POSE_T, depth, K, 0.0)


def test_true_poses_on_rendered_frames_keep_a_low_continuity(rendered_frames, lmo_catalogue) -> None:
    """On the project's renders (objects on a table among distractors) the surface around a
    visible object's outline mostly jumps away: only the contact with the table continues."""
    models = {m.id: m for m in lmo_catalogue}
    shares = [
        outline_continuity(
            models[i["obj_id"]].vertices.astype(np.float64), i["R"], i["t"], frame.depth.astype(np.float64), frame.K, tol_mm=10.0
        )
        for frame in rendered_frames
        for i in frame.instances
        if i["obj_id"] in models and i["visib_fract"] >= 0.5
    ]
    assert len(shares) >= 5
    assert np.median(shares) < 0.3 and max(shares) < 0.7, shares
    # With the depth normals the contacts with the table no longer count.
    smooth = [
        outline_continuity(
            models[i["obj_id"]].vertices.astype(np.float64),
            i["R"],
            i["t"],
            frame.depth.astype(np.float64),
            frame.K,
            tol_mm=10.0,
            normal_map=depth_normals(frame.depth, frame.K),
        )
        for frame in rendered_frames
        for i in frame.instances
        if i["obj_id"] in models and i["visib_fract"] >= 0.5
    ]
    assert np.median(smooth) < np.median(shares) and all(a <= b + 1e-9 for a, b in zip(smooth, shares)), (smooth, shares)
