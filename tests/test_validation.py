"""The held-out match scores: correct share, and the share of matches to unseen object points."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from training.validation import chance_share, correct_match_share

pytestmark = pytest.mark.unit


def _object_half_seen() -> tuple[np.ndarray, np.ndarray]:
    """8 object points in the camera frame; the scene holds the first 4 (the side it sees)."""
    obj_cam = np.array([[x, 0.0, 800.0] for x in range(0, 80, 10)], np.float64)
    obj_cam[4:, 2] += 60.0  # the far side, 60 mm deeper than the visible one
    return obj_cam, obj_cam[:4].copy()


def test_correct_matches_are_neither_wrong_nor_unseen() -> None:
    obj_cam, scene = _object_half_seen()
    feats = torch.eye(8)
    share, n, unseen = correct_match_share(feats, feats[:4].clone(), obj_cam, scene, tau_mm=5.0)
    assert (share, n, unseen) == (1.0, 4, 0.0)


def test_matches_to_the_far_side_count_as_unseen() -> None:
    obj_cam, scene = _object_half_seen()
    obj_feats = torch.eye(8)
    scene_feats = torch.eye(8)[:4].clone()
    # Scene points 0 and 1 look like far-side object points 4 and 5, not like their own.
    obj_feats[4], obj_feats[5] = scene_feats[0], scene_feats[1]
    obj_feats[0], obj_feats[1] = torch.eye(8)[6] * 3, torch.eye(8)[7] * 3
    share, n, unseen = correct_match_share(obj_feats, scene_feats, obj_cam, scene, tau_mm=5.0)
    assert n == 4 and share == pytest.approx(0.5) and unseen == pytest.approx(0.5)


def test_wrong_but_visible_matches_are_not_unseen() -> None:
    obj_cam, scene = _object_half_seen()
    feats = torch.eye(8)
    swapped = feats[[1, 0, 2, 3]].clone()  # scene points 0 and 1 swap features: wrong, both seen
    share, n, unseen = correct_match_share(feats, swapped, obj_cam, scene, tau_mm=5.0)
    assert (share, n, unseen) == (0.5, 4, 0.0)


def test_a_wider_correct_threshold_keeps_unseen_matches_among_the_wrong_ones() -> None:
    obj_cam, scene = _object_half_seen()
    obj_feats = torch.eye(8)
    obj_feats[4], obj_feats[0] = obj_feats[0].clone(), torch.eye(8)[6] * 3
    # Far-side point 4 lies 60 mm from its match: unseen at 10 mm, but correct at 100 mm.
    assert correct_match_share(obj_feats, torch.eye(8)[:4], obj_cam, scene, 5.0, unseen_mm=10.0)[2] == 0.25
    assert correct_match_share(obj_feats, torch.eye(8)[:4], obj_cam, scene, 100.0, unseen_mm=10.0) == (1.0, 4, 0.0)


def test_no_match_scores_zero() -> None:
    obj_cam, scene = _object_half_seen()
    share, n, unseen = correct_match_share(torch.eye(8), torch.zeros((0, 8)), obj_cam, scene[:0], tau_mm=5.0)
    assert (share, n, unseen) == (0.0, 0, 0.0)


def test_chance_share_is_the_scene_fraction_near_each_object_point() -> None:
    obj_cam, scene = _object_half_seen()
    # Each visible object point has 1 of 4 scene points within 5 mm, the far side none.
    assert chance_share(obj_cam, scene, tau_mm=5.0) == pytest.approx((4 * 0.25) / 8)
