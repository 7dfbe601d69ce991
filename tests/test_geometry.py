"""Geometry against hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from fcgf6d.geometry import backproject, fill_depth_holes, intrinsics_matrix, sample_indices, transform_points, voxelize

pytestmark = pytest.mark.unit

K = intrinsics_matrix(500.0, 400.0, 32.0, 24.0)


def test_backproject_plane_at_known_depth() -> None:
    depth = np.full((48, 64), 1000, np.uint16)
    depth[0, 0] = 0  # no measurement: dropped
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[24, 32] = (255, 128, 0)
    cloud = backproject(depth, K, depth_scale=1.0, rgb=rgb)
    assert cloud.points_mm.shape == (48 * 64 - 1, 3)
    assert np.allclose(cloud.points_mm[:, 2], 1000.0)
    # Pixel (row 24, col 32) is the principal point: x = y = 0.
    idx = np.flatnonzero((cloud.pixels[:, 0] == 24) & (cloud.pixels[:, 1] == 32))[0]
    assert np.allclose(cloud.points_mm[idx], [0.0, 0.0, 1000.0])
    assert np.allclose(cloud.colors[idx], [1.0, 128 / 255, 0.0])
    # Pixel (row 0, col 63): x = (63 - 32) * 1000 / 500 = 62, y = (0 - 24) * 1000 / 400 = -60.
    idx = np.flatnonzero((cloud.pixels[:, 0] == 0) & (cloud.pixels[:, 1] == 63))[0]
    assert np.allclose(cloud.points_mm[idx], [62.0, -60.0, 1000.0])


def test_backproject_depth_scale_and_checks() -> None:
    depth = np.full((4, 4), 100, np.uint16)
    assert np.allclose(backproject(depth, K, depth_scale=0.1).points_mm[:, 2], 10.0)
    with pytest.raises(ValueError, match="depth_scale"):
        backproject(depth, K, depth_scale=0.0)
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        backproject(depth, np.eye(4))
    with pytest.raises(ValueError, match="rgb must have shape"):
        backproject(depth, K, rgb=np.zeros((3, 4, 3), np.uint8))


def test_fill_depth_holes_fills_a_small_hole_at_surface_depth() -> None:
    depth = np.full((120, 160), 800.0, np.float32)
    depth[50:56, 70:76] = 0.0  # a 6 x 6 hole
    filled = fill_depth_holes(depth)
    assert np.all(filled[50:56, 70:76] > 0)
    assert np.allclose(filled[50:56, 70:76], 800.0, atol=1.0)
    assert np.allclose(filled[5:-5, 5:-5], 800.0, atol=1.0)


def test_fill_depth_holes_keeps_empty_far_from_measurements() -> None:
    depth = np.zeros((120, 160), np.float32)
    depth[:, :40] = 600.0
    filled = fill_depth_holes(depth)
    # The dilations reach a few pixels, never 100 pixels into an empty region.
    assert np.all(filled[:, 100:] == 0)
    assert np.allclose(filled[10:-10, 5:30], 600.0, atol=1.0)


def test_fill_depth_holes_leaves_measured_pixels_as_measured() -> None:
    """On noisy depth (sigma 8 mm, as the renders at 1.5 m) the completion's dilations take the
    nearest value around each pixel: measured pixels must not move, and a near object must not
    spread over the measured background beside it; only the holes get values."""
    rng = np.random.default_rng(0)
    depth = (1500.0 + rng.normal(0.0, 8.0, size=(120, 160))).astype(np.float32)
    depth[40:80, 40:80] = 900.0  # a near box in front of the plane
    depth[60:64, 100:104] = 0.0  # a hole in the plane
    measured = depth > 0
    filled = fill_depth_holes(depth)
    assert np.array_equal(filled[measured], depth[measured])
    hole = filled[60:64, 100:104]
    assert np.all(np.abs(hole - 1500.0) < 40.0), hole
    # The completion alone moves the plane toward the camera and the box over its border.
    smoothed = fill_depth_holes(depth, keep_measured=False)
    plane = measured.copy()
    plane[36:84, 36:84] = False
    assert np.mean(smoothed[plane] - depth[plane]) < -4.0
    assert np.all(smoothed[45:75, 38] < 1200.0)  # two pixels left of the box: pulled to its depth


def test_voxelize_one_representative_per_voxel() -> None:
    points = np.array([[0.1, 0.1, 0.1], [0.9, 0.2, 0.3], [1.5, 0.0, 0.0], [-0.5, 0.0, 0.0]], np.float32)
    vox = voxelize(points, 1.0, mode="first")
    assert vox.coords.tolist() == [[-1, 0, 0], [0, 0, 0], [1, 0, 0]]
    assert vox.inverse.tolist() == [1, 1, 2, 0]
    assert vox.representative.tolist() == [3, 0, 2]
    assert np.array_equal(vox.coords[vox.inverse], np.floor(points).astype(np.int32))
    for mode in ("random", "mean"):
        v = voxelize(points, 1.0, mode=mode, rng=np.random.default_rng(1))
        assert np.array_equal(v.inverse[v.representative], np.arange(len(v.coords)))


def test_sampling_and_transform() -> None:
    rng = np.random.default_rng(3)
    idx = sample_indices(100, 10, rng)
    assert len(np.unique(idx)) == 10 and idx.max() < 100
    assert np.array_equal(sample_indices(5, 10, rng), np.arange(5))
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    out = transform_points(np.array([[1.0, 0.0, 0.0]]), R, np.array([0.0, 0.0, 5.0]))
    assert np.allclose(out, [[0.0, 1.0, 5.0]])
