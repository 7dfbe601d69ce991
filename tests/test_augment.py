"""Colour jitter acts per point on three channels; random erasing removes only points within rho."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from training.augment import (
    adjust_hue,
    adjust_saturation,
    color_jitter,
    erase_around,
    erasing_centre,
)

pytestmark = pytest.mark.unit


def _hsv(colors: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(colors[:, None, :], np.float32), cv2.COLOR_RGB2HSV)[:, 0]


def _coloured(n: int = 400, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    hsv = np.stack([rng.uniform(0, 360, n), rng.uniform(0.4, 0.9, n), rng.uniform(0.4, 0.9, n)], 1)
    return cv2.cvtColor(hsv.astype(np.float32)[:, None, :], cv2.COLOR_HSV2RGB)[:, 0]


def test_jitter_changes_hue_and_saturation_of_coloured_points() -> None:
    colors = _coloured()
    before = _hsv(colors)
    # Hue only: saturation and value stay, hue turns by the shift.
    shifted = _hsv(adjust_hue(colors, 0.1))
    turn = np.mod(shifted[:, 0] - before[:, 0] + 180.0, 360.0) - 180.0
    assert np.allclose(turn, 36.0, atol=1.0)
    assert np.allclose(shifted[:, 1], before[:, 1], atol=1e-3)
    # Saturation only: less saturated, same hue.
    desat = _hsv(adjust_saturation(colors, 0.5))
    assert np.all(desat[:, 1] < before[:, 1] - 0.05)
    # The random jitter moves both, in a way that differs from point to point (per-pixel ops).
    jittered = _hsv(color_jitter(colors, np.random.default_rng(3), 0.0, 0.0, 0.5, 0.2))
    hue_turn = np.abs(np.mod(jittered[:, 0] - before[:, 0] + 180.0, 360.0) - 180.0)
    assert np.median(hue_turn) > 1.0
    assert np.abs(jittered[:, 1] - before[:, 1]).mean() > 0.01


def test_jitter_leaves_grey_points_grey() -> None:
    grey = np.repeat(np.linspace(0.1, 0.9, 50, dtype=np.float32)[:, None], 3, axis=1)
    for seed in range(5):
        out = color_jitter(grey, np.random.default_rng(seed), 0.3, 0.3, 0.5, 0.5)
        assert np.allclose(out[:, 0], out[:, 1], atol=1e-5) and np.allclose(out[:, 1], out[:, 2], atol=1e-5)
    assert np.allclose(adjust_hue(grey, 0.4), grey, atol=1e-5)


def test_jitter_is_seeded_and_in_range() -> None:
    colors = _coloured(seed=1)
    a = color_jitter(colors, np.random.default_rng(9), 0.4, 0.4, 0.4, 0.1)
    b = color_jitter(colors, np.random.default_rng(9), 0.4, 0.4, 0.4, 0.1)
    assert np.array_equal(a, b) and a.min() >= 0.0 and a.max() <= 1.0 and a.shape == colors.shape
    with pytest.raises(ValueError):
        color_jitter(colors[None], np.random.default_rng(0))  # the reference code's (1, N, 3)


def test_erasing_removes_exactly_the_ball() -> None:
    rng = np.random.default_rng(0)
    pts = rng.uniform(-100, 100, size=(5000, 3)).astype(np.float32) + [0, 0, 700]
    centre = np.array([10.0, -5.0, 700.0], np.float32)
    keep = erase_around(pts, centre, 30.0)
    dist = np.linalg.norm(pts - centre, axis=1)
    assert np.array_equal(keep, dist > 30.0)
    assert 0 < (~keep).sum() < 5000


def test_erasing_centre_comes_from_the_scene_column() -> None:
    scene = np.arange(30, dtype=np.float32).reshape(10, 3)
    positives = np.array([[0, 7], [1, 7], [2, 7]])  # object indices 0..2 all matched to scene 7
    for seed in range(5):
        centre = erasing_centre(positives, scene, np.random.default_rng(seed))
        assert centre is not None and np.array_equal(centre, scene[7])
    assert erasing_centre(np.zeros((0, 2), np.int64), scene, np.random.default_rng(0)) is None
